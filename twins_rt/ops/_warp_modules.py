"""Warp's initialisation and the kernel modules of ``kernels/warp/`` with their module options.

The layer below both the launch path (:mod:`twins_rt.ops._warp_runtime`) and the kernel
bundles (:mod:`twins_rt.ops._aot`): the launch path imports the bundle code, which imports
this module, and nothing imports back up (one direction, no import circle).

Kernel modules are named by the op they serve, as the OpenCL sources are:
``corr_volume``, ``corr_lookup``, ``corr_lookup_fused``, ``linear_attention``,
``pairwise_sqdiff`` (also the scalar forward of ``pairwise_sqdiff_linear``, as
``opencl/pairwise.cl`` serves both), and ``<op>_tile`` for an op's second module whose
kernels run at the tile block size (``corr_lookup_fused_tile``,
``pairwise_sqdiff_linear_tile``); ``common`` holds the shared functions.

One CUDA variant per kernel module: Warp hashes (and compiles) a module once per
``block_dim``, so every launch into a module uses that module's own ``block_dim`` option,
fixed in :func:`kernels`: the tile block size (``kernel_config`` switch
``tile_block_dim``) for the modules in :data:`TILED_MODULES`, Warp's 256 for the rest.
That is also the variant ``twins-rt build-kernels`` builds ahead of time. The block size
and ``warp_mathdx`` are fixed for the process when the first module loads
(:func:`twins_rt.kernel_config.fix`).
"""

from __future__ import annotations

from functools import cache
from types import ModuleType

import warp as wp  # ImportError here marks the backend unavailable (see _registry._probe_warp)

from twins_rt import kernel_config
from twins_rt._kernel_loader import warp_module

#: the block sizes the ``tile_block_dim`` switch may select for the tile modules
TILE_BLOCK_DIM_CHOICES = (128, 256)

# Threads per block of tiled kernels on CUDA (tile ops run serially on the CPU):
# ``tile_block_dim`` = 128 (default) or 256. At 128 every float32 / float16 tile kernel of
# linear_attention and pairwise_sqdiff_linear_tile needs 255 registers per thread and spills
# (16-256 bytes of local memory per thread); at 256 none spills (the 64x64 register tiles
# spread over twice the threads) at the same 8 resident warps per SM, and corr_volume /
# corr_lookup_fused_tile keep more warps resident (benchmarks/kernel_resources.py on the
# sm_90 bundles, benchmarks/results/kernel-resources-sm90/). Which is faster is for a GPU to
# tell: the device plan (``benchmarks/plans/session.toml``) times both (a second bundle, built at 256, holds the 256 variants).

# Kernel modules with tile kernels: their module option ``block_dim`` is the tile block size,
# so their plain launches (e.g. ``rowstats``) share the tile kernels' variant (one build, not two).
TILED_MODULES = frozenset({"corr_lookup_fused_tile", "corr_volume", "linear_attention",
                           "pairwise_sqdiff_linear_tile"})
DEFAULT_BLOCK_DIM = 256  # Warp's own module default


def tile_block_dim() -> int:
    """The tile modules' CUDA block size, fixed for the process at its first use."""
    return kernel_config.fix("tile_block_dim")


def module_block_dim(name: str) -> int:
    """The CUDA ``block_dim`` of every launch into ``kernels/warp/<name>.py``."""
    return tile_block_dim() if name in TILED_MODULES else DEFAULT_BLOCK_DIM


@cache
def _init() -> str | None:
    # Warp 1.19 has no ``quiet``: a WARNING threshold drops the init banner and the
    # per-module compile/load lines; warnings and errors still print.
    wp.config.log_level = wp.LOG_WARNING
    try:  # a bad value makes Warp unavailable, with the reason (not an exception in dispatch)
        kernel_config.get("tile_block_dim")
        kernel_config.get("warp_mathdx")
    except kernel_config.KernelConfigError as exc:
        return str(exc)
    try:
        wp.init()
    except Exception as exc:  # noqa: BLE001  (any native init failure: report it, do not crash dispatch)
        return f"Warp failed to initialise ({type(exc).__name__}: {exc}); fix: reinstall warp-lang==1.19.0"
    if wp.get_device("cpu") is None:
        return "Warp found no CPU device; fix: reinstall warp-lang==1.19.0"
    return None


def unavailable_reason() -> str | None:
    """``None`` when Warp initialises, else a reason with a fix."""
    return _init()


@cache
def fix_module_settings() -> None:
    """At the first module load: fix the block size and mathdx (Warp's global
    ``enable_mathdx_gemm``, part of every module hash) for the process."""
    tile_block_dim()
    wp.config.enable_mathdx_gemm = kernel_config.fix("warp_mathdx")


def kernels(name: str) -> ModuleType:
    """The Warp kernel module ``kernels/warp/<name>.py`` (after initialising Warp), with its
    module options fixed (``block_dim``: :func:`module_block_dim`)."""
    reason = _init()
    if reason is not None:
        raise RuntimeError(reason)
    fix_module_settings()
    module = warp_module(name)
    if name not in _OPTIONS_SET:
        wmod = wp.get_module(module.__name__)
        if wmod.options["block_dim"] != module_block_dim(name):
            wp.set_module_options({"block_dim": module_block_dim(name)}, module=module)
        _OPTIONS_SET.add(name)
    return module


_OPTIONS_SET: set[str] = set()
