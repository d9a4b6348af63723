"""Fused (no-volume) correlation lookup kernels (plain Warp).

``f1`` ``(B, C, H, W)``; pooled target levels ``f2_l`` ``(B, C, H_l, W_l)``; ``coords``
``(B, 1|2, H, W)``. With ``x0 = floor(x/2**l)``, the window of level ``l`` needs the dot
products at the ``n = 2r+2`` integer positions ``x0-r .. x0+r+1`` (flow: ``n x n``),
``D = <f1, f2_l[pos]> / sqrt(C)``, 0 outside the level.

Flow holds them in a buffer ``D`` ``(B, L*n*n, H, W)`` (O(output) memory):

- ``flow_dots``: thread per five consecutive D entries (taps of one row of a level; register
  blocking, :func:`_taps5`: ``f1`` read once per channel for five taps, the taps' target
  features contiguous), loop over C (f1 reads coalesced over w); per group of up to four
  levels, launch ``(B, nl*n*ceil(n/5), H, W)``.
- ``flow_interp``: thread per output ``(b, channel, h, w)``; bilinear in D.
- ``*_interp_bwd``: thread per D entry gathering the (<= 2 / 4) outputs that read it:
  ``gD``, times ``gscale`` (the launcher's ``1/sqrt(C)``), deterministic.
- ``grad`` (flow): thread per ``(b, c, h, w)``: ``g_f1`` is a register sum over levels and
  taps (deterministic, written or added when ``accumulate``); ``g_f2_l`` is scattered
  with ``atomic_add`` into accumulator-dtype buffers (the targets of different pixels
  overlap in a data-dependent way; summation order is not deterministic on CUDA).

Stereo's gather kernels (decision D-50; the forward is the default): ``stereo_pool_levels`` (levels 2 .. of the
level-0 ``f2`` packed into one accumulator-dtype buffer), ``stereo_lookup_levels`` (forward: a
thread per pixel and level, its ``2r+2`` dot products in registers, level 1 pooled on the fly)
``stereo_lookup_taps`` (the same forward over ``PARTS`` threads a pixel and level, the
``stereo_forward = "taps"`` switch, D-58) and ``stereo_grad_levels`` (the backward's ``g_f1``, gathered the same way, and, for the
``levels`` backward, ``g_f2`` by coalesced atomics into per-level rows that
``stereo_unpool_grad`` takes through the pooling's adjoint).
``stereo_lookup_pooled`` and ``grad_pooled`` take the level-0 ``f2`` alone. Level ``l``'s pooled feature at ``x`` is the mean of ``f2`` at the
``2**l`` level-0 positions ``x*2**l ..`` (nested floor pooling equals one floor pooling by
``2**l``), summed on the fly from cache, so the pooled copies are never made. The forward
is one launch over every level with no ``D`` buffer: a thread computes five dot products
(:func:`_taps5`) and interpolates four outputs from them in registers (one dot in five is
computed twice, by two neighbouring threads). Backward: ``stereo_interp_bwd`` into ``gD``
``(B, L*n, H, W)``, then (``ops/corr_lookup_fused/warp.py`` chooses) the gather pair
(``stereo_grad_levels`` here, ``corr_lookup_fused_tile.stereo_grad_f2_rows``), the levels pair
(``stereo_grad_levels``, ``stereo_unpool_grad``), ``stereo_grad_matrix`` (each row's coefficient
matrix, the launcher's two GEMMs after it),
``corr_lookup_fused_tile.stereo_grad_strips``, ``corr_lookup_fused_tile.grad_rows`` (a block per
target row, no global atomics) for rows of up to 1024 positions, or above that ``grad_pooled``
here, where ``g_f2`` (level 0, accumulator dtype) takes the ``2**l`` spread of each level-``l``
tap gradient with ``atomic_add``.

Non-finite policy (the torch reference's, see ``corr_lookup``): ``floor(x)`` becomes an
index only through ``common.floor_clamped`` (clamped to ``+-(W_0 + r + 4)`` of the group's
widest level, NaN to the low end): a clamped position's taps are all outside, their D
entries are 0 and they take no gradient. The interpolation weight ``x - floor(x)`` is NaN
for a NaN or +-Inf ``x``, so the output is NaN there; a huge finite ``x`` gives 0.
"""

from __future__ import annotations

import functools
from typing import Any

import warp as wp

from twins_rt._kernel_loader import warp_module

_c = warp_module("common")


@wp.func
def _level_scale(s0: Any, l: int):
    s = s0
    for _ in range(l):
        s = s * type(s0)(0.5)
    return s


@wp.func
def _taps5(f1: wp.array4d(dtype=Any), f2: wp.array4d(dtype=Any), b: int, h: int, w: int, y: int, x: int,
           span: int, nvalid: int, s: Any):
    """``<f1[b,:,h,w], mean(f2[b,:,y, (x+j)*span .. +span])> * s`` for the ``nvalid <= 5`` taps
    ``j = 0 .. nvalid-1`` (0 outside level ``W // span`` or row ``y``; taps past ``nvalid`` 0):
    ``(vec4 of taps 0..3, tap 4)``. Register blocking: ``f1`` is read once per channel for
    all taps; each tap's ``span`` features are contiguous. All five taps are read (clamped) for
    every caller: no branch between a channel's reads."""
    wl = f2.shape[3] // span
    # every accumulator its own initial value: names bound to one variable would share
    # the loop-carried updates of Warp's dynamic loops
    zero = type(s)(0.0)
    a0 = type(s)(0.0)
    a1 = type(s)(0.0)
    a2 = type(s)(0.0)
    a3 = type(s)(0.0)
    a4 = type(s)(0.0)
    m0 = type(s)(0.0)
    m1 = type(s)(0.0)
    m2 = type(s)(0.0)
    m3 = type(s)(0.0)
    m4 = type(s)(0.0)
    if x >= 0 and x < wl:
        m0 = type(s)(1.0)
    if x + 1 >= 0 and x + 1 < wl and nvalid > 1:
        m1 = type(s)(1.0)
    if x + 2 >= 0 and x + 2 < wl and nvalid > 2:
        m2 = type(s)(1.0)
    if x + 3 >= 0 and x + 3 < wl and nvalid > 3:
        m3 = type(s)(1.0)
    if x + 4 >= 0 and x + 4 < wl and nvalid > 4:
        m4 = type(s)(1.0)
    if y >= 0 and y < f2.shape[2] and (m0 + m1 + m2 + m3 + m4) > zero:
        # clamped positions keep every read in bounds; their mask is 0
        p0 = wp.clamp(x, 0, wl - 1) * span
        p1 = wp.clamp(x + 1, 0, wl - 1) * span
        p2 = wp.clamp(x + 2, 0, wl - 1) * span
        p3 = wp.clamp(x + 3, 0, wl - 1) * span
        p4 = wp.clamp(x + 4, 0, wl - 1) * span
        for c in range(f1.shape[1]):
            f = type(s)(f1[b, c, h, w])
            t0 = type(s)(0.0)
            t1 = type(s)(0.0)
            t2 = type(s)(0.0)
            t3 = type(s)(0.0)
            t4 = type(s)(0.0)
            for k in range(span):
                t0 += type(s)(f2[b, c, y, p0 + k])
                t1 += type(s)(f2[b, c, y, p1 + k])
                t2 += type(s)(f2[b, c, y, p2 + k])
                t3 += type(s)(f2[b, c, y, p3 + k])
                t4 += type(s)(f2[b, c, y, p4 + k])
            a0 += f * t0
            a1 += f * t1
            a2 += f * t2
            a3 += f * t3
            a4 += f * t4
    scale = s / type(s)(span)
    # select, not multiply by the mask: an outside tap's clamped read may hold Inf or NaN, and
    # Inf * 0 is NaN where the reference's zero padding reads 0
    return (wp.vector(wp.where(m0 > zero, a0 * scale, zero), wp.where(m1 > zero, a1 * scale, zero),
                      wp.where(m2 > zero, a2 * scale, zero), wp.where(m3 > zero, a3 * scale, zero)),
            wp.where(m4 > zero, a4 * scale, zero))


