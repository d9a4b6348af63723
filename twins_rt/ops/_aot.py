"""Warp kernel modules built ahead of time (CUDA cubins, no GPU needed) and loaded from a bundle.

``twins-rt build-kernels`` (:func:`build_bundle`) compiles every Warp kernel module of
``kernels/warp/`` with Warp's own ``wp.compile_aot_module`` (NVRTC, which runs without a
GPU or driver) for a list of CUDA architectures and writes a **bundle** folder::

    <bundle>/manifest.json            what was built: see :class:`Manifest`
    <bundle>/<module>/wp_<...>_<hash7>.sm90.cubin   (+ the .meta and .cu Warp writes)

Each module is built exactly as the launchers use it: all its dtype overloads (declared
at import by ``common.overload_all``, so a launch never adds one) in the single
``block_dim`` variant that :func:`twins_rt.ops._warp_modules.module_block_dim` fixes,
with the module options Warp resolves at the time (``enable_mathdx_gemm`` included:
``--mathdx`` makes a separate bundle). Warp's module hash covers the kernel sources,
the dtype overloads and all those options, so the hash recorded in the manifest is the
match key.

At run time the launch path (``_warp_runtime.launch`` / ``launch_tiled``) calls
:func:`load_from_bundle` once per module and CUDA device, before Warp would compile it.
A bundle is used only when its manifest matches this process exactly: same Warp
version, same ``enable_mathdx_gemm``, the device's architecture built, and the same
module hash and ``block_dim``; then ``wp.load_aot_module`` loads the cubin and Warp
never compiles that module. A bundle that does not match (or cannot be read) is skipped
with one debug log line and Warp compiles as usual; nothing here raises into a launch.

Bundle location (decision):

- ``TWINS_RT_KERNEL_BUNDLE=DIR`` (or several folders joined by ``os.pathsep``): only
  those bundles are considered, first match wins. ``TWINS_RT_KERNEL_BUNDLE=off``
  disables bundles (a plain JIT run, e.g. for the cold-start benchmark).
- Unset: every ``kernel-bundle*/manifest.json`` under :func:`default_bundle_root`, in
  name order: ``<checkout>/.device/`` when running from a source checkout (git-ignored;
  where the GPU scripts stage things, and where ``build-kernels`` writes by default),
  ``~/.cache/twins_rt/`` for an installed package. A mathdx-on and a mathdx-off bundle
  can sit side by side: each process takes the one whose manifest matches.

Cubins are exact-architecture here: an sm_90 bundle serves sm_90 devices (H100/H200)
only; build ``--arch 80,86,89,90`` for the others.
"""

from __future__ import annotations

import json
import logging
import os
import platform
import shutil
import time
from dataclasses import asdict, dataclass, field
from functools import cache
from pathlib import Path
from typing import Any

import warp as wp

from twins_rt import _kernel_loader, kernel_config
from twins_rt.ops import _warp_modules as wm

log = logging.getLogger(__name__)

BUNDLE_ENV = "TWINS_RT_KERNEL_BUNDLE"
MANIFEST = "manifest.json"
FORMAT = 1
DEFAULT_ARCHS = (80, 86, 89, 90)
_PREFIX = "twins_rt.kernels.warp."
MODULE_ALIASES = _kernel_loader.WARP_MODULE_ALIASES


class NvrtcUnavailable(RuntimeError):
    """Warp here cannot compile CUDA code (a CPU-only Warp build, or no NVRTC)."""


@dataclass(frozen=True)
class ModuleRecord:
    """One kernel module of a bundle."""

    name: str                      # short name, ``kernels/warp/<name>.py``
    warp_module: str               # Warp's module name (``twins_rt.kernels.warp.<name>``)
    block_dim: int
    hash: str                      # Warp module hash (hex) of that block_dim variant
    kernels: int                   # kernel overloads compiled (all dtype pairs)
    binaries: dict[str, str]       # "sm90" -> file name inside ``<bundle>/<name>/``
    files: dict[str, int]          # every file in ``<bundle>/<name>/`` -> bytes
    build_s: dict[str, float]      # "sm90" -> seconds spent in compile_aot_module
    options: dict[str, Any] = field(default_factory=dict)  # the resolved Warp module options


