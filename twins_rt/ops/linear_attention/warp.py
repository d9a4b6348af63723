"""Warp launchers of linear attention (kernels: ``kernels/warp/linear_attention.py``).

Forward, the ``attention_forward`` switch: ``tile`` (the default: 2 kernel launches + 1 torch sum,
split-K partials of ``SZ = phi(K)^T [V | 1]`` reduced deterministically, + ``attend``),
``simt`` (opt-in, D-61: ``state_simt`` over row chunks, their partials summed, + ``attend_simt``;
``V``'s ones column made in the kernel, no concatenated copy) or ``vec`` (opt-in, D-68, where
``D`` and ``E`` are multiples of 8: ``state_vec`` over row chunks into flat ``[S | z]``
partials, summed, + ``attend_vec``; every operand read as vectors of 8). The ``attention_backward`` switch:
``tile`` (the default, below), ``simt`` (opt-in, D-61: ``state_simt`` and ``gemm_simt``,
:func:`_backward_simt`) or ``vec`` (opt-in, D-69, ``D`` and ``E`` multiples of 8:
:func:`_backward_vec`). Backward gets the forward's output (saved for it,
``BACKWARD_USES_OUTPUT``), recomputes only ``SZ`` (``(B, D, E+1)``, too small to be worth a
second output of the op) and runs ``rowstats``, ``state`` (``gSZ = phi(Q)^T Gext``),
``gemm_nt_dphi`` twice (gq, gk) and ``gemm_phi_nn`` (gv). float16 I/O: state, partials and
``Gext`` accumulate in float32, and ``Gext`` is stored in float32 too (``g / den`` is about
1e-6 at N = 12800, subnormal in float16).
"""

from __future__ import annotations

import torch

from twins_rt import kernel_config
from twins_rt.ops import _warp_runtime as rt

BACKWARD_USES_OUTPUT = True

#: threads the simt state pass aims at (its row chunks: enough partials to fill an H100)
SIMT_THREADS = 65536
#: threads the vec state pass aims at: its partials are ``D*(E+1)`` values each (3.7 MB written
#: and read again at 100 chunks of the model's D = E = 96), so fewer than the simt pass's
VEC_THREADS = 16384
#: rows a chunk of the vec state pass: None = :data:`VEC_THREADS`' rule; tests set a small value
VEC_ROWS: int | None = None
#: rows a chunk of the simt state pass at most: None = :data:`SIMT_THREADS`' rule; tests set a
#: small value to force several partials
SIMT_ROWS: int | None = None


def _row_chunks(m: int, per_chunk: int, threads: int, rows: int | None) -> tuple[int, int]:
    """``(rows, chunks)`` of a register-blocked state pass over ``m`` rows whose chunks launch
    ``per_chunk`` threads each: about ``threads`` threads in all, at least 16 rows a chunk
    (``rows``, a test's override, wins)."""
    rows = max(16, rt.cdiv(m * per_chunk, threads)) if rows is None else rows
    return rows, max(1, rt.cdiv(m, rows))


def _sz(a: torch.Tensor, b1: torch.Tensor) -> torch.Tensor:
    """``phi(a)^T b1`` per batch, ``(B, D, E1)`` in the accumulator dtype."""
    k = rt.kernels("linear_attention")
    bsz, m, d = a.shape
    e1 = b1.shape[2]
    tiles = rt.cdiv(d, k.T) * rt.cdiv(e1, k.T)
    parts, steps = rt.split_reduction(rt.cdiv(m, k.TILE_K), bsz * tiles, a.device)
    part = torch.empty((bsz, parts, d, e1), device=a.device, dtype=rt.acc_dtype(a.dtype))
    rt.launch_tiled(k.state, (bsz * parts, rt.cdiv(d, k.T), rt.cdiv(e1, k.T)),
                    [rt.arr(a), rt.arr(b1), rt.arr(part), steps, rt.acc(a.dtype, 1.0)], a.device)
    return part[:, 0] if parts == 1 else part.sum(1)


