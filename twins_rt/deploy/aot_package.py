"""A compiled profile's forward as an AOTInductor package, per profile, card and input shape, so a
deployment's start loads compiled code instead of compiling it (decision D-54).

An engine given a package folder (``InferenceEngine(aot_package=DIR)``, the ``--aot-package DIR``
of ``infer``) runs its forward through the package of its key (:func:`package_key`: the compile
cache's key, the input shape, ``artefact = "aoti"``). When the folder holds none, the first call
of a shape builds it: ``torch.export`` of the model under the profile's autocast
(:class:`ExportedForward`; an autocast entered around ``export`` is not captured), then
``torch._inductor.aoti_compile_and_package``, then the package is loaded and run. The runtime's
Warp custom ops are in the package as calls back into Python, which is why a process must import
``twins_rt.ops`` before it loads one (importing this module does).

Files: ``<digest>.pt2`` (the package) and ``<digest>.json`` (the key, the package's SHA-256 and
size), both written atomically. Trust as for the compile cache (D-45): a package is compiled
code that runs when it loads, so only a folder the user names is read, its key must equal this
process's field by field and the package its SHA-256; a file that fails either is named in a
warning and rebuilt.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import platform
import tempfile
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import nn

import twins_rt.ops  # noqa: F401  (registers torch.ops.twins_rt.*, which a package calls back into)
from twins_rt.deploy.compile_cache import digest, check_entry, check_folder, write_meta

FORMAT = 1


class ExportedForward(nn.Module):
    """``model(target, source, iters=iters)`` under the profile's autocast, entered inside the
    forward so that ``torch.export`` captures it (``dtype=None``: no autocast)."""

    def __init__(self, model: nn.Module, *, device_type: str, dtype: torch.dtype | None, iters: int) -> None:
        super().__init__()
        self.model, self.device_type, self.dtype, self.iters = model, device_type, dtype, iters

    def forward(self, target: torch.Tensor, source: torch.Tensor):
        ctx = (torch.autocast(self.device_type, dtype=self.dtype) if self.dtype is not None
               else contextlib.nullcontext())
        with ctx:
            return self.model(target, source, iters=self.iters)


def package_key(base: dict, shape: tuple[int, ...]) -> dict:
    """A package's key: the engine's ``base`` key (the compile cache's, the weights, the model's
    configuration, the kernel switches, the host CPU: :class:`AotPackage` adds it), the input
    shape and the artefact kind."""
    return {**base, "artefact": "aoti", "aoti_format": FORMAT, "input": list(shape)}


def host_cpu() -> str:
    """The host's CPU model and a digest of its feature flags, where the OS says (AOTInductor builds
    a package's C++ for the host it runs on, ``-march=native``: a package from another CPU could
    stop at an illegal instruction). Read from ``/proc/cpuinfo``, not inductor's ``pick_vec_isa``,
    which compiles test programs: seconds at every start on a fresh inductor cache, the very
    start a package is there to shorten."""
    model, flags = "", ""
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            name, _, value = line.partition(":")
            name = name.strip()
            if name == "model name" and not model:
                model = value.strip()
            elif name in ("flags", "Features") and not flags:  # x86 / ARM spelling
                flags = " ".join(sorted(value.split()))
            if model and flags:
                break
    features = hashlib.sha256(flags.encode()).hexdigest()[:16] if flags else "unknown"
    return f"{model or platform.processor() or platform.machine()} | {platform.machine()} | flags {features}"


def build_package(module: nn.Module, inputs: tuple[torch.Tensor, ...], path: Path) -> Path:
    """``torch.export`` of ``module(*inputs)`` packaged with AOTInductor at ``path``."""
    return package_program(torch.export.export(module, inputs), path)


def package_program(program: torch.export.ExportedProgram, path: Path) -> Path:
    """An exported program packaged with AOTInductor at ``path`` (written beside it and renamed
    into place: a cut build leaves no half file)."""
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.stem}-", suffix=".pt2")
    os.close(fd)
    try:
        built = torch._inductor.aoti_compile_and_package(program, package_path=tmp)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(built, 0o666 & ~umask)  # mkstemp's file is private; the package reads as the JSON beside it
        os.replace(built, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return path


def load_package(path: Path, device: torch.device, *, timings: dict | None = None) -> Callable:
    """The package's runner on ``device``. Single-threaded: the multi-threaded runner queries a
    CUDA event of the previous run at every call, which a CUDA-graph capture refuses.

    Built from torch's loader class rather than ``torch._inductor.aoti_load_package``, which
    after loading also asks ``pick_vec_isa`` for the host's ISA (test programs compiled: seconds
    on a fresh inductor cache) only to warn when it differs from the package's; the key of
    :class:`AotPackage` names the host already. The package's own device kind and compute
    capability are checked here instead, naming the file. ``timings``, when given, gets the
    seconds of reading the metadata (``metadata_s``) and of torch's loader (``loader_s``)."""
    index = device.index if device.type == "cuda" and device.index is not None else -1
    if device.type == "cuda" and index < 0:
        index = torch.cuda.current_device()
    loader_cls = torch._C._aoti.AOTIModelPackageLoader
    t0 = time.perf_counter()
    meta = loader_cls.load_metadata_from_package(str(path), "model")
    t1 = time.perf_counter()
    built_for = meta.get("AOTI_DEVICE_KEY", "")
    if built_for != device.type:
        raise ValueError(f"AOT package {path} was built for {built_for or 'an unnamed device'!r}, not {device.type!r}")
    if device.type == "cuda":
        major, minor = torch.cuda.get_device_capability(index)
        have, want = str(major * 10 + minor), meta.get("AOTI_COMPUTE_CAPABILITY", "")
        if want and want != have:
            raise ValueError(f"AOT package {path} was built for compute capability {want}, "
                             f"the device {index} has {have}")
    runner = PackageCall(loader_cls(str(path), "model", True, 1, index))
    if timings is not None:
        timings.update(metadata_s=t1 - t0, loader_s=time.perf_counter() - t1)
    return PackageRunner(runner, device.type)