@wp.func
def _dots5(f1: wp.array4d(dtype=Any), f2: wp.array4d(dtype=Any), dots: wp.array4d(dtype=Any), b: int, h: int,
           w: int, y: int, x: int, span: int, nvalid: int, ch: int, s: Any):
    """``dots[b, ch + j, h, w]`` = :func:`_taps5` tap ``j`` for the ``nvalid <= 5`` taps ``j``."""
    d, d4 = _taps5(f1, f2, b, h, w, y, x, span, nvalid, s)
    dots[b, ch, h, w] = dots.dtype(d[0])
    if nvalid > 1:
        dots[b, ch + 1, h, w] = dots.dtype(d[1])
    if nvalid > 2:
        dots[b, ch + 2, h, w] = dots.dtype(d[2])
    if nvalid > 3:
        dots[b, ch + 3, h, w] = dots.dtype(d[3])
    if nvalid > 4:
        dots[b, ch + 4, h, w] = dots.dtype(d4)


@wp.kernel(enable_backward=False)
def flow_dots(f1: wp.array4d(dtype=Any), coords: wp.array4d(dtype=Any), f0: wp.array4d(dtype=Any),
              fa: wp.array4d(dtype=Any), fb: wp.array4d(dtype=Any), fc: wp.array4d(dtype=Any),
              dots: wp.array4d(dtype=Any), radius: int, ch0: int, s0: Any, cscale: Any):
    """dots[b, ch0 + (l*n + ty)*n + tx, h, w] at (y0-r+ty, x0-r+tx) of (pooled) level l, five
    taps ``tx = 5q .. 5q+4`` of a row per thread: launch ``(B, nl*n*nq, H, W)``, ``nq = ceil(n/5)``
    (the model's ``r = 4`` rows of ten taps are two full groups; four a thread made the third
    group of each row half idle and read ``f1`` once more)."""
    b, ch, h, w = wp.tid()
    n = 2 * radius + 2
    nq = (n + 4) // 5
    l = ch // (n * nq)
    rem = ch - l * n * nq
    ty = rem // nq
    tx = (rem - ty * nq) * 5
    s = _level_scale(s0, l)
    xi = _c.floor_clamped(type(s0)(coords[b, 0, h, w]) * s, f0.shape[3] + radius + 4) - radius + tx
    yi = _c.floor_clamped(type(s0)(coords[b, 1, h, w]) * s, f0.shape[2] + radius + 4) - radius + ty
    nvalid = wp.min(5, n - tx)
    out = ch0 + (l * n + ty) * n + tx
    if l == 0:
        _dots5(f1, f0, dots, b, h, w, yi, xi, 1, nvalid, out, cscale)
    elif l == 1:
        _dots5(f1, fa, dots, b, h, w, yi, xi, 1, nvalid, out, cscale)
    elif l == 2:
        _dots5(f1, fb, dots, b, h, w, yi, xi, 1, nvalid, out, cscale)
    else:
        _dots5(f1, fc, dots, b, h, w, yi, xi, 1, nvalid, out, cscale)


@wp.func
def _span(l: int):
    """``2**l``."""
    span = int(1)
    for _ in range(l):
        span = span * 2
    return span


@wp.kernel(enable_backward=False)
def stereo_lookup_pooled(f1: wp.array4d(dtype=Any), coords: wp.array4d(dtype=Any), f2: wp.array4d(dtype=Any),
                         out: wp.array4d(dtype=Any), radius: int, s0: Any, cscale: Any):
    """The whole stereo forward in one pass, every level, no ``D`` buffer: outputs
    ``out[b, l*m + k .. +3, h, w]`` (``m = 2r+1``, ``k = 4q``) of level ``l`` from the five pooled
    dot products at taps ``x0-r+k .. x0-r+k+4``, interpolated in registers
    (``(1-a) D[k] + a D[k+1]``, ``a = x/2**l - x0``): launch ``(B, L*ceil(m/4), H, W)``.
    The arithmetic is the two-pass dots + interp's (``D`` was kept in the accumulator dtype)."""
    b, ch, h, w = wp.tid()
    m = 2 * radius + 1
    nq = (m + 3) // 4
    l = ch // nq
    k = (ch - l * nq) * 4
    nout = wp.min(4, m - k)
    x = type(s0)(coords[b, 0, h, w]) * _level_scale(s0, l)
    a = x - wp.floor(x)
    xi = _c.floor_clamped(x, f2.shape[3] + radius + 4) - radius + k
    d, d4 = _taps5(f1, f2, b, h, w, h, xi, _span(l), nout + 1, cscale)
    one = type(s0)(1.0)
    base = l * m + k
    out[b, base, h, w] = out.dtype((one - a) * d[0] + a * d[1])
    if nout > 1:
        out[b, base + 1, h, w] = out.dtype((one - a) * d[1] + a * d[2])
    if nout > 2:
        out[b, base + 2, h, w] = out.dtype((one - a) * d[2] + a * d[3])
    if nout > 3:
        out[b, base + 3, h, w] = out.dtype((one - a) * d[3] + a * d4)


