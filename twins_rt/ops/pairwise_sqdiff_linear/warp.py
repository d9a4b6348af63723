"""Warp launchers of ``pairwise_sqdiff_linear`` (kernels: ``kernels/warp/pairwise.py``).

Never allocates the ``P*D`` channels: ``lin_fwd`` forms each squared difference in
registers once per block of 8 outputs; backward recomputes them for ``g_preds`` (``lin_bwd_preds``) and for the
weight / bias gradient (``lin_bwd_weight``: partial sums over pixel chunks, then one
deterministic torch sum over the chunks; the bias is the extra column ``P*D``).
"""

from __future__ import annotations

import torch

from twins_rt.ops import _warp_runtime as rt

_CHUNK = 2048  # pixels per partial sum of the weight gradient


def forward(preds: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None) -> torch.Tensor:
    """``(K,B,D,H,W), (O, P*D), (O,) | None -> (B, O, H, W)``."""
    k = rt.kernels("pairwise")
    nk, b, d, h, w = preds.shape
    o = weight.shape[0]
    out = torch.empty((b, o, h, w), device=preds.device, dtype=preds.dtype)
    bias_arr = bias if bias is not None else weight.new_zeros(1)
    rt.launch(k.lin_fwd, (b, rt.cdiv(o, 8), h * w), [rt.arr(preds.reshape(nk, b, d, h * w)), rt.arr(weight), rt.arr(bias_arr),
                                         int(bias is not None), rt.arr(out.view(b, o, h * w)),
                                         rt.acc(preds.dtype, 1.0)], preds.device)
    return out


def backward(grad: torch.Tensor, preds: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None, *,
             needs_grad: tuple[bool, ...]) -> tuple[torch.Tensor | None, ...]:
    """``(g_preds, g_weight, g_bias or None)``."""
    k = rt.kernels("pairwise")
    nk, b, d, h, w = preds.shape
    o, pd = weight.shape
    x4 = rt.arr(preds.reshape(nk, b, d, h * w))
    g3 = rt.arr(grad.reshape(b, o, h * w))
    one = rt.acc(preds.dtype, 1.0)
    gp = gw = gb = None
    if needs_grad[0]:
        gp = torch.empty_like(preds)
        rt.launch(k.lin_bwd_preds, (nk, b, d, h * w), [x4, rt.arr(weight), g3, rt.arr(gp.view(nk, b, d, h * w)), one],
                  preds.device)
    if needs_grad[1] or (bias is not None and needs_grad[2]):
        chunks = rt.cdiv(b * h * w, _CHUNK)
        part = torch.empty((chunks, o, pd + 1), device=preds.device, dtype=rt.acc_dtype(preds.dtype))
        rt.launch(k.lin_bwd_weight, part.shape, [x4, g3, rt.arr(part), _CHUNK, one], preds.device)
        total = part.sum(0).to(preds.dtype)
        gw = total[:, :pd].contiguous() if needs_grad[1] else None
        gb = total[:, pd].contiguous() if bias is not None and needs_grad[2] else None
    return gp, gw, gb
