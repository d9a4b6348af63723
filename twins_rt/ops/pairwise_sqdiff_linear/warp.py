"""Warp launchers of ``pairwise_sqdiff_linear`` (kernels: ``kernels/warp/pairwise_sqdiff_linear_tile.py``,
``kernels/warp/pairwise_sqdiff.py``).

Never allocates the ``P*D`` channels of a whole image. Forward (decision D-47): by default
``pairwise_sqdiff.lin_fwd_wide``, any ``K``, ``D`` and ``O``: a thread per pixel and block of 64
outputs forms each squared difference once and feeds 64 register accumulators, the weight
read as vec4 from a transposed, padded copy (``wide_weight``: four multiply-adds per load, the
loads uniform across a warp). ``pairwise_forward = "px4"`` (opt-in, D-65):
``pairwise_sqdiff.lin_fwd_px4``, a thread per 16 outputs and 4 consecutive pixels, its operands
Warp vectors (``px4_weight``; the predictions padded to whole vectors of 4 pixels), so each
weight read serves four pixels. With ``pairwise_forward = "tile"``, where
``K*D <= 32`` (every model configuration: K = 12, D = 1 or 2; the benchmark's K = 22 and 32
stereo), the tiled kernel ``pairwise_sqdiff_linear_tile.lin_fwd`` forms the differences of a pixel tile
as one GEMM with the constant pair matrix ``E`` and feeds their squares to a second GEMM
with ``W`` (the ``O*P*D`` multiply-adds on ``tile_matmul``). Larger ``K*D``, or
``TWINS_RT_PAIRWISE_FORWARD=simt``, use the scalar kernel ``pairwise_sqdiff.lin_fwd`` (each squared
difference formed in registers once per block of 8 outputs; 1.57 ms at K22 O64 640x320 on
an H100 against the reference's 0.78 ms, ``benchmarks/results/h100-2026-12-16-session4``).
The tiled kernel's GPU time has not been measured yet.

Backward on the tiled path: ``pairwise_sqdiff_linear_tile.grad_x`` (per pixel tile, the squares recomputed)
and ``pairwise_sqdiff_linear_tile.grad_w`` (split-pixel partials summed by torch in a fixed order), no
atomics; ``g_bias`` is one torch sum of ``grad``. Not yet timed on a GPU.

Backward on the scalar path (v2, decision): chunk by chunk of ``m`` pixels of one image (at most 16 MB and 1/8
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
the GEMM library; the accumulation order is fixed (deterministic): 6.10 ms forward + backward
at K22 O64 640x320 on an H100 against the reference's 2.81 ms (``benchmarks/results/h100-2026-12-16-session4``, with ``lin_fwd``).
"""

from __future__ import annotations

import torch

from twins_rt import kernel_config
from twins_rt.ops import _warp_runtime as rt

_CHUNK_BYTES = 16 * 2**20  # per (P*D, m) buffer of a backward chunk


def forward_kernel() -> str:
    """The ``pairwise_forward`` switch (``TWINS_RT_PAIRWISE_FORWARD``, a profile's [kernels]
    key or an override): ``wide`` (default), ``px4`` (opt-in, D-65), ``tile`` or ``simt``."""
    return kernel_config.get("pairwise_forward")


_PAIR_MATRICES: dict[tuple, torch.Tensor] = {}