@dataclass(frozen=True)
class Manifest:
    format: int
    warp_version: str
    cuda_toolkit: str              # NVRTC (Warp's bundled toolkit) that built the cubins
    archs: tuple[int, ...]
    mathdx: bool                   # wp.config.enable_mathdx_gemm during the build
    modules: dict[str, ModuleRecord]
    skipped: dict[str, str]        # module -> why it was not built (e.g. no kernels)
    total_bytes: int
    build_s: float
    created: str
    host: str

    def to_json(self) -> str:
        return json.dumps(asdict(self), indent=1, sort_keys=False)

    @staticmethod
    def from_json(text: str) -> Manifest:
        d = json.loads(text)
        modules = {k: ModuleRecord(**v) for k, v in d.pop("modules").items()}
        d["archs"] = tuple(d["archs"])
        return Manifest(modules=modules, **d)


# ---------------------------------------------------------------------------- parsing
def nvrtc_archs() -> tuple[int, ...]:
    """The CUDA architectures Warp's NVRTC can build here; raises :class:`NvrtcUnavailable`."""
    reason = wm.unavailable_reason()
    if reason is not None:
        raise NvrtcUnavailable(reason)
    runtime = wp._src.context.runtime
    if not runtime.is_cuda_enabled:
        raise NvrtcUnavailable("this Warp build has no CUDA support (no NVRTC): ahead-of-time CUDA builds "
                               "need a CUDA-enabled warp-lang wheel (Linux/Windows x86_64 or aarch64)")
    archs = tuple(sorted(runtime.nvrtc_supported_archs))
    if not archs:
        raise NvrtcUnavailable("Warp's NVRTC reports no supported CUDA architectures (NVRTC failed to load); "
                               "reinstall warp-lang==1.19.0")
    return archs


def parse_archs(text: str) -> tuple[int, ...]:
    """``"80,86,sm_90"`` -> ``(80, 86, 90)``; ValueError names ``--arch``, what it expects and what it got."""
    out: list[int] = []
    for part in (p.strip() for p in text.split(",")):
        digits = part.lower().removeprefix("sm_").removeprefix("sm")
        if not digits.isdigit() or not 30 <= int(digits) <= 200:
            raise ValueError(f"--arch: expected comma-separated CUDA architectures such as 80,86,89,90, got {text!r}")
        if int(digits) not in out:
            out.append(int(digits))
    return tuple(out)


def kernel_module_names() -> dict[str, str | None]:
    """Every ``kernels/warp/*.py`` module -> ``None`` when it has Warp kernels, else why it is skipped."""
    out: dict[str, str | None] = {}
    for path in sorted((_kernel_loader.kernel_root() / "warp").glob("*.py")):
        if path.stem.startswith("_"):
            continue
        module = wm.kernels(path.stem)
        wmod = wp.get_module(module.__name__)
        out[path.stem] = None if wmod.kernels else "no Warp kernels (only functions), nothing to compile"
    return out


def parse_modules(text: str | None) -> tuple[str, ...]:
    """``None`` -> every module with kernels; else the named ones, an old name
    (:data:`MODULE_ALIASES`) as its new one (ValueError names ``--modules``)."""
    names = kernel_module_names()
    buildable = tuple(n for n, why in names.items() if why is None)
    if text is None:
        return buildable
    wanted = tuple(dict.fromkeys(MODULE_ALIASES.get(p.strip(), p.strip()) for p in text.split(",") if p.strip()))
    for n in wanted:
        if n not in names:
            raise ValueError(f"--modules: expected names from {','.join(buildable)}, got {n!r}")
        if names[n] is not None:
            raise ValueError(f"--modules: {n!r} has {names[n]}; expected names from {','.join(buildable)}")
    if not wanted:
        raise ValueError(f"--modules: expected names from {','.join(buildable)}, got {text!r}")
    return wanted