class PackageRunner:
    """A loaded package, called with autocast off (decision D-64).

    The package holds its casts already (:class:`ExportedForward` traced them). Called inside a
    caller's autocast, every op of it that goes back through the dispatcher (the runtime's
    custom ops, which the package calls into Python for, and the library ops a fallback
    reaches that way) would be autocast a second time: a float32 island such as the
    correlation comes back in half precision into a buffer planned for float32, and the
    kernels after it read past its end (on the H100: "an illegal memory access"; on the CPU:
    a corrupted heap). ``torch.compile``'s runtime wrapper turns autocast off around its
    compiled graphs for the same reason; this is that wrapper for a package."""

    def __init__(self, runner: Callable, device_type: str) -> None:
        self.runner, self.device_type = runner, device_type

    def __call__(self, *args, **kwargs):
        with torch.autocast(self.device_type, enabled=False), torch.autocast("cpu", enabled=False):
            return self.runner(*args, **kwargs)


class PackageCall:
    """A package loader made callable: the arguments flattened and the outputs rebuilt by the call
    spec the package holds (``torch.utils._pytree``), as torch's ``AOTICompiledModel`` does for
    positional arguments. That class lives in ``torch.export.pt2_archive``, whose import pulls
    in dynamo (about 1.4 s of a 2-core machine's start-up), which a process that only loads
    packages does not otherwise import (decision D-73)."""

    def __init__(self, loader) -> None:
        self.loader = loader
        self._spec = None

    def __call__(self, *args):
        from torch.utils import _pytree as pytree

        if self._spec is None:  # the spec and the loader's entry point, once
            _, out_spec = self.loader.get_call_spec()
            run = getattr(self.loader, "boxed_run", None) or self.loader.run  # boxed_run: torch 2.8 and later
            self._spec = (pytree.treespec_loads(out_spec), run)
        out_spec, run = self._spec
        flat = [x for x in pytree.tree_leaves(args) if isinstance(x, torch.Tensor)]
        return pytree.tree_unflatten(run(flat), out_spec)


@dataclass
class AotPackage:
    """One engine's packages in a folder: one per input shape (see the module docstring)."""

    folder: Path
    base_key: dict
    device: torch.device

    def __post_init__(self) -> None:
        check_folder(self.folder, label="AOT package folder")
        self.base_key = {**self.base_key, "host": host_cpu()}

    def entry(self, shape: tuple[int, ...]) -> tuple[dict, Path]:
        """The key of the package for inputs of ``shape`` and its files' stem."""
        key = package_key(self.base_key, shape)
        return key, self.folder / digest(key)

    def load(self, shape: tuple[int, ...]) -> Callable | None:
        """The package for inputs of ``shape``, loaded; ``None`` (with a warning when a file is
        there but refused) when there is none to load."""
        key, stem = self.entry(shape)
        meta, pt2 = stem.with_suffix(".json"), stem.with_suffix(".pt2")
        if not meta.exists():
            return None
        problem = check_entry(meta, pt2, key)
        if problem:
            warnings.warn(f"AOT package {meta}: {problem}; not loaded, building it afresh", stacklevel=2)
            return None
        try:
            return load_package(pt2, self.device)
        except (RuntimeError, OSError, ValueError) as exc:  # torch's loader: a torch or CUDA of another build
            warnings.warn(f"AOT package {pt2}: torch could not load it ({type(exc).__name__}: "
                          f"{str(exc).strip().splitlines()[0][:200] if str(exc).strip() else ''}); building it afresh",
                          stacklevel=2)
            return None

    def build(self, module: nn.Module, inputs: tuple[torch.Tensor, ...]) -> Callable:
        """Export and package ``module(*inputs)`` for the first input's shape, record it, load it."""
        key, stem = self.entry(tuple(inputs[0].shape))
        self.folder.mkdir(parents=True, exist_ok=True)
        pt2 = build_package(module, inputs, stem.with_suffix(".pt2"))
        write_meta(stem.with_suffix(".json"), key, pt2)
        return load_package(pt2, self.device)