def _ones_col(v: torch.Tensor) -> torch.Tensor:
    return torch.cat([v, v.new_ones(v.shape[:2] + (1,))], dim=2)


def _attend(q: torch.Tensor, sz: torch.Tensor, e: int, eps: float) -> torch.Tensor:
    k = rt.kernels("linear_attention")
    b, n, _ = q.shape
    out = torch.empty((b, n, e), device=q.device, dtype=q.dtype)
    rt.launch_tiled(k.attend, (b, rt.cdiv(n, k.T), rt.cdiv(e, k.T)),
                    [rt.arr(q), rt.arr(sz), rt.arr(out), rt.acc(q.dtype, eps)], q.device)
    return out


def _sz_simt(a: torch.Tensor, v: torch.Tensor, *, ones: bool = True) -> torch.Tensor:
    """``phi(a)^T [v | 1]`` (``ones``) or ``phi(a)^T v`` per batch, ``(B, D, E+1)`` or ``(B, D, E)``
    in the accumulator dtype, by ``state_simt`` over row chunks (their partials summed here in a
    fixed order)."""
    k = rt.kernels("linear_attention")
    bsz, m, d = a.shape
    e1 = v.shape[2] + int(ones)
    rows, parts = _row_chunks(m, bsz * rt.cdiv(d, k.RI) * rt.cdiv(e1, k.RJ), SIMT_THREADS, SIMT_ROWS)
    part = torch.empty((bsz, parts, d, e1), device=a.device, dtype=rt.acc_dtype(a.dtype))
    rt.launch(k.state_simt, (bsz * parts, rt.cdiv(d, k.RI), rt.cdiv(e1, k.RJ)),
              [rt.arr(a), rt.arr(v), rt.arr(part), rows, rt.acc(a.dtype, 1.0)], a.device)
    return part[:, 0] if parts == 1 else part.sum(1)


def kernels_for(switch: str, d: int, e: int) -> str:
    """The kernels a call runs: the ``attention_forward`` or ``attention_backward`` switch's
    choice (``tile``, the default, ``simt`` or ``vec``); ``simt`` needs
    ``D, E >= 1`` (its clamped reads) and ``vec`` ``D`` and ``E`` multiples of ``VW`` (8), else
    ``tile``."""
    choice = kernel_config.get(switch)
    if choice not in kernel_config.SWITCHES[switch].choices:
        raise ValueError(f"{switch} must be {kernel_config.SWITCHES[switch].expected}, got {choice!r}")
    if choice == "simt":
        return "simt" if d >= 1 and e >= 1 else "tile"
    if choice == "vec":
        w = rt.kernels("linear_attention").VW
        return "vec" if d >= 1 and e >= 1 and d % w == 0 and e % w == 0 else "tile"
    if choice == "tile":
        return "tile"
    raise ValueError(f"{switch}: no kernels for {choice!r}")


def _gemm_simt(a: torch.Tensor, bm: torch.Tensor, z: torch.Tensor, out: torch.Tensor, *, phi_a: bool = False,
               ones_a: bool = False, dphi_z: bool = False) -> torch.Tensor:
    """``out = A' @ Bm`` (``* phi'(Z)``) by ``gemm_simt``; ``out``'s shape gives the rows and columns."""
    k = rt.kernels("linear_attention")
    b, r, c = out.shape
    rt.launch(k.gemm_simt, (b, rt.cdiv(r, k.RT), rt.cdiv(c, k.RJ)),
              [rt.arr(a), rt.arr(bm), rt.arr(z), rt.arr(out), int(phi_a), int(ones_a), int(dphi_z),
               rt.acc(out.dtype, 1.0)], out.device)
    return out


