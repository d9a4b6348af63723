"""Tiled fused pairwise layer (plain Warp): forward and backward as GEMMs per pixel tile.

``out[b] = W @ (E @ X_b)**2 + bias`` with ``X_b`` ``(K*D, HW)`` (row ``k*D + d``), ``W``
``(O, P*D)`` (column ``p*D + d``, pairs ``i < j`` in lexicographic order) and the constant
pair matrix ``E`` ``(P*D, K*D)``: row ``p*D + d`` holds +1 at column ``i*D + d`` and -1 at
``j*D + d``, so ``E @ X`` is every pairwise difference at once and its square the
``P*D`` channels the reference materialises. Here they live only in a tile.

``lin_fwd``: one block per ``(image, OT outputs, M pixels)``; per chunk of ``PC`` pair rows
the chunk's differences ``D = x_i - x_j`` (``PC x M``) are gathered from the two prediction
rows of each pair (``tile_load_indexed``; this equals ``E_chunk @ X`` on finite input, but a
0 of ``E`` times a NaN / Inf prediction would make every pair of that pixel NaN where the
reference's differences touch only their own two), squared, and ``acc += W_chunk @ D**2``
(``OT x M``). Every
operand is loaded with bounds checks (zeros past the edges), so ``K*D <= KP`` and any ``O``,
``P*D``, ``HW`` work without padding. Accumulation in ``type(scale)`` (float32 for
float16 / float32 I/O, float64 for float64): the differences of float16 inputs are formed
in float32. ``tile_matmul``: Warp's shared-memory GEMM, or cuBLASDx where libmathdx is on.

Backward, designed like the forward (the squares are recomputed, never stored; no atomics,
a fixed summation order):

- ``grad_x``: one block per ``(image, M pixels)``: per chunk, ``D`` gathered as above,
  ``gS = W_c^T @ G`` (over ``OT``-row tiles of ``G``), ``gX += E_c^T @ (2 D * gS)`` on the
  finite terms, and rows with a non-finite term NaN (see ``grad_x``).
- ``grad_w``: one block per ``(OT outputs, PC pair rows, image x pixel split)``:
  ``part += G_tile @ (D_tile**2)^T`` over its pixel tiles; the launcher sums the
  split partials (``steps`` pixel tiles each) in a fixed order.
"""

from __future__ import annotations

from typing import Any

import warp as wp

from twins_rt._kernel_loader import warp_module

_c = warp_module("common")

KP = wp.constant(32)  # rows of X a tile holds: the kernel serves K*D <= 32
PC = wp.constant(32)  # pair rows per chunk
OT = wp.constant(64)  # outputs per block
M = wp.constant(64)  # pixels per block


@wp.func
def _sq(x: Any):
    return x * x


@wp.func
def _diffs(xb: wp.array2d(dtype=Any), pi: wp.array(dtype=int), pj: wp.array(dtype=int), c: int, q0: int,
           scale: Any):
    """The ``PC x M`` differences ``x[i_p] - x[j_p]`` of pair rows ``c*PC ..`` at pixels ``q0 ..``,
    gathered (``tile_load_indexed``; index -1 and pixels past the edge read 0). Not ``E @ X``:
    a 0 entry of ``E`` times a NaN or Inf prediction is NaN, which would spread one bad
    prediction to every pair; the reference's ``x_i - x_j`` touches only its own two."""
    ii = wp.tile_load(pi, shape=PC, offset=c * PC)
    jj = wp.tile_load(pj, shape=PC, offset=c * PC)
    a = wp.tile_astype(wp.tile_load_indexed(xb, indices=ii, shape=(PC, M), offset=(0, q0), axis=0), type(scale))
    b = wp.tile_astype(wp.tile_load_indexed(xb, indices=jj, shape=(PC, M), offset=(0, q0), axis=0), type(scale))
    return a - b


@wp.func
def _finite_or_zero(x: Any):
    return wp.where(wp.isfinite(x), x, type(x)(0.0))


@wp.func
def _nonfinite(x: Any):
    return wp.where(wp.isfinite(x), type(x)(0.0), type(x)(1.0))


@wp.func
def _nan_where_counted(x: Any, count: Any):
    return wp.where(count > type(x)(0.0), type(x)(wp.nan), x)


@wp.kernel(enable_backward=False)
def lin_fwd(x: wp.array3d(dtype=Any), pi: wp.array(dtype=int), pj: wp.array(dtype=int), weight: wp.array2d(dtype=Any),
            bias: wp.array2d(dtype=Any), out: wp.array3d(dtype=Any), scale: Any):
    """x ``(B, K*D, HW)``, pi / pj ``(chunks*PC,)`` the rows ``i*D + d`` / ``j*D + d`` of pair row
    ``p*D + d`` (-1 past ``P*D``), weight ``(O, P*D)``, bias ``(O, 1)``, out ``(B, O, HW)``;
    grid ``(B, ceil(O/OT), ceil(HW/M))``."""
    b, ot, qt = wp.tid()
    acc = wp.tile_zeros(shape=(OT, M), dtype=type(scale))
    chunks = (weight.shape[1] + PC - 1) // PC
    for c in range(chunks):
        st = wp.tile_map(_sq, _diffs(x[b], pi, pj, c, qt * M, scale))
        wt = wp.tile_astype(wp.tile_load(weight, shape=(OT, PC), offset=(ot * OT, c * PC)), type(scale))
        wp.tile_matmul(wt, st, acc)
    bt = wp.tile_astype(wp.tile_load(bias, shape=(OT, 1), offset=(ot * OT, 0)), type(scale))
    r = acc + wp.tile_broadcast(bt, shape=(OT, M))
    wp.tile_store(out[b], wp.tile_astype(r, out.dtype), offset=(ot * OT, qt * M))


