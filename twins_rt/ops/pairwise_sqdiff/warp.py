"""Warp launchers of ``pairwise_sqdiff`` (kernels: ``kernels/warp/pairwise_sqdiff.py``).

``preds`` ``(K, B, D, H, W)`` is viewed as ``(K, B, D, HW)`` and the output
``(B, P*D, H, W)`` as ``(B, P, D, HW)``. One launch forward, one backward (deterministic).
"""

from __future__ import annotations

import torch

from twins_rt.ops import _warp_runtime as rt


def forward(preds: torch.Tensor) -> torch.Tensor:
    """``(K, B, D, H, W) -> (B, P*D, H, W)``."""
    k = rt.kernels("pairwise_sqdiff")
    nk, b, d, h, w = preds.shape
    p = nk * (nk - 1) // 2
    out = torch.empty((b, p * d, h, w), device=preds.device, dtype=preds.dtype)
    rt.launch(k.sqdiff_fwd, (b, d, h * w), [rt.arr(preds.reshape(nk, b, d, h * w)),
                                            rt.arr(out.view(b, p, d, h * w)), rt.acc(preds.dtype, 1.0)], preds.device)
    return out


def backward(grad: torch.Tensor, preds: torch.Tensor, *, needs_grad: tuple[bool, ...]) -> tuple[torch.Tensor | None]:
    """``(g_preds,)``."""
    if not needs_grad[0]:
        return (None,)
    k = rt.kernels("pairwise_sqdiff")
    nk, b, d, h, w = preds.shape
    p = nk * (nk - 1) // 2
    gp = torch.empty_like(preds)
    x4 = preds.reshape(nk, b, d, h * w)
    rt.launch(k.sqdiff_bwd, x4.shape, [rt.arr(x4), rt.arr(grad.reshape(b, p, d, h * w)),
                                       rt.arr(gp.view(nk, b, d, h * w)), rt.acc(preds.dtype, 1.0)], preds.device)
    return (gp,)
