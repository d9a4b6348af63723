"""Warp launchers of the pyramid lookup (kernels: ``kernels/warp/corr_lookup.py``).

Forward: one launch per group of up to four levels (one launch for the usual L <= 4),
one thread per output element. Backward: one launch per level, one thread per gradient
element gathering the taps that read it (deterministic, no atomics, no zero-fill).
``coords`` is a constant and gets no gradient (see ``corr_lookup``'s docstring).
Flow levels are passed as ``(B, H*W, H_l, W_l)`` views (Warp arrays have at most 4 dims).
"""

from __future__ import annotations

import torch

from twins_rt.ops import _warp_runtime as rt
from twins_rt.ops.corr_lookup.reference import check_levels

_GROUP = 4  # level slots per forward launch (v0..v3 in the kernel)


def _level4(v: torch.Tensor, mode: str) -> torch.Tensor:
    if mode == "stereo":
        return v
    if mode == "flow":
        b, h, w, hl, wl = v.shape
        return v.reshape(b, h * w, hl, wl)
    raise ValueError(f"mode must be 'stereo' or 'flow', got {mode!r}")


def forward(coords: torch.Tensor, *levels: torch.Tensor, radius: int, mode: str) -> torch.Tensor:
    """stereo ``(B, L*(2r+1), H, W)``, flow ``(B, L*(2r+1)**2, H, W)``."""
    check_levels(levels, mode)
    k = rt.kernels("corr_lookup")
    coords = coords.to(rt.acc_dtype(levels[0].dtype))  # positions in the accumulator dtype (float32 for half)
    b, _, h, w = coords.shape
    per = (2 * radius + 1) if mode == "stereo" else (2 * radius + 1) ** 2
    kernel = k.stereo_fwd if mode == "stereo" else k.flow_fwd
    out = torch.empty((b, len(levels) * per, h, w), device=coords.device, dtype=levels[0].dtype)
    c = rt.arr(coords)
    o = rt.arr(out)
    for l0 in range(0, len(levels), _GROUP):
        group = [rt.arr(_level4(v, mode)) for v in levels[l0:l0 + _GROUP]]
        nl = len(group)
        group += [group[0]] * (_GROUP - nl)
        rt.launch(kernel, (b, nl * per, h, w), [c, *group, o, radius, l0 * per, rt.acc(coords.dtype, 2.0 ** -l0)],
                  coords.device)
    return out


def backward(grad: torch.Tensor, coords: torch.Tensor, *levels: torch.Tensor, needs_grad: tuple[bool, ...],
             radius: int, mode: str) -> tuple[torch.Tensor | None, ...]:
    """``(None, g_level0, g_level1, ...)``; each level gradient is dense and deterministic."""
    k = rt.kernels("corr_lookup")
    coords = coords.to(rt.acc_dtype(levels[0].dtype))
    b, _, h, w = coords.shape
    per = (2 * radius + 1) if mode == "stereo" else (2 * radius + 1) ** 2
    c, g = rt.arr(coords), rt.arr(grad)
    grads: list[torch.Tensor | None] = [None]
    for l, v in enumerate(levels):
        if not needs_grad[1 + l]:
            grads.append(None)
            continue
        gv = torch.empty_like(v)
        g4 = _level4(gv, mode)
        scale = rt.acc(coords.dtype, 2.0 ** -l)
        if mode == "stereo":
            rt.launch(k.stereo_bwd, g4.shape, [c, g, rt.arr(g4), radius, l * per, scale], coords.device)
        else:
            rt.launch(k.flow_bwd, g4.shape, [c, g, rt.arr(g4), w, radius, l * per, scale], coords.device)
        grads.append(gv)
    return tuple(grads)