@wp.func
def _twice_product(a: Any, b: Any):
    return type(a)(2.0) * a * b


@wp.kernel(enable_backward=False)
def grad_x(x: wp.array3d(dtype=Any), pi: wp.array(dtype=int), pj: wp.array(dtype=int), e_t: wp.array2d(dtype=Any),
           e_abs_t: wp.array2d(dtype=Any), weight_t: wp.array2d(dtype=Any), g: wp.array3d(dtype=Any),
           gx: wp.array3d(dtype=Any), scale: Any):
    """x, gx ``(B, K*D, HW)``; pi / pj as in ``lin_fwd``; e_t ``(K*D, P*D)`` the transposed pair
    matrix, e_abs_t its absolute value; weight_t ``(P*D, O)``; g ``(B, O, HW)``; grid
    ``(B, ceil(HW/M))``. ``gX = E^T @ gd`` runs on the finite part of ``gd`` (a 0 of ``E``
    times an Inf would be NaN in rows the pair does not touch); ``|E|^T @ [gd not finite]``
    counts a row's non-finite terms, and a row with any is NaN (the reference's is NaN or
    +-Inf there: non-finite exactly where the reference's is)."""
    b, qt = wp.tid()
    gacc = wp.tile_zeros(shape=(KP, M), dtype=type(scale))
    bad = wp.tile_zeros(shape=(KP, M), dtype=type(scale))
    chunks = (weight_t.shape[0] + PC - 1) // PC
    otiles = (weight_t.shape[1] + OT - 1) // OT
    for c in range(chunks):
        dc = _diffs(x[b], pi, pj, c, qt * M, scale)
        gs = wp.tile_zeros(shape=(PC, M), dtype=type(scale))
        for o in range(otiles):
            wt = wp.tile_astype(wp.tile_load(weight_t, shape=(PC, OT), offset=(c * PC, o * OT)), type(scale))
            gt = wp.tile_astype(wp.tile_load(g[b], shape=(OT, M), offset=(o * OT, qt * M)), type(scale))
            wp.tile_matmul(wt, gt, gs)
        gd = wp.tile_map(_twice_product, dc, gs)
        wp.tile_matmul(wp.tile_load(e_t, shape=(KP, PC), offset=(0, c * PC)), wp.tile_map(_finite_or_zero, gd), gacc)
        wp.tile_matmul(wp.tile_load(e_abs_t, shape=(KP, PC), offset=(0, c * PC)), wp.tile_map(_nonfinite, gd), bad)
    r = wp.tile_map(_nan_where_counted, gacc, bad)
    wp.tile_store(gx[b], wp.tile_astype(r, gx.dtype), offset=(0, qt * M))


@wp.kernel(enable_backward=False)
def grad_w(x: wp.array3d(dtype=Any), pi: wp.array(dtype=int), pj: wp.array(dtype=int), g: wp.array3d(dtype=Any),
           part: wp.array3d(dtype=Any), steps: int, scale: Any):
    """part ``(B*S, O, P*D)`` (accumulator dtype): split ``s`` of image ``b`` sums pixel tiles
    ``s*steps .. s*steps + steps - 1``; grid ``(ceil(O/OT), ceil(P*D/PC), B*S)``."""
    ot, c, bs = wp.tid()
    nsplit = part.shape[0] // x.shape[0]
    b = bs // nsplit
    s = bs - b * nsplit
    acc = wp.tile_zeros(shape=(OT, PC), dtype=type(scale))
    for t in range(steps):
        q0 = (s * steps + t) * M
        sc = wp.tile_map(_sq, _diffs(x[b], pi, pj, c, q0, scale))
        gt = wp.tile_astype(wp.tile_load(g[b], shape=(OT, M), offset=(ot * OT, q0)), type(scale))
        wp.tile_matmul(gt, wp.tile_transpose(sc), acc)
    wp.tile_store(part[bs], acc, offset=(ot * OT, c * PC))


def _a(n, t):
    return wp.array(dtype=t, ndim=n)


_IDX = wp.array(dtype=int)
_c.overload_all(lin_fwd, lambda io, acc: {"x": _a(3, io), "pi": _IDX, "pj": _IDX, "weight": _a(2, io),
                                          "bias": _a(2, io), "out": _a(3, io), "scale": acc})
_c.overload_all(grad_x, lambda io, acc: {"x": _a(3, io), "pi": _IDX, "pj": _IDX, "e_t": _a(2, acc),
                                         "e_abs_t": _a(2, acc), "weight_t": _a(2, io), "g": _a(3, io), "gx": _a(3, io),
                                         "scale": acc})
_c.overload_all(grad_w, lambda io, acc: {"x": _a(3, io), "pi": _IDX, "pj": _IDX, "g": _a(3, io), "part": _a(3, acc),
                                         "steps": int, "scale": acc})