def pair_matrix(nk: int, d: int, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    """``E`` ``(P*D, K*D)``: row ``p*D + c`` is +1 at column ``i*D + c`` and -1 at ``j*D + c``
    for the ``p``-th pair ``i < j`` (lexicographic), so ``E @ X`` are the differences
    ``x_i - x_j`` in the weight's channel order. Cached per shape, dtype and device; built
    with a host-to-device copy, so the first call of a shape must not be inside a CUDA-graph
    capture (the engine's and the benchmarks' warm-up runs come first)."""
    key = (nk, d, dtype, device)
    e = _PAIR_MATRICES.get(key)
    if e is None:
        i, j = torch.triu_indices(nk, nk, offset=1)
        p = i.numel()
        e = torch.zeros(p, d, nk, d, dtype=dtype)
        rows = torch.arange(p)
        for c in range(d):
            e[rows, c, i, c] = 1.0
            e[rows, c, j, c] = -1.0
        e = _PAIR_MATRICES[key] = e.reshape(p * d, nk * d).to(device)
    return e


_PAIR_ROWS: dict[tuple, tuple[torch.Tensor, torch.Tensor]] = {}


def pair_rows(nk: int, d: int, chunk: int, device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
    """``(pi, pj)`` int32 ``(ceil(P*D/chunk)*chunk,)``: the ``X`` rows ``i*D + c`` and ``j*D + c``
    whose difference is pair row ``p*D + c`` (the nonzero columns of :func:`pair_matrix`'s row),
    -1 past ``P*D`` (the tiled kernels' gather reads 0 there). Cached like :func:`pair_matrix`
    (the first call of a shape copies host to device)."""
    key = (nk, d, chunk, device)
    rows = _PAIR_ROWS.get(key)
    if rows is None:
        i, j = torch.triu_indices(nk, nk, offset=1)
        c = torch.arange(d)
        pi = (i[:, None] * d + c).reshape(-1)
        pj = (j[:, None] * d + c).reshape(-1)
        pad = -(-pi.numel() // chunk) * chunk - pi.numel()
        rows = _PAIR_ROWS[key] = tuple(torch.cat([r, r.new_full((pad,), -1)]).to(torch.int32).to(device)
                                       for r in (pi, pj))
    return rows


def _rows(preds: torch.Tensor) -> torch.Tensor:
    """The tiled kernels' ``X``: ``(K, B, D, H, W)`` -> ``(B, K*D, H*W)``, row ``k*D + d`` (a copy)."""
    nk, b, d, h, w = preds.shape
    return preds.permute(1, 0, 2, 3, 4).reshape(b, nk * d, h * w)


def forward(preds: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None) -> torch.Tensor:
    """``(K,B,D,H,W), (O, P*D), (O,) | None -> (B, O, H, W)``."""
    choice = forward_kernel()
    if choice == "wide":
        return _forward_wide(preds, weight, bias)
    if choice == "px4":
        return _forward_px4(preds, weight, bias)
    if choice not in ("tile", "simt"):
        raise ValueError(f"pairwise_forward must be {kernel_config.SWITCHES['pairwise_forward'].expected}, got {choice!r}")
    if _tile_path(preds):
        return _forward_tile(preds, weight, bias)
    k = rt.kernels("pairwise_sqdiff")
    nk, b, d, h, w = preds.shape
    o = weight.shape[0]
    out = torch.empty((b, o, h, w), device=preds.device, dtype=preds.dtype)
    bias_arr = bias if bias is not None else weight.new_zeros(1)
    rt.launch(k.lin_fwd, (b, rt.cdiv(o, 8), h * w), [rt.arr(preds.reshape(nk, b, d, h * w)), rt.arr(weight), rt.arr(bias_arr),
                                         int(bias is not None), rt.arr(out.view(b, o, h * w)),
                                         rt.acc(preds.dtype, 1.0)], preds.device)
    return out


def _padded_weight(weight: torch.Tensor, block: int) -> torch.Tensor:
    """``weight`` ``(O, P*D)`` zero-padded to a multiple of ``block`` rows, in the accumulator
    dtype: what the wide and px4 forwards' operands are laid out from."""
    o, pd = weight.shape
    padded = weight.new_zeros((-(-o // block) * block, pd), dtype=rt.acc_dtype(weight.dtype))
    padded[:o] = weight
    return padded


def wide_weight(weight: torch.Tensor, block: int) -> torch.Tensor:
    """``(blocks, P*D, block/4, 4)``: :func:`_padded_weight` transposed so that each pair column's
    ``block`` outputs are ``block/4`` consecutive vec4 (``lin_fwd_wide``'s operand; one small copy
    per call)."""
    padded = _padded_weight(weight, block)
    return padded.view(-1, block // 4, 4, weight.shape[1]).permute(0, 3, 1, 2).contiguous()


def _forward_wide(preds: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None) -> torch.Tensor:
    k = rt.kernels("pairwise_sqdiff")
    nk, b, d, h, w = preds.shape
    o = weight.shape[0]
    wt = wide_weight(weight, k.OW)
    out = torch.empty((b, o, h, w), device=preds.device, dtype=preds.dtype)
    bias_arr = bias if bias is not None else weight.new_zeros(1)
    rt.launch(k.lin_fwd_wide, (b, wt.shape[0], h * w),
              [rt.arr(preds.reshape(nk, b, d, h * w)), rt.arr_vec4(wt), rt.arr(bias_arr), int(bias is not None),
               rt.arr(out.view(b, o, h * w)), rt.acc(preds.dtype, 1.0)], preds.device)
    return out


def px4_weight(weight: torch.Tensor, block: int) -> torch.Tensor:
    """``(P*D, blocks, block)``: :func:`_padded_weight` transposed, each pair column's outputs in
    vectors of ``block`` (``lin_fwd_px4``'s operand; one small copy per call)."""
    return _padded_weight(weight, block).t().contiguous().view(weight.shape[1], -1, block)


def _forward_px4(preds: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None) -> torch.Tensor:
    k = rt.kernels("pairwise_sqdiff")
    nk, b, d, h, w = preds.shape
    o, n = weight.shape[0], h * w
    wt = px4_weight(weight, k.OB)
    x = preds.reshape(nk, b, d, n)
    if n % k.PX:  # whole vectors of PX pixels (the padding's outputs are not stored)
        x = torch.nn.functional.pad(x, (0, k.PX - n % k.PX))
    x = rt.aligned16(x.contiguous().view(nk, b, d, -1, k.PX))
    out = torch.empty((b, o, h, w), device=preds.device, dtype=preds.dtype)
    bias_arr = bias if bias is not None else weight.new_zeros(1)
    rt.launch(k.lin_fwd_px4, (b, wt.shape[1], x.shape[3]),
              [rt.arr_vec(x, k.PX), rt.arr_vec(wt, k.OB), rt.arr(bias_arr), int(bias is not None),
               rt.arr(out.view(b, o, n)), rt.acc(preds.dtype, 1.0)], preds.device)
    return out


def _forward_tile(preds: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None) -> torch.Tensor:
    kt = rt.kernels("pairwise_sqdiff_linear_tile")
    nk, b, d, h, w = preds.shape
    o = weight.shape[0]
    x = _rows(preds)
    pi, pj = pair_rows(nk, d, kt.PC, preds.device)
    bias2 = (bias if bias is not None else weight.new_zeros(o)).reshape(o, 1)
    out = torch.empty((b, o, h, w), device=preds.device, dtype=preds.dtype)
    rt.launch_tiled(kt.lin_fwd, (b, rt.cdiv(o, kt.OT), rt.cdiv(h * w, kt.M)),
                    [rt.arr(x), rt.arr(pi), rt.arr(pj), rt.arr(weight), rt.arr(bias2), rt.arr(out.view(b, o, h * w)),
                     rt.acc(preds.dtype, 1.0)], preds.device)
    return out


def _chunk_pixels(n: int, pd: int, itemsize: int) -> int:
    """Pixels per backward chunk: its two ``(P*D, m)`` buffers stay within
    :data:`_CHUNK_BYTES` each and within 1/8 of the whole ``P*D`` tensor of an image."""
    return max(1, min(n, max(256, min(_CHUNK_BYTES // max(pd * itemsize, 1), -(-n // 8)))))


def _tile_path(preds: torch.Tensor) -> bool:
    """The tiled kernels serve this call: ``tile`` selected and ``K*D <= KP`` (32)."""
    return forward_kernel() == "tile" and _tiles_fit(preds)


def _tiles_fit(preds: torch.Tensor) -> bool:
    nk, _, d = preds.shape[:3]
    return nk * d <= rt.kernels("pairwise_sqdiff_linear_tile").KP


def _backward_tile(grad: torch.Tensor, preds: torch.Tensor, weight: torch.Tensor, *,
                   needs_grad: tuple[bool, ...]) -> tuple[torch.Tensor | None, torch.Tensor | None]:
    """``(g_preds, g_weight)`` by the tiled kernels."""
    kt = rt.kernels("pairwise_sqdiff_linear_tile")
    nk, b, d, h, w = preds.shape
    o, pd = weight.shape
    n = h * w
    acc = rt.acc_dtype(preds.dtype)
    one = rt.acc(preds.dtype, 1.0)
    x = _rows(preds)
    pi, pj = pair_rows(nk, d, kt.PC, preds.device)
    g3 = grad.reshape(b, o, n)
    gp = gw = None
    if needs_grad[0]:
        gx = torch.empty((b, nk * d, n), device=preds.device, dtype=preds.dtype)
        e_t = pair_matrix(nk, d, acc, preds.device).t()
        rt.launch_tiled(kt.grad_x, (b, rt.cdiv(n, kt.M)),
                        [rt.arr(x), rt.arr(pi), rt.arr(pj), rt.arr(e_t), rt.arr(e_t.abs()),
                         rt.arr(weight.t().contiguous()), rt.arr(g3), rt.arr(gx), one], preds.device)
        gp = gx.view(b, nk, d, h, w).permute(1, 0, 2, 3, 4).contiguous()
    if needs_grad[1]:
        grid = (rt.cdiv(o, kt.OT), rt.cdiv(pd, kt.PC))
        splits, steps = rt.split_reduction(rt.cdiv(n, kt.M), b * grid[0] * grid[1], preds.device)
        part = torch.empty((b * splits, o, pd), device=preds.device, dtype=acc)
        rt.launch_tiled(kt.grad_w, (*grid, b * splits),
                        [rt.arr(x), rt.arr(pi), rt.arr(pj), rt.arr(g3), rt.arr(part), steps, one], preds.device)
        gw = part.sum(0).to(preds.dtype)
    return gp, gw


def backward(grad: torch.Tensor, preds: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None, *,
             needs_grad: tuple[bool, ...]) -> tuple[torch.Tensor | None, ...]:
    """``(g_preds, g_weight, g_bias or None)``: the tiled kernels where they serve the call,
    else chunk by chunk of pixels around two GEMMs (see the module docstring)."""
    acc = rt.acc_dtype(preds.dtype)
    gb = grad.to(acc).sum((0, 2, 3)).to(preds.dtype) if bias is not None and needs_grad[2] else None
    if forward_kernel() != "simt" and _tiles_fit(preds):  # the tiled backward beside either kernel forward
        return (*_backward_tile(grad, preds, weight, needs_grad=needs_grad), gb)
    k = rt.kernels("pairwise_sqdiff")
    nk, b, d, h, w = preds.shape
    o, pd = weight.shape
    n = h * w
    one = rt.acc(preds.dtype, 1.0)
    want_p, want_w = needs_grad[0], needs_grad[1]
    gp = torch.empty_like(preds) if want_p else None
    gw = torch.zeros((o, pd), device=preds.device, dtype=acc) if want_w else None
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
