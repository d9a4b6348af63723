"""Warp launchers of the fused (no-volume) lookup (kernels: ``kernels/warp/fused.py``).

Forward, two passes: ``*_dots`` fills ``D`` (the ``2r+2`` / ``(2r+2)**2`` dot products per
pixel and level, accumulator dtype, O(output) memory; one launch per group of four
levels), then ``*_interp`` interpolates ``D`` into the output (one launch). Backward:
``*_interp_bwd`` (deterministic gather into ``gD``, the ``1/sqrt(C)`` applied inside), then
``grad`` (per group of four levels): ``g_f1`` deterministic, ``g_f2_l`` by float32/float64
``atomic_add`` (float16 inputs get float32 buffers, cast at the end). ``coords`` gets no gradient. The volume is
never allocated.
"""

from __future__ import annotations

import math

import torch

from twins_rt.ops import _warp_runtime as rt
from twins_rt.ops.corr_volume.reference import check_channels

_GROUP = 4


def _taps(radius: int, mode: str) -> int:
    n = 2 * radius + 2
    if mode == "stereo":
        return n
    if mode == "flow":
        return n * n
    raise ValueError(f"mode must be 'stereo' or 'flow', got {mode!r}")


def _groups(levels: tuple[torch.Tensor, ...]) -> list[tuple[int, list[torch.Tensor]]]:
    out = []
    for l0 in range(0, len(levels), _GROUP):
        group = list(levels[l0:l0 + _GROUP])
        out.append((l0, group + [group[0]] * (_GROUP - len(group))))
    return out


def _dots(f1: torch.Tensor, coords: torch.Tensor, levels: tuple[torch.Tensor, ...], radius: int,
          mode: str) -> torch.Tensor:
    k = rt.kernels("fused")
    b, c, h, w = f1.shape
    taps = _taps(radius, mode)
    dots = torch.empty((b, len(levels) * taps, h, w), device=f1.device, dtype=rt.acc_dtype(f1.dtype))
    kernel = k.stereo_dots if mode == "stereo" else k.flow_dots
    cscale = rt.acc(f1.dtype, 1.0 / math.sqrt(c))
    fa, ca, da = rt.arr(f1), rt.arr(coords), rt.arr(dots)
    for l0, group in _groups(levels):
        nl = min(_GROUP, len(levels) - l0)
        rt.launch(kernel, (b, nl * taps, h, w),
                  [fa, ca, *[rt.arr(g) for g in group], da, radius, l0 * taps, rt.acc(f1.dtype, 2.0 ** -l0), cscale],
                  f1.device)
    return dots


def forward(f1: torch.Tensor, coords: torch.Tensor, *levels: torch.Tensor, radius: int, mode: str) -> torch.Tensor:
    """``(B, L*(2r+1)[**2], H, W)``, equal to volume + pyramid + lookup."""
    check_channels(f1)
    coords = coords.to(rt.acc_dtype(f1.dtype))  # positions in the accumulator dtype (float32 for half)
    k = rt.kernels("fused")
    b, c, h, w = f1.shape
    per = (2 * radius + 1) if mode == "stereo" else (2 * radius + 1) ** 2
    dots = _dots(f1, coords, levels, radius, mode)
    out = torch.empty((b, len(levels) * per, h, w), device=f1.device, dtype=f1.dtype)
    kernel = k.stereo_interp if mode == "stereo" else k.flow_interp
    rt.launch(kernel, out.shape, [rt.arr(coords), rt.arr(dots), rt.arr(out), radius, rt.acc(f1.dtype, 1.0)], f1.device)
    return out


def backward(grad: torch.Tensor, f1: torch.Tensor, coords: torch.Tensor, *levels: torch.Tensor,
             needs_grad: tuple[bool, ...], radius: int, mode: str) -> tuple[torch.Tensor | None, ...]:
    """``(g_f1, None, g_f2_0, g_f2_1, ...)``."""
    coords = coords.to(rt.acc_dtype(f1.dtype))  # positions in the accumulator dtype (float32 for half)
    k = rt.kernels("fused")
    b, c, h, w = f1.shape
    taps = _taps(radius, mode)
    acc_dt = rt.acc_dtype(f1.dtype)
    gdots = torch.empty((b, len(levels) * taps, h, w), device=f1.device, dtype=acc_dt)
    kernel = k.stereo_interp_bwd if mode == "stereo" else k.flow_interp_bwd
    # gD carries the 1/sqrt(C) of D = <f1, f2> / sqrt(C) (applied inside the kernel).
    rt.launch(kernel, gdots.shape, [rt.arr(coords), rt.arr(grad), rt.arr(gdots), radius, rt.acc(f1.dtype, 1.0),
                                    rt.acc(f1.dtype, 1.0 / math.sqrt(c))], f1.device)
    gf1 = torch.empty_like(f1)
    g2 = [torch.zeros(v.shape, device=v.device, dtype=acc_dt) for v in levels]  # (separate: outputs of a custom op may not alias)
    for l0, group in _groups(levels):
        nl = min(_GROUP, len(levels) - l0)
        gg = g2[l0:l0 + _GROUP]
        gg = gg + [gg[0]] * (_GROUP - len(gg))
        rt.launch(k.grad, f1.shape,
                  [rt.arr(f1), rt.arr(coords), rt.arr(gdots), *[rt.arr(v) for v in group], *[rt.arr(v) for v in gg],
                   rt.arr(gf1), radius, l0, nl, int(mode == "flow"), int(l0 > 0), rt.acc(f1.dtype, 2.0 ** -l0)],
                  f1.device)
    g2_out = [g.to(f1.dtype) if g.dtype != f1.dtype else g for g in g2]
    return (gf1 if needs_grad[0] else None, None,
            *[g if n else None for g, n in zip(g2_out, needs_grad[2:])])
