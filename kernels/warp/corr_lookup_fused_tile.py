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