TAPS = wp.constant(10)  # tap sums a thread of the stereo gather kernels holds: n = 2r+2 for r <= 4
PACK0 = wp.constant(2)  # the first stereo level stereo_pool_levels packs (level 1 is pooled on the fly)


@wp.kernel(enable_backward=False)
def stereo_pool_levels(f2: wp.array4d(dtype=Any), pooled: wp.array4d(dtype=Any), nl: int, s0: Any):
    """Levels ``PACK0 .. nl-1`` of the stereo target pyramid side by side along the last axis of
    ``pooled`` ``(B, C, H, W_2 + .. + W_{nl-1})``, ``W_l = W >> l`` (level ``l`` at
    ``W_2 + .. + W_{l-1}``), in the accumulator dtype: the mean of the ``2**l`` level-0
    values a level-``l`` position pools (one floor pooling by ``2**l``, equal to the
    reference's nested pooling up to rounding). Launch ``(B, C, H, W_2 + .. + W_{nl-1})``."""
    b, c, h, q = wp.tid()
    w2 = f2.shape[3]
    l = int(PACK0)
    off = int(0)
    found = bool(False)
    for k in range(PACK0, nl):  # the level of packed position q
        wk = w2 // _span(k)
        if not found:
            if q < off + wk:
                l = k
                found = True
            else:
                off += wk
    span = _span(l)
    base = (q - off) * span
    s = type(s0)(0.0)
    for j in range(span):
        s += type(s0)(f2[b, c, h, base + j])
    pooled[b, c, h, q] = pooled.dtype(s / type(s0)(span))


CUNROLL = wp.constant(4)  # channels a step of the stereo gather forwards' channel loop
PARTS = wp.constant(3)  # threads a (pixel, level) of stereo_lookup_taps: its 2r+1 outputs in thirds
PTAPS = wp.constant(4)  # tap sums a thread of stereo_lookup_taps holds: ceil((2r+1) / PARTS) + 1 for r <= 4

_LEVELS_DOC = """The stereo forward from the level-0 ``f2`` and the levels ``PACK0 ..`` that
    :func:`stereo_pool_levels` packed: a thread per ``(b, level, h, w)`` (launch ``(B, L, H, W)``:
    the pixels of a warp share a level) keeps the level's ``n = 2r+2`` dot products in registers
    over all channels, ``CUNROLL`` channels a step, one ``f1`` read and ``n`` target reads per
    channel (consecutive pixels read neighbouring target positions: coalesced), no shared
    memory, no barrier, then interpolates its ``2r+1`` outputs. Level 0 reads ``f2``; level 1
    pools its two level-0 values on the fly (a packed level 1 would be half of ``f2`` again in memory); deeper
    levels read ``pooled``. Taps outside the level read a clamped position and are zeroed by
    a select, so a non-finite value there cannot leak in. ``r <= 4`` (``TAPS``).

    Every channel reads all ``TAPS`` taps, also those past ``n`` (clamped, never used): a
    ``t < n`` guard put a branch between the reads, so each channel waited for its loads in
    pairs instead of once (PTX for sm_90). The model's ``r = 4`` uses them all."""

_TAPS_DOC = """The gather forward (``stereo_lookup_levels``) with each (pixel, level) split over
    ``PARTS`` threads (launch ``(B, L * PARTS, H, W)``; the pixels of a warp share a level and a
    part): part ``p`` writes outputs ``p*q .. p*q + q - 1`` of the level's ``m = 2r+1`` (``q =
    ceil(m / PARTS)``) from the ``q + 1`` dot products they interpolate, ``PTAPS`` in registers
    (the taps at the parts' seams are computed by both neighbours). The gather forward has a
    thread per (pixel, level): 51,200 threads at 640x320 / 4 with 4 levels, a fifth of an H100's
    resident warps, each a chain of ``C`` channels; this launches three times as many with less
    than half the reads and registers each. Same levels, same clamped reads and selects, same
    channel order."""


@wp.func
def _window_part(lp: int, radius: int, parts: int):
    """``(level, m, q, k0)`` of launch row ``lp`` of a stereo gather kernel with ``parts`` threads a
    pixel and level: the level's ``m = 2r+1`` outputs, ``q = ceil(m / parts)`` of them a thread,
    from output ``k0`` (``k0 >= m``: a thread with none)."""
    l = lp // parts
    m = 2 * radius + 1
    q = (m + parts - 1) // parts
    return l, m, q, (lp - l * parts) * q


@functools.cache  # one func per tap count (the taps and window kernels share PTAPS')
def _window_outputs(taps: int):
    """The outputs of a stereo gather thread's ``taps`` dot products (one func per tap count, its
    loops unrolled): taps outside the level zeroed by a select, not a multiply (an outside
    tap's clamped or padded read times a non-finite ``f1`` would leak in), then ``(1 - a) D[k]
    + a D[k + 1]`` for the thread's ``q`` outputs from output ``base`` (output ``k0 + k`` of
    the level's ``m``)."""
    ntaps = wp.constant(taps)

    def write(out: wp.array4d(dtype=Any), acc: Any, b: int, h: int, w: int, base: int, k0: int, m: int, q: int,
              x0: int, wl: int, a: Any, cscale: Any):
        zero = type(a)(0.0)
        d = wp.vector(dtype=type(a), length=ntaps)
        for t in range(ntaps):
            inside = x0 + t >= 0 and x0 + t < wl
            d[t] = wp.where(inside, acc[t] * cscale, zero)
        one = type(a)(1.0)
        for k in range(ntaps - 1):
            if k < q and k0 + k < m:
                out[b, base + k, h, w] = out.dtype((one - a) * d[k] + a * d[k + 1])

    # a name per tap count: funcs of one name and signature would be one overload
    write.__name__ = write.__qualname__ = f"window_outputs{taps}"
    return wp.func(write)