def _backward_simt(grad: torch.Tensor, q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, *,
                   needs_grad: tuple[bool, ...], eps: float, output: torch.Tensor | None
                   ) -> tuple[torch.Tensor | None, ...]:
    """The backward with ``state_simt`` and ``gemm_simt`` (``attention_backward = "simt"``):
    ``SZ`` without a ``[V | 1]`` copy, ``rowstats4``, then ``gq = (Gext @ SZ^T) * phi'(q)``,
    ``gSZ = phi(q)^T Gext``, ``gk = ([V | 1] @ gSZ^T) * phi'(k)``, ``gv = phi(K) @ gS`` (``SZ^T``
    and ``gSZ^T`` are small copies: ``(B, E+1, D)``)."""
    kk = rt.kernels("linear_attention")
    b, n, d = q.shape
    e = v.shape[2]
    dev = q.device
    sz = _sz_simt(k, v)
    out = forward(q, k, v, eps=eps) if output is None else output
    gext = torch.empty((b, n, e + 1), device=dev, dtype=rt.acc_dtype(q.dtype))
    rt.launch(kk.rowstats4, (b, n), [rt.arr(q), rt.arr(sz), rt.arr(out), rt.arr(grad), rt.arr(gext),
                                    rt.acc(q.dtype, eps)], dev)
    gq = gk = gv = None
    if needs_grad[0]:
        gq = _gemm_simt(gext, sz.transpose(1, 2).contiguous(), q, torch.empty_like(q), dphi_z=True)
    if needs_grad[1] or needs_grad[2]:
        gsz = _sz_simt(q, gext, ones=False)  # (B, D, E+1): gS | gz
        if needs_grad[1]:
            gk = _gemm_simt(v, gsz.transpose(1, 2).contiguous(), k, torch.empty_like(k), ones_a=True, dphi_z=True)
        if needs_grad[2]:
            gv = _gemm_simt(k, gsz, k, torch.empty_like(v), phi_a=True)  # gS = gSZ's first E columns
    return gq, gk, gv


