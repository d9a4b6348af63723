"""Find the kernel sources whether twins_rt is installed or run from its source tree.

Installed (``pip install .``), ``kernels/`` ships as the package ``twins_rt.kernels``.
Run from a checkout on ``PYTHONPATH`` (the GPU machine does this), the same files sit in
the top-level ``kernels/`` folder beside ``twins_rt/``. Warp kernel modules are always
imported under the name ``twins_rt.kernels.warp.<name>`` so that Warp's kernel cache
keys (module names) are the same either way.
"""

from __future__ import annotations

import importlib
import importlib.util
import sys
import threading
from functools import cache
from pathlib import Path
from types import ModuleType

_PACKAGE = "twins_rt.kernels"

#: the Warp kernel modules' names from before they were named by the op they serve: old name
#: -> new (``build-kernels --modules`` and ``benchmarks/cold_start.py`` take the old names as
#: aliases with the same meaning; loading goes by the new names only)
WARP_MODULE_ALIASES = {"gemm": "corr_volume", "lookup": "corr_lookup", "fused": "corr_lookup_fused",
                       "fused_tile": "corr_lookup_fused_tile", "pairwise": "pairwise_sqdiff",
                       "pairwise_tile": "pairwise_sqdiff_linear_tile"}


@cache
def kernel_root() -> Path:
    """The folder holding ``warp/`` and ``opencl/`` kernel sources."""
    spec = importlib.util.find_spec(_PACKAGE) if _installed() else None
    if spec is not None and spec.submodule_search_locations:
        return Path(next(iter(spec.submodule_search_locations)))
    root = Path(__file__).resolve().parent.parent / "kernels"
    if not (root / "warp").is_dir():
        raise FileNotFoundError(
            f"twins_rt kernel sources not found: neither the package {_PACKAGE!r} nor the "
            f"folder {root} exists; reinstall twins_rt or run from a full checkout"
        )
    return root


def _installed() -> bool:
    pkg_dir = Path(__file__).resolve().parent
    return (pkg_dir / "kernels").is_dir()


def opencl_source(name: str) -> str:
    """Text of ``kernels/opencl/<name>.cl``."""
    path = kernel_root() / "opencl" / f"{name}.cl"
    if not path.is_file():
        raise FileNotFoundError(f"OpenCL source {path} is missing")
    return path.read_text()


# One import at a time: a module is in sys.modules from the start of its execution (so the
# modules it imports can import it back), and another thread must not take it half-executed
# (seen: "module 'twins_rt.kernels.warp.gemm' has no attribute 'gemm_tn'" when four threads
# made their first Warp call at once). Re-entrant: a kernel module imports ``common``.
_IMPORT_LOCK = threading.RLock()


def warp_module(name: str) -> ModuleType:
    """Import ``kernels/warp/<name>.py`` as ``twins_rt.kernels.warp.<name>`` (thread-safe)."""
    full = f"{_PACKAGE}.warp.{name}"
    with _IMPORT_LOCK:
        if full in sys.modules:
            return sys.modules[full]
        return _import(name, full)


def _import(name: str, full: str) -> ModuleType:
    if _installed():
        return importlib.import_module(full)
    path = kernel_root() / "warp" / f"{name}.py"
    if not path.is_file():
        raise FileNotFoundError(f"Warp kernel module {path} is missing")
    spec = importlib.util.spec_from_file_location(full, path)
    if spec is None or spec.loader is None:
        raise ImportError(f"cannot load Warp kernel module from {path}")
    module = importlib.util.module_from_spec(spec)
    sys.modules[full] = module
    try:
        spec.loader.exec_module(module)
    except BaseException:
        del sys.modules[full]
        raise
    return module