def _stereo_lookup_kernel(parts: int, taps: int, name: str, doc: str):
    """A stereo gather forward with ``parts`` threads a (pixel, level), each holding ``taps``
    dot products: ``stereo_lookup_levels`` (1, ``TAPS``) and ``stereo_lookup_taps`` (``PARTS``,
    ``PTAPS``), the one code of both (the captured constants are the kernels' loop bounds)."""
    nparts = wp.constant(parts)
    ntaps = wp.constant(taps)
    outputs = _window_outputs(taps)

    @wp.func
    def step(acc: Any, f1: wp.array4d(dtype=Any), f2: wp.array4d(dtype=Any), pooled: wp.array4d(dtype=Any),
             b: int, c: int, h: int, w: int, kind: int, off: int, x0: int, hi: int, s0: Any):
        # acc[t] + f1[b, c, h, w] * tap t of channel c for every t < ntaps (clamped positions):
        # kind 0 reads level 0 from f2, 1 pools level 1's two values on the fly, 2 reads the packed
        # pooled level at off; the callers pass kind as a literal, so each loop keeps its own branch
        out = acc
        f1v = type(s0)(f1[b, c, h, w])
        if kind == 0:
            for t in range(ntaps):
                out[t] = out[t] + f1v * type(s0)(f2[b, c, h, wp.clamp(x0 + t, 0, hi)])
        elif kind == 1:
            f1h = f1v * type(s0)(0.5)
            for t in range(ntaps):
                p = 2 * wp.clamp(x0 + t, 0, hi)
                out[t] = out[t] + f1h * (type(s0)(f2[b, c, h, p]) + type(s0)(f2[b, c, h, p + 1]))
        else:
            for t in range(ntaps):
                out[t] = out[t] + f1v * pooled[b, c, h, off + wp.clamp(x0 + t, 0, hi)]
        return out

    @wp.func
    def channels(acc: Any, f1: wp.array4d(dtype=Any), f2: wp.array4d(dtype=Any), pooled: wp.array4d(dtype=Any),
                 b: int, h: int, w: int, kind: int, off: int, x0: int, hi: int, s0: Any):
        # every channel's step: CUNROLL channels a step (their reads in flight together), then
        # the rest one by one; the taps add the channels in order either way
        out = acc
        chans = f1.shape[1]
        tail = chans - chans % CUNROLL
        for c4 in range(0, tail, CUNROLL):
            for u in range(CUNROLL):
                out = step(out, f1, f2, pooled, b, c4 + u, h, w, kind, off, x0, hi, s0)
        for c in range(tail, chans):
            out = step(out, f1, f2, pooled, b, c, h, w, kind, off, x0, hi, s0)
        return out

    def kernel(f1: wp.array4d(dtype=Any), coords: wp.array4d(dtype=Any), f2: wp.array4d(dtype=Any),
               pooled: wp.array4d(dtype=Any), out: wp.array4d(dtype=Any), radius: int, s0: Any, cscale: Any):
        b, lp, h, w = wp.tid()
        l, m, q, k0 = _window_part(lp, radius, nparts)
        if k0 >= m:
            return
        w2 = f2.shape[3]
        wl = w2 // _span(l)
        off = int(0)
        for k in range(PACK0, l):
            off += w2 // _span(k)
        x = type(s0)(coords[b, 0, h, w]) * _level_scale(s0, l)
        a = x - wp.floor(x)
        x0 = _c.floor_clamped(x, w2 + radius + 4) - radius + k0
        hi = wp.max(wl - 1, 0)
        acc = wp.vector(dtype=type(s0), length=ntaps)
        # an empty level (wl == 0; the public function refuses such pyramids) reads nothing
        if wl > 0 and l == 0:
            acc = channels(acc, f1, f2, pooled, b, h, w, 0, off, x0, hi, s0)
        elif wl > 0 and l == 1:
            acc = channels(acc, f1, f2, pooled, b, h, w, 1, off, x0, hi, s0)
        elif wl > 0:
            acc = channels(acc, f1, f2, pooled, b, h, w, 2, off, x0, hi, s0)
        outputs(out, acc, b, h, w, l * m + k0, k0, m, q, x0, wl, a, cscale)

    kernel.__name__ = kernel.__qualname__ = name
    kernel.__doc__ = doc
    return wp.kernel(enable_backward=False)(kernel)


stereo_lookup_levels = _stereo_lookup_kernel(1, TAPS, "stereo_lookup_levels", _LEVELS_DOC)
stereo_lookup_taps = _stereo_lookup_kernel(PARTS, PTAPS, "stereo_lookup_taps", _TAPS_DOC)


_taps_outputs = _window_outputs(PTAPS)  # stereo_lookup_window's (PTAPS dot products a thread)
PAD = wp.constant(PTAPS)  # zero positions each side of every level row of stereo_pool_window: a window's length
WLEVELS = wp.constant(4)  # levels stereo_pool_window builds at most (a thread's 8 level-0 positions)


@wp.kernel(enable_backward=False)
def stereo_pool_window(f2: wp.array4d(dtype=Any), pyr: wp.array4d(dtype=Any), nl: int, s0: Any):
    """Every level ``0 .. nl-1`` (``nl <= WLEVELS``) of the stereo target pyramid side by side
    along the last axis of ``pyr`` ``(B, C, H, sum(W_l + 2*PAD))``, each level row between
    ``PAD`` zeros on both sides, in the accumulator dtype: level ``l`` at ``sum_{k<l}(W_k +
    2*PAD)``, its position ``q`` the mean of level-0 ``q*2**l ..`` (one floor pooling by
    ``2**l``, as ``stereo_pool_levels``; the sums nested, in pairs). A thread per 8 level-0
    positions (launch ``(B, C, H, ceil(W / 8))``) reads each of them once and writes the
    positions of every level they pool into; the first and last threads of a row write the
    padding. What ``stereo_lookup_window`` reads."""
    b, c, h, g = wp.tid()
    w2 = f2.shape[3]
    hi = w2 - 1
    zero = type(s0)(0.0)
    v = wp.vector(dtype=type(s0), length=8)
    for u in range(8):
        v[u] = type(s0)(f2[b, c, h, wp.min(8 * g + u, hi)])
    s1 = wp.vector(dtype=type(s0), length=4)
    for u in range(4):
        s1[u] = v[2 * u] + v[2 * u + 1]
    s2 = wp.vector(dtype=type(s0), length=2)
    for u in range(2):
        s2[u] = s1[2 * u] + s1[2 * u + 1]
    s3 = s2[0] + s2[1]
    last = g == (w2 + 7) // 8 - 1
    off = int(0)
    for l in range(nl):
        wl = w2 // _span(l)
        base = off + PAD
        if l == 0:
            for u in range(8):
                if 8 * g + u < wl:
                    pyr[b, c, h, base + 8 * g + u] = v[u]
        elif l == 1:
            for u in range(4):
                if 4 * g + u < wl:
                    pyr[b, c, h, base + 4 * g + u] = s1[u] * type(s0)(0.5)
        elif l == 2:
            for u in range(2):
                if 2 * g + u < wl:
                    pyr[b, c, h, base + 2 * g + u] = s2[u] * type(s0)(0.25)
        else:
            if g < wl:
                pyr[b, c, h, base + g] = s3 * type(s0)(0.125)
        if g == 0:
            for u in range(PAD):
                pyr[b, c, h, off + u] = zero
        if last:
            for u in range(PAD):
                pyr[b, c, h, base + wl + u] = zero
        off += wl + 2 * PAD


