"""OpenCL launchers of the fused (no-volume) lookup (``kernels/opencl/corr_lookup_fused.cl``).

Stereo pools in the kernels (the registry's ``pooled_fused_modes``: the public function
passes ``(f1, coords, f2)`` and ``num_levels``): ``fused_stereo_dots_pooled`` fills ``D``
``(B, L*T, H, W)`` for every level in one launch, summing level ``l``'s ``2**l`` level-0
features of a tap on the fly, and ``fused_stereo_interp_pooled`` writes every level's window
(2 launches forward, whatever ``L``). Backward: ``*_adjoint_pooled`` (``gD``, with the
pooling's ``1/2**l`` and the ``1/sqrt(C)`` folded in), ``*_grad_f1_pooled`` (one work-item per
element of ``f1``, written once) and ``*_grad_f2_pooled`` (one work-item owns a level-0 target
row and spreads every level's tap gradient onto its ``2**l`` positions: deterministic, no
atomics, the row zeroed in the kernel): 3 launches. No pooled copy of ``f2``, no torch pooling
and no per-level gradient buffer exist. The trade (decision, not timed on a GPU yet): a level-``l``
tap reads (and its gradient writes) ``2**l`` level-0 features, ``(2**L - 1) / L`` times the
per-level path's target traffic (2.3x at L = 3, from cache: the row is contiguous), and ``D``
holds every level at once ``(B, L*T, H, W)``.

Flow, per level ``l`` (pooled targets ``f2_l`` come from the op's torch pooling):

forward
    ``*_dots``: one work-item per (b, tap, h, w) computes ``<f1[b,:,h,w], f2_l[b,:,tap]>/sqrt(C)``
    for the ``T = 2r+2`` (stereo) / ``(2r+2)**2`` (flow) integer taps the window needs into a
    scratch ``D (B, T, H, W)``; ``*_interp``: one work-item per pixel interpolates the window.
backward
    ``*_adjoint``: ``gD`` = adjoint of the interpolation (gather, per tap);
    ``*_grad_f1``: one work-item per element of ``f1`` sums ``gD * f2_l`` over its taps,
    accumulating over levels (launches are ordered on one queue);
    ``*_grad_f2``: scatter of ``gD * f1`` onto the taps without atomics: stereo, one
    work-item owns a target row (b, c, h) and walks its W pixels; flow, one work-item owns
    a target image (b, c) and walks a chunk of pixels into its own partial slab, summed by
    ``sum_chunks`` (fixed order: deterministic).

Memory beyond inputs and outputs: ``D`` / ``gD`` (``B*T*H*W``, the size of the output) and,
for flow on GPUs, up to ``_FLOW_MAX_CHUNKS`` partial copies of one pooled level. The window
uses one ``floor`` per pixel and level (``x0 = floor(x / 2**l)``, ``ax = x / 2**l - x0``), as
``fused_lookup_torch`` does; it equals the reference lookup up to rounding.
"""

from __future__ import annotations

import math

import torch

from twins_rt.ops import _opencl_runtime as rt
from twins_rt.ops.corr_lookup_fused import launcher_levels
from twins_rt.ops.corr_volume.reference import check_channels

_PROGRAM = "corr_lookup_fused"
#: flow scatter of the f2 gradient: pixels per chunk and the most chunks (GPU devices);
#: CPU devices use one chunk (B*C work-items already fill the cores).
_FLOW_PIXELS_PER_CHUNK = 2048
_FLOW_MAX_CHUNKS = 8
#: tests set this to exercise the chunked path on the CPU (None: the rule above)
_FORCE_FLOW_CHUNKS: int | None = None


def _check(f1: torch.Tensor, levels: tuple[torch.Tensor, ...], mode: str) -> None:
    check_channels(f1)
    b, c, h, _ = f1.shape
    for i, f2l in enumerate(levels):
        if f2l.dim() != 4 or f2l.shape[:2] != (b, c) or (mode == "stereo" and f2l.shape[2] != h):
            raise ValueError(f"f2_levels[{i}] must be (B, C, {'H' if mode == 'stereo' else 'H_l'}, W_l) "
                             f"with B, C{', H' if mode == 'stereo' else ''} of f1 {tuple(f1.shape)}, "
                             f"got {tuple(f2l.shape)}")


