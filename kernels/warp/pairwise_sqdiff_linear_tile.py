"""Tiled fused pairwise layer (plain Warp): forward and backward as GEMMs per pixel tile.

``out[b] = W @ (E @ X_b)**2 + bias`` with ``X_b`` ``(K*D, HW)`` (row ``k*D + d``), ``W``
``(O, P*D)`` (column ``p*D + d``, pairs ``i < j`` in lexicographic order) and the constant
pair matrix ``E`` ``(P*D, K*D)``: row ``p*D + d`` holds +1 at column ``i*D + d`` and -1 at
``j*D + d``, so ``E @ X`` is every pairwise difference at once and its square the
``P*D`` channels the reference materialises. Here they live only in a tile.

``lin_fwd``: one block per ``(image, OT outputs, M pixels)``; the ``K*D`` predictions of the
tile's pixels are loaded once (``KP`` rows, zero-padded), then per chunk of ``PC`` pair rows
``D = E_chunk @ X`` (``PC x M``), squared, and ``acc += W_chunk @ D**2`` (``OT x M``). Every
operand is loaded with bounds checks (zeros past the edges), so ``K*D <= KP`` and any ``O``,
``P*D``, ``HW`` work without padding. Accumulation in ``type(scale)`` (float32 for
float16 / float32 I/O, float64 for float64): the differences of float16 inputs are formed
in float32. ``tile_matmul``: Warp's shared-memory GEMM, or cuBLASDx where libmathdx is on.

Backward, designed like the forward (the squares are recomputed, never stored; no atomics,
a fixed summation order):

- ``grad_x``: one block per ``(image, M pixels)``: per chunk, ``D = E_c @ X``,
  ``gS = W_c^T @ G`` (over ``OT``-row tiles of ``G``), ``gX += E_c^T @ (2 D * gS)``.
- ``grad_w``: one block per ``(OT outputs, PC pair rows, image x pixel split)``:
  ``part += G_tile @ ((E_c @ X_tile)**2)^T`` over its pixel tiles; the launcher sums the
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


@wp.kernel(enable_backward=False)
def lin_fwd(x: wp.array3d(dtype=Any), e: wp.array2d(dtype=Any), weight: wp.array2d(dtype=Any),
            bias: wp.array2d(dtype=Any), out: wp.array3d(dtype=Any), scale: Any):
    """x ``(B, K*D, HW)``, e ``(P*D, K*D)`` (accumulator dtype), weight ``(O, P*D)``, bias
    ``(O, 1)``, out ``(B, O, HW)``; grid ``(B, ceil(O/OT), ceil(HW/M))``."""
    b, ot, qt = wp.tid()
    acc = wp.tile_zeros(shape=(OT, M), dtype=type(scale))
    xt = wp.tile_astype(wp.tile_load(x[b], shape=(KP, M), offset=(0, qt * M)), type(scale))
    chunks = (weight.shape[1] + PC - 1) // PC
    for c in range(chunks):
        et = wp.tile_load(e, shape=(PC, KP), offset=(c * PC, 0))
        st = wp.tile_map(_sq, wp.tile_matmul(et, xt))
        wt = wp.tile_astype(wp.tile_load(weight, shape=(OT, PC), offset=(ot * OT, c * PC)), type(scale))
        wp.tile_matmul(wt, st, acc)
    bt = wp.tile_astype(wp.tile_load(bias, shape=(OT, 1), offset=(ot * OT, 0)), type(scale))
    r = acc + wp.tile_broadcast(bt, shape=(OT, M))
    wp.tile_store(out[b], wp.tile_astype(r, out.dtype), offset=(ot * OT, qt * M))


@wp.func
def _twice_product(a: Any, b: Any):
    return type(a)(2.0) * a * b


@wp.kernel(enable_backward=False)
def grad_x(x: wp.array3d(dtype=Any), e: wp.array2d(dtype=Any), e_t: wp.array2d(dtype=Any),
           weight_t: wp.array2d(dtype=Any), g: wp.array3d(dtype=Any), gx: wp.array3d(dtype=Any), scale: Any):
    """x, gx ``(B, K*D, HW)``; e ``(P*D, K*D)``, e_t its transpose; weight_t ``(P*D, O)``;
    g ``(B, O, HW)``; grid ``(B, ceil(HW/M))``."""
    b, qt = wp.tid()
    xt = wp.tile_astype(wp.tile_load(x[b], shape=(KP, M), offset=(0, qt * M)), type(scale))
    gacc = wp.tile_zeros(shape=(KP, M), dtype=type(scale))
    chunks = (weight_t.shape[0] + PC - 1) // PC
    otiles = (weight_t.shape[1] + OT - 1) // OT
    for c in range(chunks):
        dc = wp.tile_matmul(wp.tile_load(e, shape=(PC, KP), offset=(c * PC, 0)), xt)
        gs = wp.tile_zeros(shape=(PC, M), dtype=type(scale))
        for o in range(otiles):
            wt = wp.tile_astype(wp.tile_load(weight_t, shape=(PC, OT), offset=(c * PC, o * OT)), type(scale))
            gt = wp.tile_astype(wp.tile_load(g[b], shape=(OT, M), offset=(o * OT, qt * M)), type(scale))
            wp.tile_matmul(wt, gt, gs)
        gd = wp.tile_map(_twice_product, dc, gs)
        wp.tile_matmul(wp.tile_load(e_t, shape=(KP, PC), offset=(0, c * PC)), gd, gacc)
    wp.tile_store(gx[b], wp.tile_astype(gacc, gx.dtype), offset=(0, qt * M))


@wp.kernel(enable_backward=False)
def grad_w(x: wp.array3d(dtype=Any), e: wp.array2d(dtype=Any), g: wp.array3d(dtype=Any),
           part: wp.array3d(dtype=Any), steps: int, scale: Any):
    """part ``(B*S, O, P*D)`` (accumulator dtype): split ``s`` of image ``b`` sums pixel tiles
    ``s*steps .. s*steps + steps - 1``; grid ``(ceil(O/OT), ceil(P*D/PC), B*S)``."""
    ot, c, bs = wp.tid()
    nsplit = part.shape[0] // x.shape[0]
    b = bs // nsplit
    s = bs - b * nsplit
    ec = wp.tile_load(e, shape=(PC, KP), offset=(c * PC, 0))
    acc = wp.tile_zeros(shape=(OT, PC), dtype=type(scale))
    for t in range(steps):
        q0 = (s * steps + t) * M
        xt = wp.tile_astype(wp.tile_load(x[b], shape=(KP, M), offset=(0, q0)), type(scale))
        sc = wp.tile_map(_sq, wp.tile_matmul(ec, xt))
        gt = wp.tile_astype(wp.tile_load(g[b], shape=(OT, M), offset=(ot * OT, q0)), type(scale))
        wp.tile_matmul(gt, wp.tile_transpose(sc), acc)
    wp.tile_store(part[bs], acc, offset=(ot * OT, c * PC))


def _a(n, t):
    return wp.array(dtype=t, ndim=n)


_c.overload_all(lin_fwd, lambda io, acc: {"x": _a(3, io), "e": _a(2, acc), "weight": _a(2, io), "bias": _a(2, io),
                                          "out": _a(3, io), "scale": acc})
_c.overload_all(grad_x, lambda io, acc: {"x": _a(3, io), "e": _a(2, acc), "e_t": _a(2, acc), "weight_t": _a(2, io),
                                         "g": _a(3, io), "gx": _a(3, io), "scale": acc})
_c.overload_all(grad_w, lambda io, acc: {"x": _a(3, io), "e": _a(2, acc), "g": _a(3, io), "part": _a(3, acc),
                                         "steps": int, "scale": acc})