@wp.kernel(enable_backward=False)
def stereo_lookup_window(f1: wp.array4d(dtype=Any), coords: wp.array4d(dtype=Any), win: wp.array4d(dtype=Any),
                         out: wp.array4d(dtype=Any), w2: int, radius: int, s0: Any, cscale: Any):
    """The taps forward (``stereo_lookup_taps``: ``PARTS`` threads a pixel and level, ``PTAPS`` dot
    products each) over :func:`stereo_pool_window`'s padded levels, read as windows: ``win``
    views that buffer as overlapping vectors of ``PTAPS`` consecutive positions (element ``x``
    holds positions ``x .. x + PTAPS - 1``), so a channel's ``PTAPS`` target reads are one
    address and constant offsets (Warp reads a vector element by element), where the taps
    kernel clamps and addresses each tap. A window start ``x0`` is clamped once to ``[-PAD,
    W_l]``: within it the window reads its positions exactly (the padding's zeros past the
    row); past it every tap is outside the level, and the select below zeroes them all, as it
    zeroes every outside tap (so a non-finite ``f1`` cannot leak in). Level 1 reads its pooled
    row, not two level-0 values. Same channel order and outputs as the taps kernel."""
    b, lp, h, w = wp.tid()
    l, m, q, k0 = _window_part(lp, radius, PARTS)
    if k0 >= m:
        return
    wl = w2 // _span(l)
    off = int(0)
    for k in range(l):
        off += w2 // _span(k) + 2 * PAD
    x = type(s0)(coords[b, 0, h, w]) * _level_scale(s0, l)
    a = x - wp.floor(x)
    x0 = _c.floor_clamped(x, w2 + radius + 4) - radius + k0
    pos = off + PAD + wp.max(wp.min(x0, wl), -PAD)
    acc = wp.vector(dtype=type(s0), length=PTAPS)
    chans = f1.shape[1]
    tail = chans - chans % CUNROLL
    for c4 in range(0, tail, CUNROLL):
        for u in range(CUNROLL):
            f = type(s0)(f1[b, c4 + u, h, w])
            v = win[b, c4 + u, h, pos]
            for t in range(PTAPS):
                acc[t] = acc[t] + f * v[t]
    for c in range(tail, chans):
        f = type(s0)(f1[b, c, h, w])
        v = win[b, c, h, pos]
        for t in range(PTAPS):
            acc[t] = acc[t] + f * v[t]
    _taps_outputs(out, acc, b, h, w, l * m + k0, k0, m, q, x0, wl, a, cscale)


@wp.func
def _grad_element(gdots: wp.array4d(dtype=Any), coords: wp.array4d(dtype=Any), f1: wp.array4d(dtype=Any),
                  f2: wp.array4d(dtype=Any), pooled: wp.array4d(dtype=Any), gf1: wp.array4d(dtype=Any),
                  gl: wp.array4d(dtype=Any), b: int, c: int, h: int, w: int, radius: int, nl: int, write_f1: int,
                  add_f2: int, s0: Any):
    """The gradients of element ``(b, c, h, w)`` as :func:`stereo_grad_levels` describes them."""
    n = 2 * radius + 2
    w2 = f2.shape[3]
    far = w2 + radius + 4
    last = gdots.shape[1] - 1
    x = type(s0)(coords[b, 0, h, w])
    f1v = type(s0)(0.0)
    if add_f2 != 0:
        f1v = type(s0)(f1[b, c, h, w])
    zero = type(s0)(0.0)
    acc = zero
    off = int(0)
    goff = int(0)
    for l in range(nl):
        wl = w2 // _span(l)
        hi = wp.max(wl - 1, 0)
        x0 = _c.floor_clamped(x * _level_scale(s0, l), far) - radius
        v = wp.vector(dtype=type(s0), length=TAPS)
        if write_f1 != 0:
            if l == 0:
                for t in range(TAPS):
                    v[t] = type(s0)(f2[b, c, h, wp.clamp(x0 + t, 0, hi)])
            elif l == 1:
                for t in range(TAPS):
                    q = 2 * wp.clamp(x0 + t, 0, hi)
                    v[t] = (type(s0)(f2[b, c, h, q]) + type(s0)(f2[b, c, h, q + 1])) * type(s0)(0.5)
            else:
                for t in range(TAPS):
                    v[t] = pooled[b, c, h, off + wp.clamp(x0 + t, 0, hi)]
        for t in range(TAPS):
            g = type(s0)(gdots[b, wp.min(l * n + t, last), h, w])
            inside = t < n and x0 + t >= 0 and x0 + t < wl
            acc += wp.where(inside, g * v[t], zero)
            if add_f2 != 0 and inside:
                wp.atomic_add(gl, b, c, h, goff + x0 + t, gl.dtype(g * f1v))
        if l >= PACK0:
            off += wl
        goff += wl
    if write_f1 != 0:
        gf1[b, c, h, w] = gf1.dtype(acc)