def _vecs(t: torch.Tensor, w: int) -> torch.Tensor:
    """``(B, R, C)`` ``t`` as ``(B, R, C/w, w)`` with a contiguous last dimension and a 16-byte
    aligned first element (a copy only where ``t`` has neither), for :func:`rt.arr_vec`. Warp
    reads a vector element by element, so rows need no more than their element's alignment."""
    t = t if t.stride(-1) == 1 else t.contiguous()
    return rt.aligned16(t).unflatten(-1, (t.shape[-1] // w, w))


def _state_vec(a: torch.Tensor, v: torch.Tensor, w: torch.Tensor | None = None) -> torch.Tensor:
    """``[phi(a)^T v | phi(a)^T 1]`` per batch (``w`` given: ``phi(a)^T w`` for ``z``'s part), flat
    ``(B, D*E + D)`` in the accumulator dtype: ``state_vec`` / ``state_vec_w`` over row chunks of
    about :data:`VEC_THREADS` threads, the partials summed in a fixed order."""
    kk = rt.kernels("linear_attention")
    vw = kk.VW
    bsz, m, d = a.shape
    e = v.shape[2]
    rows, parts = _row_chunks(m, bsz * (d // vw) * (e // vw), VEC_THREADS, VEC_ROWS)
    part = torch.empty((bsz, parts, d * e + d), device=a.device, dtype=rt.acc_dtype(a.dtype))
    kernel = kk.state_vec if w is None else kk.state_vec_w
    rt.launch(kernel, (bsz * parts, d // vw, e // vw),
              [rt.arr_vec(_vecs(a, vw), vw), rt.arr_vec(_vecs(v, vw), vw),
               rt.arr(part[:, :, 0] if w is None else w),  # unread by state_vec
               rt.arr(part), rows, rt.acc(a.dtype, 1.0)], a.device)
    return part[:, 0] if parts == 1 else part.sum(1)


def _split_sz(sz: torch.Tensor, d: int, e: int, vw: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The flat ``[S | z]`` as ``S`` ``(B, D, E/vw, vw)`` and ``z`` ``(B, D)`` views."""
    return sz[:, :d * e].view(sz.shape[0], d, e // vw, vw), sz[:, d * e:]


def _rows_vec(kernel, a: torch.Tensor, m4: torch.Tensor, zz: torch.Tensor, out: torch.Tensor, *,
              w: torch.Tensor | None = None, x: torch.Tensor | None = None, eps: float = 0.0) -> torch.Tensor:
    """One of the vec row kernels into ``out`` ``(B, R, J)``; ``m4`` is ``M`` as vectors, ``w``
    the grad epilogue's row weights (None: ones), ``x`` its ``phi'`` argument."""
    kk = rt.kernels("linear_attention")
    vw = kk.VW
    b, r, j = out.shape
    rt.launch(kernel, (b, rt.cdiv(r, kk.RV), j // vw),
              [rt.arr_vec(_vecs(a, vw), vw), rt.arr_vec(m4, vw), rt.arr(zz), rt.arr(zz if w is None else w),
               int(w is not None), rt.arr(out if x is None else x), rt.arr(out), rt.acc(out.dtype, eps)], out.device)
    return out


def _forward_vec(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, *, eps: float) -> torch.Tensor:
    """``state_vec`` then ``attend_vec`` (``attention_forward = "vec"``, D-68)."""
    kk = rt.kernels("linear_attention")
    d, e = k.shape[2], v.shape[2]
    s4, z = _split_sz(_state_vec(k, v), d, e, kk.VW)
    out = torch.empty((q.shape[0], q.shape[1], e), device=q.device, dtype=q.dtype)
    return _rows_vec(kk.attend_vec, q, s4, z, out, eps=eps)


def _backward_vec(grad: torch.Tensor, q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, *,
                  needs_grad: tuple[bool, ...], eps: float, output: torch.Tensor | None
                  ) -> tuple[torch.Tensor | None, ...]:
    """The backward in the vec kernels (``attention_backward = "vec"``, D-69): ``[S | z]`` again
    (``state_vec``), ``rowstats_vec`` (``gs = g / den``, ``cneg = -c``), then ``gq = (gs S^T +
    cneg z^T) * phi'(q)`` and ``gk = (V gS^T + 1 gz^T) * phi'(k)`` (``grad_rows_vec``, ``S`` and
    ``gS`` read transposed), ``[gS | gz] = phi(q)^T [gs | cneg]`` (``state_vec_w``) and ``gv =
    phi(K) gS`` (``rows_phi_vec``): no ``[V | 1]``, ``Gext`` or transposed copies."""
    kk = rt.kernels("linear_attention")
    vw = kk.VW
    b, n, d = q.shape
    e = v.shape[2]
    s4, z = _split_sz(_state_vec(k, v), d, e, vw)
    out = _rows_vec(kk.attend_vec, q, s4, z, torch.empty((b, n, e), device=q.device, dtype=q.dtype),
                    eps=eps) if output is None else output
    acc = rt.acc_dtype(q.dtype)
    gs = torch.empty((b, n, e), device=q.device, dtype=acc)
    cneg = torch.empty((b, n), device=q.device, dtype=acc)
    rt.launch(kk.rowstats_vec, (b, n), [rt.arr_vec(_vecs(q, vw), vw), rt.arr(z), rt.arr_vec(_vecs(out, vw), vw),
                                       rt.arr_vec(_vecs(grad, vw), vw), rt.arr(gs), rt.arr(cneg), rt.acc(q.dtype, eps)],
              q.device)
    gq = gk = gv = None
    if needs_grad[0]:
        gq = _rows_vec(kk.grad_rows_vec, gs, s4, z, torch.empty_like(q), w=cneg, x=q)
    if needs_grad[1] or needs_grad[2]:
        gs4, gz = _split_sz(_state_vec(q, gs, cneg), d, e, vw)
        if needs_grad[1]:
            gk = _rows_vec(kk.grad_rows_vec, v, gs4, gz, torch.empty_like(k), x=k)
        if needs_grad[2]:
            gv = _rows_vec(kk.rows_phi_vec, k, gs4, gz, torch.empty_like(v))
    return gq, gk, gv


def forward(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, *, eps: float) -> torch.Tensor:
    """``(B,N,D), (B,M,D), (B,M,E) -> (B,N,E)``."""
    chosen = kernels_for("attention_forward", q.shape[2], v.shape[2])
    if chosen == "vec":
        return _forward_vec(q, k, v, eps=eps)
    if chosen == "simt":
        kk = rt.kernels("linear_attention")
        sz = _sz_simt(k, v)
        b, n, _ = q.shape
        out = torch.empty((b, n, v.shape[2]), device=q.device, dtype=q.dtype)
        rt.launch(kk.attend_simt, (b, rt.cdiv(n, kk.RT), rt.cdiv(v.shape[2], kk.RJ)),
                  [rt.arr(q), rt.arr(sz), rt.arr(out), rt.acc(q.dtype, eps)], q.device)
        return out
    sz = _sz(k, _ones_col(v))
    return _attend(q, sz, v.shape[2], eps)


def backward(grad: torch.Tensor, q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, *,
             needs_grad: tuple[bool, ...], eps: float, output: torch.Tensor | None = None
             ) -> tuple[torch.Tensor | None, ...]:
    """``(gq, gk, gv)``; ``output`` is the forward's (recomputed when not given)."""
    chosen = kernels_for("attention_backward", q.shape[2], v.shape[2])
    if chosen == "vec":
        return _backward_vec(grad, q, k, v, needs_grad=needs_grad, eps=eps, output=output)
    if chosen == "simt":
        return _backward_simt(grad, q, k, v, needs_grad=needs_grad, eps=eps, output=output)
    kk = rt.kernels("linear_attention")
    b, n, d = q.shape
    e = v.shape[2]
    dev = q.device
    vext = _ones_col(v)
    sz = _sz(k, vext)
    out = _attend(q, sz, e, eps) if output is None else output
    # Gext in the accumulator dtype (float32 for float16 I/O): g / den is about 1e-6 at N = 12800,
    # subnormal in float16 (kernels/warp/linear_attention.py)
    gext = torch.empty((b, n, e + 1), device=dev, dtype=rt.acc_dtype(q.dtype))
    rt.launch(kk.rowstats, (b, n), [rt.arr(q), rt.arr(sz), rt.arr(out), rt.arr(grad), rt.arr(gext),
                                   rt.acc(q.dtype, eps)], dev)
    one = rt.acc(q.dtype, 1.0)
    gq = gk = gv = None
    if needs_grad[0]:
        gq = torch.empty_like(q)
        rt.launch_tiled(kk.gemm_nt_dphi, (b, rt.cdiv(n, kk.T), rt.cdiv(d, kk.T)),
                        [rt.arr(gext), rt.arr(sz), rt.arr(q), rt.arr(gq), one], dev)
    if needs_grad[1] or needs_grad[2]:
        gsz = _sz(q, gext)
        m = k.shape[1]
        if needs_grad[1]:
            gk = torch.empty_like(k)
            rt.launch_tiled(kk.gemm_nt_dphi, (b, rt.cdiv(m, kk.T), rt.cdiv(d, kk.T)),
                            [rt.arr(vext), rt.arr(gsz), rt.arr(k), rt.arr(gk), one], dev)
        if needs_grad[2]:
            gv = torch.empty_like(v)
            rt.launch_tiled(kk.gemm_phi_nn, (b, rt.cdiv(m, kk.T), rt.cdiv(e, kk.T)),
                            [rt.arr(k), rt.arr(gsz), rt.arr(gv), one], dev)
    return gq, gk, gv