def _flow_chunks(launch: rt.Launch, pixels: int) -> int:
    if _FORCE_FLOW_CHUNKS is not None:
        return max(1, min(_FORCE_FLOW_CHUNKS, pixels))
    if launch.cpu_device:
        return 1
    return max(1, min(_FLOW_MAX_CHUNKS, -(-pixels // _FLOW_PIXELS_PER_CHUNK)))


def _setup(f1: torch.Tensor, f2_levels: tuple[torch.Tensor, ...], radius: int, mode: str,
           num_levels: int | None) -> tuple:
    """Checks and the sizes both directions use: window ``n = 2r+1``, ``win`` outputs and
    ``taps`` dot products per level (stereo ``n``, ``n+1``; flow ``n**2``, ``(n+1)**2``)."""
    nl = launcher_levels(f2_levels, num_levels, mode)
    _check(f1, f2_levels, mode)
    b, c, h, w = f1.shape
    n = 2 * radius + 1
    win, taps = (n, n + 1) if mode == "stereo" else (n * n, (n + 1) ** 2)
    cscale = 1.0 / math.sqrt(c)  # c >= 1 (check_channels)
    return (b, c, h, w, radius, nl, win, taps, nl * win, cscale, rt.Launch(f1.device, f1.dtype, _PROGRAM))


def forward(f1: torch.Tensor, coords: torch.Tensor, *f2_levels: torch.Tensor, radius: int,
            mode: str, num_levels: int | None = None) -> torch.Tensor:
    """``f1`` ``(B,C,H,W)``, ``coords`` ``(B,1|2,H,W)``; stereo ``(f2,)`` (level 0) with
    ``num_levels``, flow ``f2_levels[l]`` ``(B,C,H_l,W_l)`` -> ``(B, L*(2r+1)[**2], H, W)``."""
    b, c, h, w, r, nl, win, taps, ct, cscale, launch = _setup(f1, f2_levels, radius, mode, num_levels)
    out = launch.output((b, ct, h, w))
    f1b, cb = launch.input(f1), launch.input(coords)
    if mode == "stereo":
        w0 = f2_levels[0].shape[3]
        dots = launch.scratch(b * nl * taps * h * w)
        launch.run_1d("fused_stereo_dots_pooled", b * nl * taps * h * w, f1b, launch.input(f2_levels[0]), cb,
                      dots, b, c, h, w, w0, nl, r, cscale)
        launch.run_1d("fused_stereo_interp_pooled", b * h * w, dots, cb, out, b, h, w, w0, nl, r)
        launch.finish()
        return out.tensor
    dots = launch.scratch(b * taps * h * w)
    for lvl, f2l in enumerate(f2_levels):
        ls = 1.0 / 2**lvl
        hl, wl = f2l.shape[2], f2l.shape[3]
        launch.run_1d("fused_flow_dots", b * taps * h * w, f1b, launch.input(f2l), cb, dots, b, c, h, w, hl, wl, r,
                      ls, cscale)
        launch.run_1d("fused_flow_interp", b * h * w, dots, cb, out, b, h, w, hl, wl, r, lvl * win, ct, ls)
    launch.finish()
    return out.tensor


def backward(grad: torch.Tensor, f1: torch.Tensor, coords: torch.Tensor, *f2_levels: torch.Tensor,
             needs_grad: tuple[bool, ...], radius: int, mode: str,
             num_levels: int | None = None) -> tuple[torch.Tensor | None, ...]:
    """Stereo ``(g_f1, None, g_f2)``; flow ``(g_f1, None, g_f2_level_0, ..., g_f2_level_{L-1})``."""
    b, c, h, w, r, nl, win, taps, ct, cscale, launch = _setup(f1, f2_levels, radius, mode, num_levels)
    gb, f1b, cb = launch.input(grad), launch.input(f1), launch.input(coords)
    if mode == "stereo":
        want_f1, want_f2 = needs_grad[0], needs_grad[2]
        if not (want_f1 or want_f2):
            return None, None, None
        f2 = f2_levels[0]
        w0 = f2.shape[3]
        gdots = launch.scratch(b * nl * taps * h * w)
        launch.run_1d("fused_stereo_adjoint_pooled", b * nl * taps * h * w, gb, cb, gdots, b, h, w, w0, nl, r,
                      cscale)
        g_f1 = launch.output(tuple(f1.shape)) if want_f1 else None
        g_f2 = launch.output(tuple(f2.shape)) if want_f2 else None  # zeroed row by row in the kernel
        if g_f1 is not None:
            launch.run_1d("fused_stereo_grad_f1_pooled", f1.numel(), gdots, launch.input(f2), cb, g_f1,
                          b, c, h, w, w0, nl, r)
        if g_f2 is not None:
            launch.run_1d("fused_stereo_grad_f2_pooled", b * c * h, gdots, f1b, cb, g_f2, b, c, h, w, w0, nl, r)
        launch.finish()
        return (None if g_f1 is None else g_f1.tensor, None, None if g_f2 is None else g_f2.tensor)
    gdots = launch.scratch(b * taps * h * w)
    g_f1 = launch.output(tuple(f1.shape), zero=True) if needs_grad[0] else None
    g_levels: list[rt.Output | None] = []
    first_f1 = True
    for lvl, f2l in enumerate(f2_levels):
        want_f2 = needs_grad[2 + lvl]
        if g_f1 is None and not want_f2:
            g_levels.append(None)
            continue
        ls = 1.0 / 2**lvl
        hl, wl = f2l.shape[2], f2l.shape[3]
        f2b = launch.input(f2l)
        g_f2 = launch.output(tuple(f2l.shape), zero=True) if want_f2 else None
        g_levels.append(g_f2)
        launch.run_1d("fused_flow_adjoint", b * taps * h * w, gb, cb, gdots, b, h, w, hl, wl, r,
                      lvl * win, ct, ls, cscale)
        if g_f1 is not None:
            launch.run_1d("fused_flow_grad_f1", f1.numel(), gdots, f2b, cb, g_f1, b, c, h, w, hl, wl, r,
                          ls, 0 if first_f1 else 1)
        if g_f2 is not None:
            chunks = _flow_chunks(launch, h * w)
            per = -(-(h * w) // chunks)
            if chunks == 1:
                launch.run_1d("fused_flow_grad_f2", b * c, gdots, f1b, cb, g_f2, b, c, h, w, hl, wl, r,
                              ls, 1, per)
            else:
                numel = f2l.numel()
                partial = launch.scratch(chunks * numel, zero=True)
                launch.run_1d("fused_flow_grad_f2", chunks * b * c, gdots, f1b, cb, partial, b, c, h, w,
                              hl, wl, r, ls, chunks, per)
                launch.run_1d("sum_chunks", numel, partial, g_f2, numel, chunks)
        first_f1 = False
    launch.finish()
    return (None if g_f1 is None else g_f1.tensor, None,
            *(None if g is None else g.tensor for g in g_levels))


def unsupported(*, device: torch.device, dtype: torch.dtype, mode: str, radius: int, num_levels: int,
                channels: int) -> list[str]:
    """No input-specific limits beyond the device's (work-group of 64)."""
    return rt.device_reasons(device, dtype)