@wp.kernel(enable_backward=False)
def stereo_grad_levels(gdots: wp.array4d(dtype=Any), coords: wp.array4d(dtype=Any), f1: wp.array4d(dtype=Any),
                       f2: wp.array4d(dtype=Any), pooled: wp.array4d(dtype=Any), gf1: wp.array4d(dtype=Any),
                       gl: wp.array4d(dtype=Any), radius: int, nl: int, write_f1: int, add_f2: int, s0: Any):
    """The stereo gradients from ``gD`` ``(B, L*n, H, W)``, a thread per ``(b, c, h, w)`` (launch
    ``(B, C, H, W)``), reading the target levels as :func:`stereo_lookup_levels` reads them
    (level 0 ``f2``, level 1 pooled on the fly, levels ``PACK0 ..`` from ``pooled``).

    ``write_f1``: ``g_f1[b, c, h, w] = sum_l sum_t gD[l*n + t] * f2_l[x0_l + t]`` over the taps
    inside each level, a register sum written once (deterministic, no atomics). As in the
    forward, every tap reads a clamped position (the ``gD`` row too) and a select drops the
    taps outside the level or past ``n``: no branch between the reads.

    ``add_f2``: each tap's ``gD * f1`` added with ``atomic_add`` to its level's gradient in ``gl``
    ``(B, C, H, W_0 + .. + W_{nl-1})`` (accumulator dtype, zeroed; level ``l`` at
    ``W_0 + .. + W_{l-1}``): one add a tap, where ``grad_pooled`` spreads it over ``2**l``
    level-0 positions. The lanes of a warp are neighbouring pixels of one row and channel, so
    their adds of one tap land on neighbouring positions. :func:`stereo_unpool_grad` then
    applies the pooling's adjoint. Summation order of ``g_f2`` is not deterministic on CUDA."""
    b, c, h, w = wp.tid()
    _grad_element(gdots, coords, f1, f2, pooled, gf1, gl, b, c, h, w, radius, nl, write_f1, add_f2, s0)


GCPT = wp.constant(8)  # channels a thread of stereo_grad_chunks


@wp.kernel(enable_backward=False)
def stereo_grad_chunks(gdots: wp.array4d(dtype=Any), coords: wp.array4d(dtype=Any), f1: wp.array4d(dtype=Any),
                       f2: wp.array4d(dtype=Any), pooled: wp.array4d(dtype=Any), gf1: wp.array4d(dtype=Any),
                       gl: wp.array4d(dtype=Any), radius: int, nl: int, write_f1: int, add_f2: int, s0: Any):
    """:func:`stereo_grad_levels` with a thread per ``GCPT`` channels of a pixel (launch ``(B,
    ceil(C / GCPT), H, W)``), one channel after the other: each reads the pixel's ``gD`` row
    and coordinate again, from its own L1 after the first, where ``stereo_grad_levels``'
    threads of one pixel are ``H * W`` threads apart in the launch and read them from L2 (``gD``
    is as many reads as the target taps). The same element code (:func:`_grad_element`)."""
    b, cg, h, w = wp.tid()
    for c in range(cg * GCPT, wp.min(cg * GCPT + GCPT, f1.shape[1])):
        _grad_element(gdots, coords, f1, f2, pooled, gf1, gl, b, c, h, w, radius, nl, write_f1, add_f2, s0)


@wp.kernel(enable_backward=False)
def stereo_unpool_grad(gl: wp.array4d(dtype=Any), g2: wp.array4d(dtype=Any), nl: int, s0: Any):
    """``g2[b, c, h, p]`` = the sum over levels ``l`` (level 0 first) of ``gl``'s level-``l``
    gradient at ``p // 2**l`` (where it is inside ``W_l``) over ``2**l``: the adjoint of the
    levels' floor pooling, every position written once in the I/O dtype. Launch ``(B, C, H, W)``."""
    b, c, h, p = wp.tid()
    w2 = g2.shape[3]
    v = type(s0)(0.0)
    goff = int(0)
    for l in range(nl):
        span = _span(l)
        wl = w2 // span
        q = p // span
        if q < wl:
            v += gl[b, c, h, goff + q] / type(s0)(span)
        goff += wl
    g2[b, c, h, p] = g2.dtype(v)


MP = wp.constant(8)  # consecutive matrix entries a thread of stereo_grad_matrix writes (one vector)


@wp.kernel(enable_backward=False)
def stereo_grad_matrix(gdots: wp.array(dtype=Any), coords: wp.array4d(dtype=Any), amat: wp.array4d(dtype=Any),
                       y0: int, h: int, w2: int, radius: int, nl: int, s0: Any):
    """The stereo backward's coefficient matrix of rows ``y0 ..``: ``amat[b, j, x, p]`` (row ``y =
    y0 + j``, accumulator dtype) is ``sum_l 2**-l gD[b, l*n + t, y, x]`` with ``t = p // 2**l -
    x0_l`` over the levels where ``0 <= t < n`` and ``p // 2**l < W_l`` (``x0_l`` as the forward's
    window start), so that ``g_f1[:, y] = f2[:, y] @ A^T`` and ``g_f2[:, y] = f1[:, y] @ A``
    (the launcher's two GEMMs; the pooling's adjoint is the ``2**-l`` spread). ``gdots``: the
    contiguous ``gD`` ``(B, L*n, H, W)`` flattened; ``amat``: vectors of ``MP`` entries (rows
    padded to a multiple of ``MP``; the padding is 0). A thread per vector (launch ``(B, R, W,
    W_2p / MP)``), each level's window start and ``gD`` row offset computed once for its
    ``MP`` entries. Every ``gD`` read is at a clamped index and a select drops the taps outside,
    so a non-finite ``gD`` of a pixel whose window misses ``p`` (a NaN coordinate's) stays
    out. Each entry written once: no atomics, deterministic."""
    b, j, x, pg = wp.tid()
    y = y0 + j
    w = coords.shape[3]
    p0 = pg * MP
    n = 2 * radius + 2
    far = w2 + radius + 4
    plane = h * w
    pix = (b * nl * n * h + y) * w + x  # gD[b, 0, y, x]
    xc = type(s0)(coords[b, 0, y, x])
    zero = type(s0)(0.0)
    v = amat.dtype()
    s = s0  # 2**-l, halved after each level: exactly the forward's level scale
    for l in range(nl):
        x0 = _c.floor_clamped(xc * s, far) - radius
        wl = w2 >> l
        row = pix + l * n * plane
        for i in range(MP):
            q = (p0 + i) >> l
            t = q - x0
            g = type(s0)(gdots[row + wp.max(wp.min(t, n - 1), 0) * plane])
            v[i] += wp.where(q < wl and t >= 0 and t < n, g * s, zero)
        s = s * type(s0)(0.5)
    amat[b, j, x, pg] = v


