"""Row-tiled backward of the fused stereo lookup (plain Warp tiles): ``g_f2`` without global atomics.

``grad_rows``: one block per ``(b, c, h)`` target row (launch ``(B, C, H)`` x block). The
block's threads take the row's pixels ``w`` in turn (stride ``block_dim``); each pixel spreads
``gD * f1 / 2**l`` of every level-``l`` tap to the ``2**l`` level-0 positions the tap pools.
Those positions all lie in ``lo + 1 .. lo + (n+1)*S - 1`` (``lo = floor(x) - (r+1)*S``,
``S = 2**(L-1)``, ``n = 2r+2``): a tap of level ``l`` covers ``[(floor(x/2**l) - r + t) *
2**l, + 2**l)`` and ``floor(x/2**l) * 2**l`` lies in ``[floor(x) - 2**l + 1, floor(x)]``, so
level ``l``'s taps span ``[floor(x) - (r+1)*2**l + 1, floor(x) + (r+2)*2**l - 1]``. So each
pixel walks that window (``(n+1)*S - 1`` positions) once,
sums the coefficient ``c(p)`` of position ``p`` over the levels and

- adds ``c(p) * f1`` to the row's gradient, a ``WMAX``-wide shared-memory tile
  (``tile_scatter_add``: shared atomics within the block; the block owns its row, so the
  row is stored once, in the I/O dtype, with no zero fill, no global atomic and no cast pass);
- adds ``c(p) * f2[p]`` to its own ``g_f1`` (a register sum, written once).

``stereo_lookup_rows`` (forward): one block per ``(b, h, strip)`` (launch ``(B, H, strips)``
x block). Per chunk of ``CC`` channels the block loads the level-0 ``f2`` row once
(``tile_load``, zero past the row) into a shared tile in the accumulator dtype, which level 0's
taps read directly, and pools levels 1 .. 3 from it into a shared tile ``P`` ``(CC, PMAX)``
(level ``l`` at ``WROW - (2*WROW >> l)``, one floor pooling by ``2**l``, equal to the
reference's nested pooling up to rounding): no copy of level 0 into ``P``. Each thread owns
one (pixel, level) slot: ``strip`` pixels times the levels, ``strip`` a multiple of 32 where the
block allows it so every warp reads one level (no divergence), and keeps the level's
``n = 2r+2`` tap sums in registers (``TAPS`` unrolled) over all chunks: per channel one ``f1``
read (coalesced over the strip's pixels) and ``n`` shared reads, no global gather and no
pooling sum per tap, where ``stereo_lookup_pooled`` reads ``2**l`` values of ``f2`` per tap from
global memory for each of its four-output threads. Taps outside the level read a clamped
position and are zeroed by a select (so a non-finite value there cannot leak in); the outputs
are interpolated from the registers. Limits: ``r <= 4`` (``TAPS``), at most ``LMAX`` levels,
target rows of at most ``WROW`` positions; the launcher falls back to ``stereo_lookup_pooled``
beyond them.

``stereo_grad_strips`` (backward, from ``gD``): one block per target row and group of
channels ``(b, h, channel group)`` (launch ``(B, H, ceil(C / group))`` x block: the groups give
the GPU enough blocks at batch 1) walks the row in strips of ``SPB`` pixels. Per strip it builds the
coefficient matrix ``A[k, j]``: pixel ``j``'s summed level coefficient at window position
``lo_j + k`` (the window of ``grad_rows``, ``count = (n+1)*2**(L-1) - 1 <= KMAX`` positions), read
from ``gD`` once per pixel instead of once per channel. Then, with no atomics and no barrier
inside the channel loops:

- ``g_f1[c, j] = sum_k A[k, j] * f2[c, lo_j + k]``, a thread per ``(c, j)``;
- ``g_f2[c, p] += sum_j A[p - lo_j, j] * f1[c, j]``, a thread per ``(c, p)`` over the positions
  the strip's windows cover. The block owns its row's channels, so this read-modify-write is race-free
  and in strip order: ``g_f2`` is deterministic. The buffer is in the accumulator dtype; the
  block zeroes its row first (no fill launch).

``stereo_grad_f2_rows`` (the ``gather`` backward's ``g_f2``, with
``corr_lookup_fused.stereo_grad_levels`` for ``g_f1``): one block per target row and group of
``GCH`` channels (launch ``(B, H, ceil(C / GCH))`` x block). Each thread takes a (pixel, level)
slot (level-major, so a warp's pixels share a level) and adds ``gD * f1`` of its ``2r+2`` taps
into the level's row of a shared tile holding levels 0 .. 3 side by side (``tile_scatter_add``:
shared float atomics, a block barrier per call). Then each (channel, position) ``p`` sums
``G_l[p >> l] / 2**l`` over the levels (the pooling's adjoint) and stores ``g_f2`` once in the
I/O dtype: no global atomics, no zero fill, no cast pass, ``2r+2`` products a tap instead of
the strips kernel's window of ``(2r+3) * 2**(L-1) - 1`` positions. Limits: ``r <= 4``, at most
``LMAX`` levels, target rows of at most ``WROW`` positions (the launcher takes the strips
kernel beyond them). The rounding order of ``g_f2`` is unspecified, as with ``grad_rows``.

``grad_rows`` instead walks the window for every channel, reading ``gD`` for each position and
level, and pays a block barrier per position (``tile_scatter_add``).

Non-finite / huge ``x`` clamp (``common.floor_clamped``) far outside the row: no position is
touched, as in ``corr_lookup_fused.grad``. Shared atomics make the rounding order of ``g_f2`` unspecified
(each row is reduced within one block, never across blocks). The launcher uses this kernel
for target rows of at most ``WMAX`` positions and ``corr_lookup_fused.grad_pooled`` above that.
"""