def default_bundle_root() -> Path:
    """``<checkout>/.device`` from a source checkout, ``~/.cache/twins_rt`` when installed."""
    if _kernel_loader._installed():
        return Path.home() / ".cache" / "twins_rt"
    return _kernel_loader.kernel_root().parent / ".device"


def default_bundle_dir(archs: tuple[int, ...], mathdx: bool) -> Path:
    name = "kernel-bundle-" + "-".join(f"sm{a}" for a in archs) + ("-mathdx" if mathdx else "")
    return default_bundle_root() / name


# ---------------------------------------------------------------------------- build
def _jsonable(value: Any) -> Any:
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    return str(value)


def _set_mathdx(mathdx: bool, modules: tuple[str, ...]) -> None:
    """Set Warp's global ``enable_mathdx_gemm`` and drop cached module hashes (they include it).
    The process's own setting is fixed first, so that a first module load afterwards does not
    put it back in the middle of a build or check."""
    wm.fix_module_settings()
    wp.config.enable_mathdx_gemm = mathdx
    for n in modules:
        wp.get_module(_PREFIX + n).mark_modified()


def build_module(name: str, *, out: Path, archs: tuple[int, ...]) -> ModuleRecord:
    """Compile ``kernels/warp/<name>.py`` for ``archs`` into ``out/<name>/`` (replacing it)."""
    module = wm.kernels(name)
    wmod = wp.get_module(module.__name__)
    block_dim = wm.module_block_dim(name)
    if wmod.options["block_dim"] != block_dim:
        raise RuntimeError(f"module {name}: block_dim option {wmod.options['block_dim']} != {block_dim}")
    module_dir = out / name
    if module_dir.exists():
        shutil.rmtree(module_dir)
    module_dir.mkdir(parents=True)
    binaries: dict[str, str] = {}
    build_s: dict[str, float] = {}
    for arch in archs:
        t0 = time.perf_counter()
        paths = wp.compile_aot_module(wmod, arch=[arch], module_dir=module_dir, use_ptx=False)
        build_s[f"sm{arch}"] = round(time.perf_counter() - t0, 3)
        if len(paths) != 1 or not Path(paths[0]).is_file():
            raise RuntimeError(f"compile_aot_module({name}, sm_{arch}) produced no cubin (got {paths})")
        binaries[f"sm{arch}"] = Path(paths[0]).name
        log.info("  %-17s sm_%d  %7.1f s  %s", name, arch, build_s[f"sm{arch}"], Path(paths[0]).name)
    options = {k: _jsonable(v) for k, v in sorted(wmod.resolved_options[block_dim].items())}
    n_kernels = sum(max(1, len(k.overloads)) if k.is_generic else 1 for k in wmod.kernels.values())
    files = {p.name: p.stat().st_size for p in sorted(module_dir.iterdir()) if p.is_file()}
    return ModuleRecord(name=name, warp_module=wmod.name, block_dim=block_dim,
                        hash=wmod.get_module_hash(block_dim).hex(), kernels=n_kernels, binaries=binaries,
                        files=files, build_s=build_s, options=options)