@wp.kernel(enable_backward=False)
def grad_pooled(f1: wp.array4d(dtype=Any), coords: wp.array4d(dtype=Any), gdots: wp.array4d(dtype=Any),
                f2: wp.array4d(dtype=Any), g2: wp.array4d(dtype=Any), gf1: wp.array4d(dtype=Any),
                radius: int, nl: int, s0: Any):
    """Stereo gradients of all ``nl`` levels from the level-0 ``f2``: ``gf1`` written (a register
    sum), ``g2`` (level 0) scattered: a level-``l`` tap's ``gD * f1 / 2**l`` to its ``2**l`` positions."""
    b, c, h, w = wp.tid()
    n = 2 * radius + 2
    f1v = type(s0)(f1[b, c, h, w])
    acc = type(s0)(0.0)
    for l in range(nl):
        span = _span(l)
        wl = f2.shape[3] // span
        inv = type(s0)(1.0) / type(s0)(span)
        x0 = _c.floor_clamped(type(s0)(coords[b, 0, h, w]) * _level_scale(s0, l), f2.shape[3] + radius + 4) - radius
        for t in range(n):
            xl = x0 + t
            if xl >= 0 and xl < wl:
                gd = type(s0)(gdots[b, l * n + t, h, w]) * inv
                p = xl * span
                sv = type(s0)(0.0)
                for j in range(span):
                    sv += type(s0)(f2[b, c, h, p + j])
                    wp.atomic_add(g2, b, c, h, p + j, g2.dtype(gd * f1v))
                acc += gd * sv
    gf1[b, c, h, w] = gf1.dtype(acc)


@wp.func
def _frac(c: Any, s: Any):
    x = type(s)(c) * s
    return x - wp.floor(x)


@wp.kernel(enable_backward=False)
def stereo_interp_bwd(coords: wp.array4d(dtype=Any), grad: wp.array4d(dtype=Any), gdots: wp.array4d(dtype=Any),
                      radius: int, s0: Any, gscale: Any):
    """gD[b, l*n + t] = ((1-a) g[l*m + t] (t <= 2r) + a g[l*m + t-1] (t >= 1)) * gscale, m = 2r+1."""
    b, ch, h, w = wp.tid()
    n = 2 * radius + 2
    l = ch // n
    t = ch - l * n
    a = _frac(coords[b, 0, h, w], _level_scale(s0, l))
    acc = type(s0)(0.0)
    if t <= 2 * radius:
        acc += (type(s0)(1.0) - a) * type(s0)(grad[b, l * (n - 1) + t, h, w])
    if t >= 1:
        acc += a * type(s0)(grad[b, l * (n - 1) + t - 1, h, w])
    gdots[b, ch, h, w] = gdots.dtype(acc * gscale)


@wp.kernel(enable_backward=False)
def flow_interp(coords: wp.array4d(dtype=Any), dots: wp.array4d(dtype=Any), out: wp.array4d(dtype=Any),
                radius: int, s0: Any):
    """Bilinear in D: out[b, l*m*m + dy*m + dx] from D[l, dy..dy+1, dx..dx+1] (m = 2r+1)."""
    b, ch, h, w = wp.tid()
    m = 2 * radius + 1
    n = m + 1
    l = ch // (m * m)
    rem = ch - l * m * m
    iy = rem // m
    ix = rem - iy * m
    s = _level_scale(s0, l)
    ax = _frac(coords[b, 0, h, w], s)
    ay = _frac(coords[b, 1, h, w], s)
    one = type(s0)(1.0)
    base = (l * n + iy) * n + ix
    top = (one - ax) * type(s0)(dots[b, base, h, w]) + ax * type(s0)(dots[b, base + 1, h, w])
    bot = (one - ax) * type(s0)(dots[b, base + n, h, w]) + ax * type(s0)(dots[b, base + n + 1, h, w])
    out[b, ch, h, w] = out.dtype((one - ay) * top + ay * bot)


@wp.kernel(enable_backward=False)
def flow_interp_bwd(coords: wp.array4d(dtype=Any), grad: wp.array4d(dtype=Any), gdots: wp.array4d(dtype=Any),
                    radius: int, s0: Any, gscale: Any):
    """gD[b, (l*n + ty)*n + tx] from the <= 4 window outputs whose corners include it, times gscale."""
    b, ch, h, w = wp.tid()
    m = 2 * radius + 1
    n = m + 1
    l = ch // (n * n)
    rem = ch - l * n * n
    ty = rem // n
    tx = rem - ty * n
    s = _level_scale(s0, l)
    ax = _frac(coords[b, 0, h, w], s)
    ay = _frac(coords[b, 1, h, w], s)
    one = type(s0)(1.0)
    acc = type(s0)(0.0)
    for i in range(2):
        iy = ty - i
        if iy >= 0 and iy < m:
            wy = one - ay
            if i == 1:
                wy = ay
            for j in range(2):
                ix = tx - j
                if ix >= 0 and ix < m:
                    wx = one - ax
                    if j == 1:
                        wx = ax
                    acc += wy * wx * type(s0)(grad[b, l * m * m + iy * m + ix, h, w])
    gdots[b, ch, h, w] = gdots.dtype(acc * gscale)


@wp.func
def _grad_level(f2: wp.array4d(dtype=Any), g2: wp.array4d(dtype=Any), gdots: wp.array4d(dtype=Any),
                b: int, c: int, h: int, w: int, f1v: Any, x0: int, y0: int, base: int, radius: int):
    """Scatter ``gD * f1`` into ``g2`` and return ``sum gD * f2`` over this level's taps.

    ``n x n`` taps (``n = 2r+2``) starting at ``(y0, x0)``."""
    n = 2 * radius + 2
    acc = type(f1v)(0.0)
    for ty in range(n):
        y = y0 + ty
        if y >= 0 and y < f2.shape[2]:
            for tx in range(n):
                x = x0 + tx
                if x >= 0 and x < f2.shape[3]:
                    gd = type(f1v)(gdots[b, base + ty * n + tx, h, w])
                    acc += gd * type(f1v)(f2[b, c, y, x])
                    wp.atomic_add(g2, b, c, y, x, g2.dtype(gd * f1v))
    return acc