from __future__ import annotations

from typing import Any

import warp as wp

from twins_rt._kernel_loader import warp_module

_c = warp_module("common")
_f = warp_module("corr_lookup_fused")

TAPS = _f.TAPS  # tap sums per thread of stereo_lookup_rows: n = 2r+2 for r <= 4 (the gather kernel's limit)
LMAX = wp.constant(4)  # levels stereo_lookup_rows pools
WROW = wp.constant(384)  # widest level-0 target row stereo_lookup_rows holds (KITTI's 1248 / 4 = 312)
CC = wp.constant(8)  # channels per shared chunk of stereo_lookup_rows
WROW2 = wp.constant(192)  # WROW / 2, / 4, / 8: the pooled rows (tile shapes are literal constants)
WROW4 = wp.constant(96)
WROW8 = wp.constant(48)
PMAX = wp.constant(336)  # WROW * (1/2 + 1/4 + 1/8): levels 1 .. 3 side by side (level 0 has its own tile)
OFF2 = wp.constant(192)  # level 2's offset in the pooled tile (level 1's is 0, level 3's OFF3)
OFF3 = wp.constant(288)
SPB = wp.constant(32)  # pixels per strip of stereo_grad_strips
SPBP = wp.constant(33)  # the row pitch of its coefficient tile: SPB + 1 (see stereo_grad_strips)
KMAX = wp.constant(88)  # window positions stereo_grad_strips holds per pixel: (2r+3) * 2**(L-1) - 1 for r <= 4, L <= 4
GCH = wp.constant(8)  # channels per block of stereo_grad_f2_rows
PTOT = wp.constant(720)  # WROW * (1 + 1/2 + 1/4 + 1/8): its levels 0 .. 3 side by side (level l at 2*WROW - 2*WROW / 2**l)
WMAX = wp.constant(1024)  # widest target row (level 0) a block holds: 4 KB of float32 (the launcher
# checks rows against this value before it launches)