def build_bundle(*, out: Path, archs: tuple[int, ...], modules: tuple[str, ...], mathdx: bool) -> Manifest:
    """Build ``modules`` for ``archs`` into the bundle folder ``out`` and write its manifest.

    ``out`` must be empty, missing, or an earlier bundle (its module folders and manifest are
    replaced; the manifest is written last, so an interrupted build leaves no usable bundle).
    An earlier bundle built with the same Warp version, archs and mathdx setting keeps the
    modules not named in ``modules``: rebuild only what changed.
    """
    supported = nvrtc_archs()
    bad = [a for a in archs if a not in supported]
    if bad:
        toolkit = ".".join(map(str, wp._src.context.runtime.toolkit_version or ()))
        raise ValueError(f"--arch: expected architectures that Warp {wp.config.version}'s NVRTC {toolkit} builds "
                         f"({','.join(map(str, supported))}), got {','.join(map(str, bad))}")
    if not archs:
        raise ValueError("--arch: expected at least one CUDA architecture, got none")
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out: expected a folder, got the file {out}")
    names = kernel_module_names()
    if out.is_dir() and not (out / MANIFEST).is_file():
        foreign = [p.name for p in out.iterdir() if not (p.is_dir() and p.name in names)]
        if foreign:
            raise ValueError(f"--out: expected a new or empty folder or an earlier kernel bundle, got {out} "
                             f"holding {', '.join(sorted(foreign)[:3])}")
    out.mkdir(parents=True, exist_ok=True)
    # an earlier bundle of the same Warp / archs / mathdx keeps the modules not rebuilt now
    kept: dict[str, ModuleRecord] = {}
    earlier = _read_bundle.__wrapped__(str(out)) if (out / MANIFEST).is_file() else None
    if earlier is not None and (earlier.manifest.warp_version, earlier.manifest.archs, earlier.manifest.mathdx) == (
            wp.config.version, tuple(archs), mathdx):
        kept = {n: r for n, r in earlier.manifest.modules.items() if n not in modules and (out / n).is_dir()}
    (out / MANIFEST).unlink(missing_ok=True)
    skipped = {n: why for n, why in names.items() if why is not None}

    saved = wp.config.enable_mathdx_gemm
    t_all = time.perf_counter()
    records: dict[str, ModuleRecord] = dict(kept)
    try:
        _set_mathdx(mathdx, modules)
        for name in modules:
            records[name] = build_module(name, out=out, archs=archs)
    finally:
        _set_mathdx(saved, modules)
    total_s = time.perf_counter() - t_all
    runtime = wp._src.context.runtime
    manifest = Manifest(
        format=FORMAT, warp_version=wp.config.version,
        cuda_toolkit=".".join(map(str, runtime.toolkit_version or ())), archs=tuple(archs), mathdx=mathdx,
        modules=records, skipped=skipped,
        total_bytes=sum(sum(r.files.values()) for r in records.values()),
        build_s=round(total_s, 3), created=time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        host=f"{platform.node()} {platform.machine()}")
    (out / MANIFEST).write_text(manifest.to_json() + "\n")
    return manifest


# ---------------------------------------------------------------------------- run time
@dataclass(frozen=True)
class Bundle:
    path: Path
    manifest: Manifest


@cache
def _read_bundle(path: str) -> Bundle | None:
    p = Path(path)
    try:
        manifest = Manifest.from_json((p / MANIFEST).read_text())
    except (OSError, ValueError, TypeError, KeyError) as exc:  # unreadable / malformed: not a bundle
        log.debug("kernel bundle %s ignored: cannot read %s (%s: %s)", p, MANIFEST, type(exc).__name__, exc)
        return None
    return Bundle(p, manifest)


def bundle_dirs() -> list[Path]:
    """The bundle folders this process considers, in order (see the module docstring)."""
    dirs = kernel_config.get("kernel_bundle")  # TWINS_RT_KERNEL_BUNDLE, read at every call
    if dirs is not None:
        return list(dirs)
    root = default_bundle_root()
    if not root.is_dir():
        return []
    return sorted(p.parent for p in root.glob(f"kernel-bundle*/{MANIFEST}"))


def bundles() -> list[Bundle]:
    return [b for b in (_read_bundle(str(p)) for p in bundle_dirs()) if b is not None]