@wp.kernel(enable_backward=False)
def grad(f1: wp.array4d(dtype=Any), coords: wp.array4d(dtype=Any), gdots: wp.array4d(dtype=Any),
         f0: wp.array4d(dtype=Any), fa: wp.array4d(dtype=Any), fb: wp.array4d(dtype=Any), fc: wp.array4d(dtype=Any),
         g0: wp.array4d(dtype=Any), ga: wp.array4d(dtype=Any), gb: wp.array4d(dtype=Any), gc: wp.array4d(dtype=Any),
         gf1: wp.array4d(dtype=Any), radius: int, l0: int, nl: int, accumulate: int, s0: Any):
    """Flow gradients of a group of ``nl <= 4`` pooled levels starting at level ``l0`` (``s0 =
    2**-l0``); stereo has ``grad_pooled`` / ``corr_lookup_fused_tile.grad_rows``."""
    b, c, h, w = wp.tid()
    n = 2 * radius + 2
    f1v = type(s0)(f1[b, c, h, w])
    acc = type(s0)(0.0)
    for l in range(nl):
        s = _level_scale(s0, l)
        x0 = _c.floor_clamped(type(s0)(coords[b, 0, h, w]) * s, f0.shape[3] + radius + 4) - radius
        y0 = _c.floor_clamped(type(s0)(coords[b, 1, h, w]) * s, f0.shape[2] + radius + 4) - radius
        base = (l0 + l) * n * n
        if l == 0:
            acc += _grad_level(f0, g0, gdots, b, c, h, w, f1v, x0, y0, base, radius)
        elif l == 1:
            acc += _grad_level(fa, ga, gdots, b, c, h, w, f1v, x0, y0, base, radius)
        elif l == 2:
            acc += _grad_level(fb, gb, gdots, b, c, h, w, f1v, x0, y0, base, radius)
        else:
            acc += _grad_level(fc, gc, gdots, b, c, h, w, f1v, x0, y0, base, radius)
    if accumulate != 0:
        acc += type(s0)(gf1[b, c, h, w])
    gf1[b, c, h, w] = gf1.dtype(acc)


def _dots_types(io, acc):
    a = wp.array4d(dtype=io)
    return {"f1": a, "coords": wp.array4d(dtype=acc), "f0": a, "fa": a, "fb": a, "fc": a, "dots": wp.array4d(dtype=acc),
            "radius": int, "ch0": int, "s0": acc, "cscale": acc}


def _interp_types(io, acc):
    a = wp.array4d(dtype=io)
    d = wp.array4d(dtype=acc)
    return {"coords": wp.array4d(dtype=acc), "dots": d, "out": a, "grad": a, "gdots": d, "radius": int, "s0": acc,
            "gscale": acc}


def _grad_types(io, acc):
    a = wp.array4d(dtype=io)
    g = wp.array4d(dtype=acc)
    return {"f1": a, "coords": wp.array4d(dtype=acc), "gdots": wp.array4d(dtype=acc), "f0": a, "fa": a, "fb": a, "fc": a,
            "g0": g, "ga": g, "gb": g, "gc": g, "gf1": a, "s0": acc}


_c.overload_all(stereo_lookup_pooled, lambda io, acc: {"f1": wp.array4d(dtype=io), "coords": wp.array4d(dtype=acc),
                                                       "f2": wp.array4d(dtype=io), "out": wp.array4d(dtype=io),
                                                       "s0": acc, "cscale": acc})
_c.overload_all(stereo_pool_levels, lambda io, acc: {"f2": wp.array4d(dtype=io), "pooled": wp.array4d(dtype=acc),
                                                     "s0": acc})
for _k in (stereo_lookup_levels, stereo_lookup_taps):
    _c.overload_all(_k, lambda io, acc: {"f1": wp.array4d(dtype=io), "coords": wp.array4d(dtype=acc),
                                         "f2": wp.array4d(dtype=io), "pooled": wp.array4d(dtype=acc),
                                         "out": wp.array4d(dtype=io), "s0": acc, "cscale": acc})
_c.overload_all(stereo_pool_window, lambda io, acc: {"f2": wp.array4d(dtype=io), "pyr": wp.array4d(dtype=acc),
                                                     "s0": acc})
_c.overload_all(stereo_lookup_window, lambda io, acc: {"f1": wp.array4d(dtype=io), "coords": wp.array4d(dtype=acc),
                                                       "win": wp.array4d(dtype=wp.types.vector(length=PTAPS, dtype=acc)),
                                                       "out": wp.array4d(dtype=io), "s0": acc, "cscale": acc})
for _k in (stereo_grad_levels, stereo_grad_chunks):
    _c.overload_all(_k, lambda io, acc: {"gdots": wp.array4d(dtype=acc), "coords": wp.array4d(dtype=acc),
                                         "f1": wp.array4d(dtype=io), "f2": wp.array4d(dtype=io),
                                         "pooled": wp.array4d(dtype=acc), "gf1": wp.array4d(dtype=io),
                                         "gl": wp.array4d(dtype=acc), "s0": acc})
_c.overload_all(stereo_unpool_grad, lambda io, acc: {"gl": wp.array4d(dtype=acc), "g2": wp.array4d(dtype=io),
                                                     "s0": acc})
# the coefficient matrix is accumulator-dtype only: the float16 and float32 pairs give one overload
_c.overload_all(stereo_grad_matrix, lambda io, acc: {"gdots": wp.array(dtype=acc), "coords": wp.array4d(dtype=acc),
                                                     "amat": wp.array4d(dtype=wp.types.vector(length=MP, dtype=acc)),
                                                     "s0": acc})
_c.overload_all(grad_pooled, lambda io, acc: {"f1": wp.array4d(dtype=io), "coords": wp.array4d(dtype=acc),
                                              "gdots": wp.array4d(dtype=acc), "f2": wp.array4d(dtype=io),
                                              "g2": wp.array4d(dtype=acc), "gf1": wp.array4d(dtype=io), "s0": acc})
_c.overload_all(flow_dots, _dots_types)
_c.overload_all(flow_interp, lambda io, acc: {k: v for k, v in _interp_types(io, acc).items()
                                              if k not in ("grad", "gdots", "gscale")})
for _k in (stereo_interp_bwd, flow_interp_bwd):
    _c.overload_all(_k, lambda io, acc: {k: v for k, v in _interp_types(io, acc).items() if k not in ("dots", "out")})
_c.overload_all(grad, _grad_types)
