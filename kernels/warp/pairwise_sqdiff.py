"""Pairwise iteration differences (plain Warp), materialised and fused with a 1x1 conv.

``preds`` arrives as ``(K, B, D, HW)``; pairs ``i < j`` in lexicographic order, pair index
``p(i, j) = i*(2K-i-1)/2 + j-i-1``. Output channels ``p*D + d``.

- ``sqdiff_fwd``: thread per ``(b, d, pixel)`` looping over the pairs, out ``(B, P, D, HW)``.
- ``sqdiff_bwd``: thread per ``(k, b, d, pixel)``: ``g_k = sum_o 2 (x_k - x_o) g[p(k,o)]``.
- ``lin_fwd``: thread per ``(b, o, pixel)``: ``bias[o] + sum_p,d W[o, pD+d] (x_i - x_j)^2``;
  the ``P*D`` values are recomputed in registers, never stored (W reads are warp-uniform).
- the fused layer's backward is ``sqdiff_fwd`` / ``sqdiff_bwd`` on pixel chunks around two
  GEMMs (``twins_rt/ops/pairwise_sqdiff_linear/warp.py``).
"""

from __future__ import annotations

from typing import Any

import warp as wp

from twins_rt._kernel_loader import warp_module

_c = warp_module("common")


@wp.func
def pair_index(i: int, j: int, k: int):
    return i * (2 * k - i - 1) // 2 + j - i - 1


@wp.kernel(enable_backward=False)
def sqdiff_fwd(x: wp.array4d(dtype=Any), out: wp.array4d(dtype=Any), scale: Any):
    b, d, q = wp.tid()
    nk = x.shape[0]
    p = int(0)
    for i in range(nk):
        xi = type(scale)(x[i, b, d, q])
        for j in range(i + 1, nk):
            t = xi - type(scale)(x[j, b, d, q])
            out[b, p, d, q] = out.dtype(t * t)
            p += 1


@wp.kernel(enable_backward=False)
def sqdiff_bwd(x: wp.array4d(dtype=Any), g: wp.array4d(dtype=Any), gx: wp.array4d(dtype=Any), scale: Any):
    k, b, d, q = wp.tid()
    nk = x.shape[0]
    xk = type(scale)(x[k, b, d, q])
    acc = type(scale)(0.0)
    for o in range(nk):
        if o != k:
            p = pair_index(wp.min(k, o), wp.max(k, o), nk)
            acc += type(scale)(2.0) * (xk - type(scale)(x[o, b, d, q])) * type(scale)(g[b, p, d, q])
    gx[k, b, d, q] = gx.dtype(acc)


@wp.func
def _w(weight: wp.array2d(dtype=Any), r: int, col: int, s: Any):
    return type(s)(weight[r, col])


@wp.func
def _store_output(out: Any, bias: Any, has_bias: int, b: int, o: int, q: int, v: Any):
    """``out[b, o, q] = v (+ bias[o])``: the write of both pairwise forward kernels."""
    if has_bias != 0:
        v += type(v)(bias[o])
    out[b, o, q] = out.dtype(v)


@wp.kernel(enable_backward=False)
def lin_fwd(x: wp.array4d(dtype=Any), weight: wp.array2d(dtype=Any), bias: wp.array1d(dtype=Any),
            has_bias: int, out: wp.array3d(dtype=Any), scale: Any):
    """Thread per (b, block of 8 outputs, pixel): each squared difference is formed once and
    feeds 8 accumulators (weight reads are uniform across a warp: pixels vary fastest).
    Rows past O are clamped on read and skipped on write."""
    b, ob, q = wp.tid()
    nk = x.shape[0]
    nd = x.shape[2]
    no = weight.shape[0]
    o0 = ob * 8
    r0 = wp.min(o0 + 0, no - 1)
    r1 = wp.min(o0 + 1, no - 1)
    r2 = wp.min(o0 + 2, no - 1)
    r3 = wp.min(o0 + 3, no - 1)
    r4 = wp.min(o0 + 4, no - 1)
    r5 = wp.min(o0 + 5, no - 1)
    r6 = wp.min(o0 + 6, no - 1)
    r7 = wp.min(o0 + 7, no - 1)
    a0 = type(scale)(0.0)  # one statement each: Warp's tuple assignment does not make 8 loop-carried values
    a1 = type(scale)(0.0)
    a2 = type(scale)(0.0)
    a3 = type(scale)(0.0)
    a4 = type(scale)(0.0)
    a5 = type(scale)(0.0)
    a6 = type(scale)(0.0)
    a7 = type(scale)(0.0)
    for d in range(nd):
        p = int(0)
        for i in range(nk):
            xi = type(scale)(x[i, b, d, q])
            for j in range(i + 1, nk):
                t = xi - type(scale)(x[j, b, d, q])
                t2 = t * t
                col = p * nd + d
                a0 += _w(weight, r0, col, scale) * t2
                a1 += _w(weight, r1, col, scale) * t2
                a2 += _w(weight, r2, col, scale) * t2
                a3 += _w(weight, r3, col, scale) * t2
                a4 += _w(weight, r4, col, scale) * t2
                a5 += _w(weight, r5, col, scale) * t2
                a6 += _w(weight, r6, col, scale) * t2
                a7 += _w(weight, r7, col, scale) * t2
                p += 1
    acc = wp.vector(a0, a1, a2, a3, a4, a5, a6, a7)
    for u in range(8):
        if o0 + u < no:
            _store_output(out, bias, has_bias, b, o0 + u, q, acc[u])