def mismatch(bundle: Bundle, name: str, *, warp_version: str, mathdx: bool, arch: int, block_dim: int,
             module_hash: str) -> str | None:
    """Why ``bundle`` cannot serve module ``name`` here (``None``: it can)."""
    m = bundle.manifest
    if m.format != FORMAT:
        return f"manifest format {m.format}, expected {FORMAT}"
    if m.warp_version != warp_version:
        return f"built with Warp {m.warp_version}, this is Warp {warp_version}"
    if m.mathdx != mathdx:
        return f"built with mathdx {'on' if m.mathdx else 'off'}, this process has it {'on' if mathdx else 'off'}"
    rec = m.modules.get(name)
    if rec is None:
        return f"module {name} not in the bundle"
    if f"sm{arch}" not in rec.binaries:
        return f"no sm_{arch} build (has {','.join(rec.binaries)})"
    if rec.block_dim != block_dim:
        return f"block_dim {rec.block_dim}, launches use {block_dim}"
    if rec.hash != module_hash:
        return f"module hash {rec.hash[:12]}, this source/options hash to {module_hash[:12]}"
    if not (bundle.path / name / rec.binaries[f"sm{arch}"]).is_file():
        return f"{name}/{rec.binaries[f'sm{arch}']} is missing"
    return None


@dataclass(frozen=True)
class BundleCheck:
    """:func:`check_bundle`'s answer for one architecture."""

    modules: dict[str, str | None]  # bundle module -> why it cannot be loaded here (None: it can)
    absent: tuple[str, ...]         # kernel modules of this checkout the bundle does not hold
    hint: str | None = None         # what to change when only the block size differs
    hinted: tuple[str, ...] = ()    # the stale modules that ``hint`` alone would make match


def _block_hint(modules: dict[str, str | None], manifest: Manifest,
                matches_at_built_size: dict[str, bool]) -> tuple[str | None, tuple[str, ...]]:
    """``(hint, modules it covers)``: what to set when the only mismatch of some tile modules is
    their block size (at the size they were built at they match: ``matches_at_built_size``)
    and that size is one the ``tile_block_dim`` switch can select; ``(None, ())`` otherwise (a
    plain module's block size is fixed, so a mismatch there needs a rebuild; so do tile
    modules built at two different sizes, or whose source changed too)."""
    names = [n for n, why in modules.items() if why and why.startswith("block_dim ") and n in wm.TILED_MODULES
             and manifest.modules[n].block_dim in wm.TILE_BLOCK_DIM_CHOICES and matches_at_built_size.get(n)]
    sizes = {manifest.modules[n].block_dim for n in names}
    if len(sizes) != 1:
        return None, ()
    size = sizes.pop()
    return (f"{', '.join(names)} were built at block_dim {size}: check (and run) with "
            f"TWINS_RT_TILE_BLOCK_DIM={size} (or a profile's [kernels] tile_block_dim = {size})"), tuple(names)


