"""Warp launchers of ``pairwise_sqdiff_linear`` (kernels: ``kernels/warp/pairwise.py``).

Never allocates the ``P*D`` channels of a whole image: ``lin_fwd`` forms each squared
difference in registers once per block of 8 outputs.

Backward (v2, decision): chunk by chunk of ``m`` pixels of one image (at most 16 MB and 1/8
of the image's ``P*D`` tensor per buffer), in the accumulator dtype (float32 for half inputs):

- ``S = sqdiff_fwd(x_chunk)`` ``(P*D, m)``, then ``g_weight += g_chunk @ S^T`` (one GEMM);
- ``Hs = weight^T @ g_chunk`` ``(P*D, m)`` (one GEMM) is the gradient w.r.t. the squared
  differences, and ``sqdiff_bwd`` turns it into ``g_preds`` of the chunk (one thread per
  prediction and pixel, a loop over its K-1 partners: no atomics);
- ``g_bias`` is one torch sum of ``grad``.

The v1 kernels did all of it as scalar loops per thread (``lin_bwd_preds``: O*(K-1) FMAs per
prediction and pixel; ``lin_bwd_weight``: per-chunk partial sums): 15.3 ms of backward at
K22 O64 640x320 on the H100 against the reference's 2.1 ms
(``benchmarks/results/h100-2026-12-16-session2``). v2 puts the O*P*D work of both gradients on
the GEMM library; the accumulation order is fixed (deterministic). Its GPU time has not been
measured yet.
"""

from __future__ import annotations

import torch

from twins_rt.ops import _warp_runtime as rt

_CHUNK_BYTES = 16 * 2**20  # per (P*D, m) buffer of a backward chunk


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


def _chunk_pixels(n: int, pd: int, itemsize: int) -> int:
    """Pixels per backward chunk: its two ``(P*D, m)`` buffers stay within
    :data:`_CHUNK_BYTES` each and within 1/8 of the whole ``P*D`` tensor of an image."""
    return max(1, min(n, max(256, min(_CHUNK_BYTES // max(pd * itemsize, 1), -(-n // 8)))))


def backward(grad: torch.Tensor, preds: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None, *,
             needs_grad: tuple[bool, ...]) -> tuple[torch.Tensor | None, ...]:
    """``(g_preds, g_weight, g_bias or None)``, chunk by chunk of pixels (see the module docstring)."""
    k = rt.kernels("pairwise")
    nk, b, d, h, w = preds.shape
    o, pd = weight.shape
    n = h * w
    acc = rt.acc_dtype(preds.dtype)
    one = rt.acc(preds.dtype, 1.0)
    want_p, want_w = needs_grad[0], needs_grad[1]
    gp = torch.empty_like(preds) if want_p else None
    gw = torch.zeros((o, pd), device=preds.device, dtype=acc) if want_w else None
    gb = grad.to(acc).sum((0, 2, 3)).to(preds.dtype) if bias is not None and needs_grad[2] else None
    if want_p or want_w:
        m = _chunk_pixels(n, pd, torch.finfo(acc).bits // 8)
        x4 = preds.reshape(nk, b, d, n)
        g3 = grad.reshape(b, o, n)
        gp4 = gp.view(nk, b, d, n) if want_p else None
        w_acc_t = weight.to(acc).T
        bufs: dict[int, tuple[torch.Tensor, ...]] = {}  # per chunk length: reused, nothing grows per chunk
        for bi in range(b):
            for s in range(0, n, m):
                e = min(s + m, n)
                if e - s not in bufs:
                    bufs[e - s] = tuple(torch.empty(shape, device=preds.device, dtype=acc) for shape in
                                        ((nk, 1, d, e - s), (1, pd // d, d, e - s), (nk, 1, d, e - s)))
                xs, sq, gx = bufs[e - s]
                xs.copy_(x4[:, bi:bi + 1, :, s:e])  # (K, 1, D, m), small
                gs = g3[bi, :, s:e].to(acc)  # (O, m)
                if want_w:
                    rt.launch(k.sqdiff_fwd, (1, d, e - s), [rt.arr(xs), rt.arr(sq), one], preds.device)
                    gw.addmm_(gs, sq.view(pd, e - s).T)
                if want_p:
                    torch.mm(w_acc_t, gs, out=sq.view(pd, e - s))  # d loss / d squared differences
                    rt.launch(k.sqdiff_bwd, xs.shape, [rt.arr(xs), rt.arr(sq), rt.arr(gx), one], preds.device)
                    gp4[:, bi, :, s:e] = gx[:, 0]
    return gp, (gw.to(preds.dtype) if gw is not None else None), gb
