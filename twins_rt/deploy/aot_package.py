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
import os
import tempfile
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
    """A package's key: the compile cache's ``base`` key, the input shape, the artefact kind."""
    return {**base, "artefact": "aoti", "aoti_format": FORMAT, "input": list(shape)}


def build_package(module: nn.Module, inputs: tuple[torch.Tensor, ...], path: Path) -> Path:
    """``torch.export`` of ``module(*inputs)`` packaged with AOTInductor at ``path`` (the package
    is written beside it and renamed into place: a cut build leaves no half file)."""
    program = torch.export.export(module, inputs)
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


def load_package(path: Path) -> Callable:
    return torch._inductor.aoti_load_package(str(path))


@dataclass
class AotPackage:
    """One engine's packages in a folder: one per input shape (see the module docstring)."""

    folder: Path
    base_key: dict

    def __post_init__(self) -> None:
        check_folder(self.folder, label="AOT package folder")

    def stem(self, shape: tuple[int, ...]) -> Path:
        return self.folder / digest(package_key(self.base_key, shape))

    def load(self, shape: tuple[int, ...]) -> Callable | None:
        """The package for inputs of ``shape``, loaded; ``None`` (with a warning when a file is
        there but refused) when there is none to load."""
        stem = self.stem(shape)
        meta, pt2 = stem.with_suffix(".json"), stem.with_suffix(".pt2")
        if not meta.exists():
            return None
        problem = check_entry(meta, pt2, package_key(self.base_key, shape))
        if problem:
            warnings.warn(f"AOT package {meta}: {problem}; not loaded, building it afresh", stacklevel=2)
            return None
        return load_package(pt2)

    def build(self, module: nn.Module, inputs: tuple[torch.Tensor, ...]) -> Callable:
        """Export and package ``module(*inputs)`` for the first input's shape, record it, load it."""
        shape = tuple(inputs[0].shape)
        stem = self.stem(shape)
        self.folder.mkdir(parents=True, exist_ok=True)
        pt2 = build_package(module, inputs, stem.with_suffix(".pt2"))
        write_meta(stem.with_suffix(".json"), package_key(self.base_key, shape), pt2)
        return load_package(pt2)