def check_bundle(path: Path, *, archs: tuple[int, ...] | None = None) -> dict[int, BundleCheck]:
    """For each architecture (default: those the bundle was built for), each module of the
    bundle at ``path`` -> why this checkout could not load it (``None``: it would): the same
    test a GPU run applies (:func:`mismatch`), on this machine, with the bundle's own mathdx
    setting and this process's block sizes (the ``tile_block_dim`` switch). A stale bundle
    found here costs no device time. Raises ``ValueError`` when ``path`` holds no readable
    manifest."""
    try:
        manifest = Manifest.from_json((Path(path) / MANIFEST).read_text())
    except (OSError, ValueError, TypeError, KeyError) as exc:
        raise ValueError(f"bundle must be a build-kernels folder with a readable {MANIFEST}, got {path} "
                         f"({type(exc).__name__}: {exc})") from exc
    bundle = Bundle(Path(path), manifest)
    known = kernel_module_names()  # first: it initialises Warp, which sets mathdx from the environment
    buildable = [n for n, why in known.items() if why is None]
    present = tuple(n for n in manifest.modules if n in known)
    before = wp.config.enable_mathdx_gemm
    _set_mathdx(manifest.mathdx, present)
    try:
        hashes = {n: wp.get_module(wm.kernels(n).__name__).get_module_hash(wm.module_block_dim(n)).hex()
                  for n in present}
        # the hash at the block size it was built at, for modules built at another size than
        # the launches use: a block-size hint only where the build matches at its own size
        built = {n: wp.get_module(wm.kernels(n).__name__).get_module_hash(manifest.modules[n].block_dim).hex()
                 for n in present if manifest.modules[n].block_dim != wm.module_block_dim(n)}
    finally:
        _set_mathdx(before, present)
    out = {}
    for arch in archs or tuple(manifest.archs):
        modules = {}
        for name in manifest.modules:
            if name not in known:
                renamed = f" (now {MODULE_ALIASES[name]}: rebuild the bundle)" if name in MODULE_ALIASES else ""
                modules[name] = f"no kernels/warp/{name}.py in this checkout{renamed}"
                continue
            modules[name] = mismatch(bundle, name, warp_version=wp.config.version, mathdx=manifest.mathdx,
                                     arch=arch, block_dim=wm.module_block_dim(name), module_hash=hashes[name])
        absent = tuple(n for n in buildable if n not in manifest.modules)
        at_built_size = {n: mismatch(bundle, n, warp_version=wp.config.version, mathdx=manifest.mathdx, arch=arch,
                                     block_dim=manifest.modules[n].block_dim, module_hash=built[n]) is None
                         for n in built}
        hint, hinted = _block_hint(modules, manifest, at_built_size)
        out[arch] = BundleCheck(modules=modules, absent=absent, hint=hint, hinted=hinted)
    return out


# (Warp module name, CUDA ordinal) -> bundle folder it was loaded from
LOADED: dict[tuple[str, int], Path] = {}


def find_bundle(module: Any, device: Any) -> Bundle | None:
    """The first bundle that matches ``module`` (a Warp Module) on the CUDA ``device``; one debug
    line for each bundle that does not."""
    if not module.name.startswith(_PREFIX):
        return None
    name = module.name[len(_PREFIX):]
    block_dim = module.options["block_dim"]
    found = bundles()
    if not found:
        return None
    module_hash = module.get_module_hash(block_dim).hex()
    mathdx = bool(module.resolved_options[block_dim]["enable_mathdx_gemm"])
    for b in found:
        why = mismatch(b, name, warp_version=wp.config.version, mathdx=mathdx, arch=device.arch,
                       block_dim=block_dim, module_hash=module_hash)
        if why is None:
            return b
        log.debug("kernel bundle %s not used for %s on %s (sm_%d): %s", b.path, name, device, device.arch, why)
    return None


def load_from_bundle(module: Any, device: Any) -> Path | None:
    """Load ``module`` on ``device`` from the first matching bundle; ``None`` when none matched
    (Warp then compiles it on first launch, as without bundles)."""
    bundle = find_bundle(module, device)
    if bundle is None:
        return None
    name = module.name[len(_PREFIX):]
    t0 = time.perf_counter()
    try:
        wp.load_aot_module(module, device=device, arch=device.arch, module_dir=bundle.path / name, use_ptx=False)
    except Exception as exc:  # noqa: BLE001  (a matching but unloadable cubin: say so, let Warp JIT instead)
        log.warning("kernel bundle %s: loading %s on %s failed (%s: %s); Warp compiles it instead",
                    bundle.path, name, device, type(exc).__name__, exc)
        return None
    LOADED[(module.name, device.ordinal)] = bundle.path
    log.debug("kernel bundle %s: loaded %s on %s in %.3f s", bundle.path, name, device, time.perf_counter() - t0)
    return bundle.path