OW = wp.constant(64)  # outputs per thread of lin_fwd_wide
OW4 = wp.constant(16)  # OW / 4: its vec4 weight loads per pair (a literal for the unrolled loop)


@wp.kernel(enable_backward=False)
def lin_fwd_wide(x: wp.array4d(dtype=Any), wt: wp.array3d(dtype=Any), bias: wp.array1d(dtype=Any),
                 has_bias: int, out: wp.array3d(dtype=Any), scale: Any):
    """Thread per (b, block of ``OW`` outputs, pixel): every squared difference is formed once
    per pixel and feeds ``OW`` register accumulators. ``wt`` ``(blocks, P*D, OW/4)`` of vec4
    holds the weight transposed and zero-padded past O (the launcher's), so one 128-bit load
    serves four multiply-adds and the loads are uniform across a warp (pixels vary fastest).
    ``lin_fwd`` reads one weight per multiply-add and forms each difference once per 8 outputs."""
    b, ob, q = wp.tid()
    nk = x.shape[0]
    nd = x.shape[2]
    no = out.shape[1]
    acc = wp.vector(dtype=type(scale), length=OW)
    for d in range(nd):
        p = int(0)
        for i in range(nk):
            xi = type(scale)(x[i, b, d, q])
            for j in range(i + 1, nk):
                t = xi - type(scale)(x[j, b, d, q])
                t2 = t * t
                col = p * nd + d
                for g in range(OW4):
                    wv = wt[ob, col, g]
                    acc[4 * g + 0] += wv[0] * t2
                    acc[4 * g + 1] += wv[1] * t2
                    acc[4 * g + 2] += wv[2] * t2
                    acc[4 * g + 3] += wv[3] * t2
                p += 1
    for u in range(OW):
        if ob * OW + u < no:
            _store_output(out, bias, has_bias, b, ob * OW + u, q, acc[u])


PX = wp.constant(4)  # consecutive pixels a thread of lin_fwd_px4
OB = wp.constant(16)  # outputs a thread of lin_fwd_px4


@wp.kernel(enable_backward=False)
def lin_fwd_px4(x: wp.array4d(dtype=Any), wt: wp.array2d(dtype=Any), bias: wp.array1d(dtype=Any),
                has_bias: int, out: wp.array3d(dtype=Any), scale: Any):
    """Thread per (b, block of ``OB`` outputs, ``PX`` consecutive pixels): each weight is read once
    for ``PX`` pixels, so a pair's ``OB`` weight reads and ``PX`` prediction reads feed
    ``PX * OB`` multiply-adds. ``x`` ``(K, B, D, ceil(HW / PX))`` holds vectors of ``PX``
    consecutive pixels and ``wt`` ``(P*D, blocks)`` vectors of ``OB`` outputs (the weight
    transposed and zero-padded past O, the launcher's), because Warp reads a vector element by
    element at constant offsets from one address: one index computation for ``PX`` or ``OB``
    values. ``lin_fwd_wide``'s vec4 weights are four loads and their address for four
    multiply-adds (sm_90: 66 loads and 34 integer adds a pair for 64). The weight reads are
    uniform across a warp. Pixels past the image (the launcher pads ``x`` to whole vectors)
    store nothing."""
    b, ob, t = wp.tid()
    nk = x.shape[0]
    nd = x.shape[2]
    npix = out.shape[2]
    no = out.shape[1]
    acc = wp.matrix(dtype=type(scale), shape=(PX, OB))
    for d in range(nd):
        p = int(0)
        for i in range(nk):
            xv = x[i, b, d, t]
            xi = wp.vector(dtype=type(scale), length=PX)
            for u in range(PX):
                xi[u] = type(scale)(xv[u])
            for j in range(i + 1, nk):
                xj = x[j, b, d, t]
                t2 = wp.vector(dtype=type(scale), length=PX)
                for u in range(PX):
                    e = xi[u] - type(scale)(xj[u])
                    t2[u] = e * e
                wv = wt[p * nd + d, ob]
                for g in range(OB):
                    for u in range(PX):
                        acc[u, g] += wv[g] * t2[u]
                p += 1
    for u in range(PX):
        q = t * PX + u
        if q < npix:
            for g in range(OB):
                if ob * OB + g < no:
                    _store_output(out, bias, has_bias, b, ob * OB + g, q, acc[u, g])


def _a(n, t):
    return wp.array(dtype=t, ndim=n)


_c.overload_all(sqdiff_fwd, lambda io, acc: {"x": _a(4, io), "out": _a(4, io), "scale": acc})
_c.overload_all(sqdiff_bwd, lambda io, acc: {"x": _a(4, io), "g": _a(4, io), "gx": _a(4, io), "scale": acc})
_c.overload_all(lin_fwd, lambda io, acc: {"x": _a(4, io), "weight": _a(2, io), "bias": _a(1, io),
                                          "out": _a(3, io), "scale": acc})
_c.overload_all(lin_fwd_wide, lambda io, acc: {"x": _a(4, io), "wt": wp.array3d(dtype=wp.types.vector(length=4, dtype=acc)),
                                               "bias": _a(1, io), "out": _a(3, io), "scale": acc})
_c.overload_all(lin_fwd_px4, lambda io, acc: {"x": wp.array4d(dtype=wp.types.vector(length=PX, dtype=io)),
                                              "wt": wp.array2d(dtype=wp.types.vector(length=OB, dtype=acc)),
                                              "bias": _a(1, io), "out": _a(3, io), "scale": acc})