@wp.kernel(enable_backward=False)
def grad_rows(f1: wp.array4d(dtype=Any), coords: wp.array4d(dtype=Any), gdots: wp.array4d(dtype=Any),
              f2: wp.array4d(dtype=Any), g2: wp.array4d(dtype=Any), gf1: wp.array4d(dtype=Any),
              radius: int, nl: int, s0: Any):
    b, c, h, lane = wp.tid()
    threads = wp.block_dim()
    n = 2 * radius + 2
    width = f1.shape[3]
    w2 = f2.shape[3]
    far = w2 + radius + 4
    big = _f._span(nl - 1)
    count = (n + 1) * big - 1
    row = wp.tile_zeros(shape=WMAX, dtype=type(s0), storage="shared")
    for it in range((width + threads - 1) // threads):  # the same trip counts in every thread
        w = it * threads + lane
        active = w < width
        wc = wp.min(w, width - 1)
        f1v = type(s0)(f1[b, c, h, wc])
        x = type(s0)(coords[b, 0, h, wc])
        lo = _c.floor_clamped(x, far) - (radius + 1) * big + 1  # the window's first position
        acc = type(s0)(0.0)
        for k in range(count):
            p = lo + k
            coef = type(s0)(0.0)
            if active and p >= 0 and p < w2:
                for l in range(nl):
                    span = _f._span(l)
                    q = p // span - (_c.floor_clamped(x * _f._level_scale(s0, l), far) - radius)
                    if q >= 0 and q < n and p // span < w2 // span:
                        coef += type(s0)(gdots[b, l * n + q, h, wc]) / type(s0)(span)
                acc += coef * type(s0)(f2[b, c, h, p])
            has = active and p >= 0 and p < w2
            wp.tile_scatter_add(row, wp.clamp(p, 0, WMAX - 1), coef * f1v, has)
        if active:
            gf1[b, c, h, w] = gf1.dtype(acc)
    wp.tile_store(g2[b, c, h], wp.tile_astype(row, g2.dtype))


_c.overload_all(grad_rows, lambda io, acc: {"f1": wp.array4d(dtype=io), "coords": wp.array4d(dtype=acc),
                                            "gdots": wp.array4d(dtype=acc), "f2": wp.array4d(dtype=io),
                                            "g2": wp.array4d(dtype=io), "gf1": wp.array4d(dtype=io), "s0": acc})


@wp.kernel(enable_backward=False)
def stereo_lookup_rows(f1: wp.array4d(dtype=Any), coords: wp.array4d(dtype=Any), f2: wp.array4d(dtype=Any),
                       out: wp.array4d(dtype=Any), radius: int, nl: int, strip: int, s0: Any, cscale: Any):
    b, h, sidx, lane = wp.tid()
    threads = wp.block_dim()
    n = 2 * radius + 2
    m = n - 1
    width = f1.shape[3]
    chans = f1.shape[1]
    w2 = f2.shape[3]
    far = w2 + radius + 4
    slots = strip * nl
    one = type(s0)(1.0)
    zero = type(s0)(0.0)
    pooled = wp.tile_zeros(shape=(CC, PMAX), dtype=type(s0), storage="shared")
    level0 = wp.tile_zeros(shape=(CC, WROW), dtype=type(s0), storage="shared")
    for it in range((slots + threads - 1) // threads):  # the same trip counts in every thread
        slot = it * threads + lane
        l = wp.min(slot // strip, nl - 1)
        w = sidx * strip + slot - (slot // strip) * strip
        active = slot < slots and w < width
        wc = wp.min(w, width - 1)
        span = _f._span(l)
        wl = w2 // span
        off = WROW - (2 * WROW) // span  # in the pooled tile; level 0 reads level0
        x = type(s0)(coords[b, 0, h, wc]) * _f._level_scale(s0, l)
        a = x - wp.floor(x)
        x0 = _c.floor_clamped(x, far) - radius
        acc = wp.vector(dtype=type(s0), length=TAPS)
        for c0 in range(0, chans, CC):
            row = wp.tile_load(f2, shape=(1, CC, 1, WROW), offset=(b, c0, h, 0), storage="shared")
            # one conversion to the accumulator dtype, into a shared tile the pooling sums read as
            # views (an astype per level allocated a shared copy each: 72 KB a block at fp32)
            wp.tile_assign(level0, wp.tile_astype(wp.tile_reshape(row, shape=(CC, WROW)), type(s0)))
            if nl > 1:
                p1 = wp.tile_sum(wp.tile_reshape(level0, shape=(CC, WROW2, 2)), axis=2)
                wp.tile_assign(pooled, p1 * type(s0)(0.5), offset=(0, 0))
            if nl > 2:
                p2 = wp.tile_sum(wp.tile_reshape(level0, shape=(CC, WROW4, 4)), axis=2)
                wp.tile_assign(pooled, p2 * type(s0)(0.25), offset=(0, OFF2))
            if nl > 3:
                p3 = wp.tile_sum(wp.tile_reshape(level0, shape=(CC, WROW8, 8)), axis=2)
                wp.tile_assign(pooled, p3 * type(s0)(0.125), offset=(0, OFF3))
            if active:
                for c in range(CC):
                    ch = c0 + c
                    f1v = zero
                    if ch < chans:
                        f1v = type(s0)(f1[b, ch, h, wc])
                    # two loops, not one with the tile chosen per tap: that form (a select inside the
                    # unrolled taps) built at 255 registers with a 280 B spill frame on sm_90
                    if l == 0:  # warp-uniform: a strip of 32 pixels per level (rows_strip)
                        for t in range(TAPS):
                            p = wp.clamp(x0 + t, 0, wp.max(wl - 1, 0))
                            acc[t] = acc[t] + f1v * level0[c, p]
                    else:
                        for t in range(TAPS):
                            p = wp.clamp(x0 + t, 0, wp.max(wl - 1, 0))
                            acc[t] = acc[t] + f1v * pooled[c, off + p]
        if active:
            d = wp.vector(dtype=type(s0), length=TAPS)
            for t in range(TAPS):
                inside = x0 + t >= 0 and x0 + t < wl
                d[t] = wp.where(inside, acc[t] * cscale, zero)
            base = l * m
            for k in range(TAPS - 1):
                if k < m:
                    out[b, base + k, h, w] = out.dtype((one - a) * d[k] + a * d[k + 1])


_c.overload_all(stereo_lookup_rows, lambda io, acc: {"f1": wp.array4d(dtype=io), "coords": wp.array4d(dtype=acc),
                                                     "f2": wp.array4d(dtype=io), "out": wp.array4d(dtype=io),
                                                     "s0": acc, "cscale": acc})


@wp.kernel(enable_backward=False)
def stereo_grad_strips(f1: wp.array4d(dtype=Any), coords: wp.array4d(dtype=Any), gdots: wp.array4d(dtype=Any),
                       f2: wp.array4d(dtype=Any), g2: wp.array4d(dtype=Any), gf1: wp.array4d(dtype=Any),
                       radius: int, nl: int, group: int, s0: Any):
    b, h, cg, lane = wp.tid()
    threads = wp.block_dim()
    n = 2 * radius + 2
    width = f1.shape[3]
    c_lo = cg * group  # this block's channels: c_lo .. c_lo + chans - 1
    chans = wp.min(group, f1.shape[1] - c_lo)
    w2 = f2.shape[3]
    far = w2 + radius + 4
    big = _f._span(nl - 1)
    count = (n + 1) * big - 1
    zero = type(s0)(0.0)
    # A[k, j] with a row pitch of SPB + 1 words: g_f2's lanes read A[p - lo_j, j] for consecutive
    # p at one j, a column; with a pitch of 32 every lane of a warp hits one bank (a 32-way
    # conflict, 32 shared wavefronts per read), with 33 each lane its own. g_f1's and A's own
    # row-wise accesses (consecutive j) stay conflict-free
    coef_tile = wp.tile_zeros(shape=(KMAX, SPBP), dtype=type(s0), storage="shared")
    lo_tile = wp.tile_zeros(shape=SPB, dtype=int, storage="shared")
    for it in range((chans * w2 + threads - 1) // threads):  # the block's row of g2 zeroed (no fill launch)
        item = it * threads + lane
        if item < chans * w2:
            c = item // w2
            g2[b, c_lo + c, h, item - c * w2] = g2.dtype(0.0)
    for s in range((width + SPB - 1) // SPB):  # the same trip counts in every thread
        base = s * SPB
        ncols = wp.min(SPB, width - base)
        # a block barrier (a scatter that writes nothing): the last strip's reads of lo_tile end
        # before this strip's writes, which land before the scatter's own barrier
        wp.tile_scatter_masked(lo_tile, 0, 0, False)
        for it in range((SPB + threads - 1) // threads):  # each column's window start
            j = it * threads + lane
            wc = wp.min(base + wp.min(j, ncols - 1), width - 1)
            lo = _c.floor_clamped(type(s0)(coords[b, 0, h, wc]), far) - (radius + 1) * big + 1
            wp.tile_scatter_masked(lo_tile, wp.min(j, SPB - 1), lo, j < ncols)
        for it in range((count * SPB + threads - 1) // threads):  # A[k, j], one writer per entry
            item = it * threads + lane
            k = item // SPB
            j = item - k * SPB
            has = k < count and j < ncols
            wc = wp.min(base + wp.min(j, ncols - 1), width - 1)
            p = lo_tile[j] + k
            coef = zero
            if has and p >= 0 and p < w2:
                x = type(s0)(coords[b, 0, h, wc])
                for l in range(nl):
                    span = _f._span(l)
                    q = p // span - (_c.floor_clamped(x * _f._level_scale(s0, l), far) - radius)
                    if q >= 0 and q < n and p // span < w2 // span:
                        coef += type(s0)(gdots[b, l * n + q, h, wc]) / type(s0)(span)
            wp.tile_scatter_masked(coef_tile, wp.min(k, KMAX - 1), j, coef, has)
        # g_f1 of the strip's pixels: a thread per (channel, pixel)
        for it in range((chans * SPB + threads - 1) // threads):
            item = it * threads + lane
            c = item // SPB
            j = item - c * SPB
            if c < chans and j < ncols:
                lo = lo_tile[j]
                acc = zero
                for k in range(count):
                    p = lo + k
                    if p >= 0 and p < w2:
                        acc += coef_tile[k, j] * type(s0)(f2[b, c_lo + c, h, p])
                gf1[b, c_lo + c, h, base + j] = gf1.dtype(acc)
        # g_f2 over the positions the strip's windows cover: a thread per (channel, position)
        pmin = w2
        pmax = int(-1)
        for j in range(ncols):
            pmin = wp.min(pmin, lo_tile[j])
            pmax = wp.max(pmax, lo_tile[j] + count - 1)
        pmin = wp.max(pmin, 0)
        pmax = wp.min(pmax, w2 - 1)
        span_p = wp.max(pmax - pmin + 1, 0)
        for it in range((chans * span_p + threads - 1) // threads):
            item = it * threads + lane
            c = item // wp.max(span_p, 1)
            p = pmin + item - c * span_p
            if c < chans:
                acc = zero
                for j in range(ncols):
                    k = p - lo_tile[j]
                    if k >= 0 and k < count:
                        acc += coef_tile[k, j] * type(s0)(f1[b, c_lo + c, h, base + j])
                g2[b, c_lo + c, h, p] = g2[b, c_lo + c, h, p] + g2.dtype(acc)
        # the next strip's first barrier orders this strip's tile reads and g2 writes before its own


_c.overload_all(stereo_grad_strips, lambda io, acc: {"f1": wp.array4d(dtype=io), "coords": wp.array4d(dtype=acc),
                                                     "gdots": wp.array4d(dtype=acc), "f2": wp.array4d(dtype=io),
                                                     "g2": wp.array4d(dtype=acc), "gf1": wp.array4d(dtype=io),
                                                     "s0": acc})


@wp.func
def _level_row(span: int):
    """Where level ``log2(span)`` starts in ``stereo_grad_f2_rows``' tile (levels 0 .. 3 side by side)."""
    return 2 * WROW - (2 * WROW) // span


@wp.kernel(enable_backward=False)
def stereo_grad_f2_rows(f1: wp.array4d(dtype=Any), coords: wp.array4d(dtype=Any), gdots: wp.array4d(dtype=Any),
                        g2: wp.array4d(dtype=Any), radius: int, nl: int, s0: Any):
    b, h, cg, lane = wp.tid()
    threads = wp.block_dim()
    n = 2 * radius + 2
    width = f1.shape[3]
    w2 = g2.shape[3]
    far = w2 + radius + 4
    c_lo = cg * GCH  # this block's channels: c_lo .. c_lo + chans - 1
    chans = wp.min(GCH, f1.shape[1] - c_lo)
    zero = type(s0)(0.0)
    # the level-l gradients of the block's channels, levels side by side (shared float atomics)
    gt = wp.tile_zeros(shape=(GCH, PTOT), dtype=type(s0), storage="shared")
    slots = width * nl
    for it in range((slots + threads - 1) // threads):  # the same trip counts in every thread
        slot = it * threads + lane
        active = slot < slots
        l = wp.min(slot // width, nl - 1)  # level-major: the pixels of a warp share a level
        j = wp.min(slot - (slot // width) * width, width - 1)
        span = _f._span(l)
        wl = w2 // span
        off = _level_row(span)
        x0 = _c.floor_clamped(type(s0)(coords[b, 0, h, j]) * _f._level_scale(s0, l), far) - radius
        gd = wp.vector(dtype=type(s0), length=TAPS)
        for t in range(TAPS):
            if active and t < n and x0 + t >= 0 and x0 + t < wl:
                gd[t] = type(s0)(gdots[b, l * n + t, h, j])
        for c in range(GCH):
            if c < chans:  # block-uniform (chans is the block's), so every thread meets the same barriers
                f1v = zero
                if active:
                    f1v = type(s0)(f1[b, c_lo + c, h, j])
                for t in range(TAPS):
                    if t < n:  # block-uniform too: no barrier for the taps a radius below 4 leaves unused
                        has = active and x0 + t >= 0 and x0 + t < wl
                        wp.tile_scatter_add(gt, c, off + wp.clamp(x0 + t, 0, wp.max(wl - 1, 0)), gd[t] * f1v, has)
    # the last scatter's barrier orders every add before these reads
    for it in range((chans * w2 + threads - 1) // threads):
        item = it * threads + lane
        if item < chans * w2:
            c = item // w2
            p = item - c * w2
            v = zero
            for l in range(nl):
                span = _f._span(l)
                q = p // span
                if q < w2 // span:
                    v += gt[c, _level_row(span) + q] / type(s0)(span)
            g2[b, c_lo + c, h, p] = g2.dtype(v)


_c.overload_all(stereo_grad_f2_rows, lambda io, acc: {"f1": wp.array4d(dtype=io), "coords": wp.array4d(dtype=acc),
                                                      "gdots": wp.array4d(dtype=acc), "g2": wp.array4d(dtype=io),
                                                      "s0": acc})
