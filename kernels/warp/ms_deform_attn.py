"""Multi-scale deformable attention sampling kernels (plain Warp): Deformable DETR's
``ms_deform_attn`` core, as Mask2Former's pixel decoder calls it.

``value`` ``(N, S, M, D)`` holds every level's map flattened (level ``l`` at rows
``start_l .. start_l + H_l*W_l - 1``, row-major ``y*W_l + x``); ``loc`` ``(N, Q*M, L*P, 2)`` the
sampling positions ``(x, y)`` in ``[0, 1]`` of each (query, head) and (level, point), in the
accumulator dtype (float32 for half-precision values); ``wgt``
``(N, Q*M, L*P)`` their attention weights (Warp arrays have at most 4 dimensions: the launcher
views the op's ``(N, Q, M, L, P[, 2])`` tensors so, without a copy). The output ``(N, Q, M*D)`` is ``sum_{l,p} wgt * bilinear(value_l, loc)`` with
``grid_sample``'s conventions (``align_corners=False``: pixel ``x*W - 0.5``, computed as
``grid_sample`` computes it; corners outside the map read 0).

- ``forward`` (``deform_forward = "lanes"``): a thread per ``(n, q, m, d)`` (launch ``(N, Q, M, D)``): the lanes of a warp are
  consecutive channels ``d`` of one (query, head), so every corner read of ``value`` is one
  coalesced row segment and the positions and weights are warp-uniform loads. Accumulates in
  the accumulator dtype. Corners read clamped positions, selected (no branch between reads),
  two samples a step.
- ``forward_channels`` (``deform_forward = "channels"``): a thread per ``DG`` channels of one
  (query, head): the position, weight, cell and bilinear factors of a sample once for them,
  where ``forward`` computes them in each of its ``D`` lanes (on the H100 of 2026-12-25
  ``forward`` ran at 76 % of the SMs' issue rate and 3 % of DRAM: the per-lane arithmetic, not
  the reads, bounds it), then ``4 * DG`` independent corner reads.
- ``sample_cells`` + ``forward_split`` (``deform_forward = "split"``; on the H100 of 2026-12-25,
  session 19, 0.082 against ``forward``'s 0.096 ms in graph replay at 640x320, same call; D-57):
  the arithmetic of each
  sample once, in a thread per sample that writes its corner factors, weight and rows (the
  accumulator dtype, 6 + 4 values a sample); then a thread per channel as in ``forward``, whose
  reads of them are the same in every lane of a warp, and whose corner reads stay one
  coalesced segment each (``forward_channels`` gives that up: a warp spans 8 heads, so one
  corner read touches 8 rows).
- ``sample_cells_t`` + ``forward_split4`` (``deform_forward = "split4"``, D-60): the first pass
  into ``[n, qm, k, i]`` buffers (coalesced stores), the second four samples a step, their
  reads in flight together.
- ``sample_cells_t`` + ``forward_split4x2`` (``deform_forward = "split4x2"``, the default since
  the H200 run of 2026-12-25, session 20: 0.054 against split's 0.081 and split4's 0.075 ms in
  graph replay at 640x320, same call; D-63): split4 with two channels a thread, so each
  sample's factor and row reads and their index arithmetic serve two channels.
- ``backward_value``: the same threads; ``g_value`` by ``atomic_add`` (coalesced over ``d``: the
  queries that sample one corner overlap in a data-dependent way) into an accumulator-dtype buffer.
- ``backward_points``: a thread per sample; ``g_loc`` and ``g_wgt``, sums over the head's ``D``
  channels, in registers, each written once (deterministic). Before, the ``D`` threads of a head
  added them with ``atomic_add`` to one address each, which serialises.

Levels are passed as scalars (``h0, w0, .. h3, w3``, starts ``s0 .. s3``): at most ``LMAX``
levels, no device array built from host data, so a call is CUDA-graph capturable.

Non-finite positions: ``floor`` becomes an index only through ``common.floor_clamped``
(clamped far outside the map), so a NaN or infinite position reads no value and gives
``value`` no gradient; its sample is NaN, as ``grid_sample``'s is, so the (query, head)'s
output is NaN. A huge finite position samples 0 (zero padding).
"""

from __future__ import annotations

from typing import Any

import warp as wp

from twins_rt._kernel_loader import warp_module

_c = warp_module("common")

LMAX = wp.constant(4)  # levels a launch takes (Mask2Former's pixel decoder uses 3)
DG = wp.constant(8)  # channels a thread of forward_channels


@wp.func
def _level(l: int, h0: int, w0: int, h1: int, w1: int, h2: int, w2: int, h3: int, w3: int,
           s0: int, s1: int, s2: int, s3: int):
    """``H_l, W_l, start_l`` of level ``l``."""
    v = wp.vec3i(h3, w3, s3)
    if l == 0:
        v = wp.vec3i(h0, w0, s0)
    elif l == 1:
        v = wp.vec3i(h1, w1, s1)
    elif l == 2:
        v = wp.vec3i(h2, w2, s2)
    return v[0], v[1], v[2]


@wp.func
def _point(loc: wp.array4d(dtype=Any), wgt: wp.array3d(dtype=Any), n: int, qm: int, i: int, ww: int, hh: int,
           z: Any):
    """Sample ``i`` of (query, head) ``qm`` on a ``ww x hh`` map: its pixel ``(x, y)``, its weight,
    the cell's corner ``(x0, y0)`` (clamped far outside for a non-finite or huge position) and
    the fractions ``(fx, fy)`` within the cell."""
    x = _pixel(type(z)(loc[n, qm, i, 0]), ww)
    y = _pixel(type(z)(loc[n, qm, i, 1]), hh)
    x0 = _c.floor_clamped(x, ww + 2)
    y0 = _c.floor_clamped(y, hh + 2)
    return x, y, type(z)(wgt[n, qm, i]), x0, y0, x - type(z)(x0), y - type(z)(y0)


@wp.func
def _corner(x0: int, y0: int, fx: Any, fy: Any, c: int, ww: int, hh: int):
    """Corner ``c`` (0 .. 3: x + 2y) of the cell: its row in the level (-1 outside the map) and
    its bilinear factors along x and y."""
    one = type(fx)(1.0)
    xi = x0 + c % 2
    yi = y0 + c // 2
    inside = xi >= 0 and xi < ww and yi >= 0 and yi < hh
    return wp.where(inside, yi * ww + xi, -1), wp.where(c % 2 == 1, fx, one - fx), wp.where(c // 2 == 1, fy, one - fy)


@wp.func
def _nonfinite(x: Any, y: Any):
    """0 for a finite position, NaN for a NaN or infinite one: ``grid_sample``'s sample there
    is NaN (its interpolation weights are), so the output is NaN, and its weight's gradient too."""
    return (x - x) + (y - y)


@wp.func
def _pixel(u: Any, size: int):
    """``grid_sample``'s pixel of position ``u`` in ``[0, 1]`` (``align_corners=False``), in its
    own order of operations: ``g = 2u - 1``, ``((g + 1) * size - 1) / 2``. The same rounding
    matters: the model's initial sampling points lie exactly on pixel centres, where the
    bilinear weights' slope changes, and a last-bit difference would pick the other side."""
    one = type(u)(1.0)
    g = type(u)(2.0) * u - one
    return ((g + one) * type(u)(size) - one) * type(u)(0.5)


@wp.func
def _cell_rows(x0: int, y0: int, ww: int, hh: int, start: int):
    """Rows of ``value`` of the cell's four corners (x0, y0), (x0+1, y0), (x0, y0+1), (x0+1, y0+1),
    each clamped into the map: every read is in bounds, and :func:`_cell_inside` says which count."""
    xa = wp.clamp(x0, 0, ww - 1)
    xb = wp.clamp(x0 + 1, 0, ww - 1)
    ya = start + wp.clamp(y0, 0, hh - 1) * ww
    yb = start + wp.clamp(y0 + 1, 0, hh - 1) * ww
    return ya + xa, ya + xb, yb + xa, yb + xb


@wp.func
def _cell_inside(x0: int, y0: int, ww: int, hh: int):
    """Whether each of the cell's corners (x0, y0), (x0+1, y0), (x0, y0+1), (x0+1, y0+1) lies inside
    the map (the order of :func:`_cell_rows`)."""
    in_x0 = x0 >= 0 and x0 < ww
    in_x1 = x0 + 1 >= 0 and x0 + 1 < ww
    in_y0 = y0 >= 0 and y0 < hh
    in_y1 = y0 + 1 >= 0 and y0 + 1 < hh
    return in_x0 and in_y0, in_x1 and in_y0, in_x0 and in_y1, in_x1 and in_y1


@wp.func
def _corner_factors(fx: Any, fy: Any):
    """The bilinear factors of the cell's corners, in :func:`_cell_rows`' order: ``(1-fx)(1-fy)``,
    ``fx(1-fy)``, ``(1-fx)fy``, ``fx fy``."""
    one = type(fx)(1.0)
    return (one - fx) * (one - fy), fx * (one - fy), (one - fx) * fy, fx * fy


@wp.func
def _corner_sum(base: Any, k00: bool, k01: bool, k10: bool, k11: bool, c00: Any, c01: Any, c10: Any, c11: Any,
                v00: Any, v01: Any, v10: Any, v11: Any):
    """``base`` plus each corner's factor times its value, corner by corner in :func:`_cell_rows`'
    order, 0 for a corner outside the map (a select after the product: a non-finite value read
    at its clamped position cannot leak in)."""
    zero = type(base)(0.0)
    s = base
    s += wp.where(k00, c00 * v00, zero)
    s += wp.where(k01, c01 * v01, zero)
    s += wp.where(k10, c10 * v10, zero)
    s += wp.where(k11, c11 * v11, zero)
    return s


@wp.func
def _sample(value: wp.array4d(dtype=Any), loc: wp.array4d(dtype=Any), wgt: wp.array3d(dtype=Any), n: int, qm: int,
            m: int, d: int, i: int, ww: int, hh: int, start: int, z: Any):
    """Weight times bilinear sample of channel ``d`` at sample ``i`` of (query, head) ``qm``.
    The four corners read clamped positions (no branch between the reads, so they are in
    flight together) and a select drops those outside the map: the sum is the one the
    guarded form makes, term for term, and a non-finite value at a clamped corner cannot leak
    in. Maps are at least 1 x 1 (the public function checks)."""
    x, y, a, x0, y0, fx, fy = _point(loc, wgt, n, qm, i, ww, hh, z)
    r00, r01, r10, r11 = _cell_rows(x0, y0, ww, hh, start)
    k00, k01, k10, k11 = _cell_inside(x0, y0, ww, hh)
    c00, c01, c10, c11 = _corner_factors(fx, fy)
    v00 = type(z)(value[n, r00, m, d])
    v01 = type(z)(value[n, r01, m, d])
    v10 = type(z)(value[n, r10, m, d])
    v11 = type(z)(value[n, r11, m, d])
    sample = _corner_sum(_nonfinite(x, y), k00, k01, k10, k11, c00, c01, c10, c11, v00, v01, v10, v11)
    return a * sample


@wp.kernel(enable_backward=False)
def forward(value: wp.array4d(dtype=Any), loc: wp.array4d(dtype=Any), wgt: wp.array3d(dtype=Any),
            out: wp.array3d(dtype=Any), nl: int, npts: int, h0: int, w0: int, h1: int, w1: int, h2: int, w2: int,
            h3: int, w3: int, s0: int, s1: int, s2: int, s3: int, z: Any):
    """Two samples a step (:func:`_sample` twice, independent until they are added), so a
    thread has eight corner reads in flight; added in sample order."""
    n, q, m, d = wp.tid()
    dd = value.shape[3]
    qm = q * value.shape[2] + m
    acc = type(z)(0.0)
    for l in range(nl):
        hh, ww, start = _level(l, h0, w0, h1, w1, h2, w2, h3, w3, s0, s1, s2, s3)
        i0 = l * npts
        for p in range(0, npts - 1, 2):
            s_a = _sample(value, loc, wgt, n, qm, m, d, i0 + p, ww, hh, start, z)
            s_b = _sample(value, loc, wgt, n, qm, m, d, i0 + p + 1, ww, hh, start, z)
            acc += s_a
            acc += s_b
        if npts % 2 == 1:
            acc += _sample(value, loc, wgt, n, qm, m, d, i0 + npts - 1, ww, hh, start, z)
    out[n, q, m * dd + d] = out.dtype(acc)


@wp.kernel(enable_backward=False)
def forward_channels(value: wp.array4d(dtype=Any), loc: wp.array4d(dtype=Any), wgt: wp.array3d(dtype=Any),
                     out: wp.array3d(dtype=Any), nl: int, npts: int, h0: int, w0: int, h1: int, w1: int, h2: int,
                     w2: int, h3: int, w3: int, s0: int, s1: int, s2: int, s3: int, z: Any):
    """A thread per ``(n, q, m, group of DG channels)`` (launch ``(N, Q, M, ceil(D / DG))``): each
    sample's position, weight, cell and bilinear factors once for its ``DG`` channels, then their
    ``4 * DG`` corner reads, all independent. Channels past ``D`` read channel ``D - 1`` and are
    not written. The same sums as :func:`forward`, term for term and in sample order."""
    n, q, m, g = wp.tid()
    dd = value.shape[3]
    d0 = g * DG
    qm = q * value.shape[2] + m
    acc = wp.vector(z, z, z, z, z, z, z, z)
    for l in range(nl):
        hh, ww, start = _level(l, h0, w0, h1, w1, h2, w2, h3, w3, s0, s1, s2, s3)
        for p in range(npts):
            x, y, a, x0, y0, fx, fy = _point(loc, wgt, n, qm, l * npts + p, ww, hh, z)
            r00, r01, r10, r11 = _cell_rows(x0, y0, ww, hh, start)
            k00, k01, k10, k11 = _cell_inside(x0, y0, ww, hh)
            c00, c01, c10, c11 = _corner_factors(fx, fy)
            bad = _nonfinite(x, y)
            for j in range(DG):
                dj = wp.min(d0 + j, dd - 1)
                v00 = type(z)(value[n, r00, m, dj])
                v01 = type(z)(value[n, r01, m, dj])
                v10 = type(z)(value[n, r10, m, dj])
                v11 = type(z)(value[n, r11, m, dj])
                sample = _corner_sum(bad, k00, k01, k10, k11, c00, c01, c10, c11, v00, v01, v10, v11)
                acc[j] += a * sample
    for j in range(DG):
        if d0 + j < dd:
            out[n, q, m * dd + d0 + j] = out.dtype(acc[j])


_CELLS_DOC = """The first pass of the ``split`` forward: a thread per sample (launch ``(N, Q*M, L*P)``)
    writes what every channel of it needs: ``cw[n, qm, i]`` = the four corners' bilinear factors
    (``(1-fx)(1-fy), fx(1-fy), (1-fx)fy, fx fy``), the weight and the non-finite term (0, or NaN
    for a NaN / infinite position), ``cr[n, qm, i]`` = the corners' rows of ``value`` (``-1``
    outside the map)."""

_CELLS_T_DOC = """``sample_cells`` for ``split4``, into ``cw[n, qm, k, i]`` and ``cr[n, qm, k, i]``: the
    lanes of a warp, consecutive samples, write each value to consecutive addresses (one
    segment a store), where ``sample_cells``' ``[n, qm, i, k]`` spreads a store over 24 or 16
    bytes a lane (six and four times the L2 sectors)."""


@wp.func
def _at(a: wp.array4d(dtype=Any), n: int, qm: int, i: int, k: int, tr: int):
    """``a[n, qm, i, k]``, or ``a[n, qm, k, i]`` for the transposed buffers (``tr``, a literal)."""
    if tr != 0:
        return a[n, qm, k, i]
    return a[n, qm, i, k]


def _sample_cells_kernel(transposed: int, name: str, doc: str):
    """The split forward's first pass, writing ``[n, qm, i, k]`` (``sample_cells``) or
    ``[n, qm, k, i]`` (``sample_cells_t``); one code (the layout a captured constant)."""
    tr = wp.constant(transposed)

    @wp.func
    def put(a: wp.array4d(dtype=Any), n: int, qm: int, i: int, k: int, v: Any):
        if tr != 0:
            a[n, qm, k, i] = v
        else:
            a[n, qm, i, k] = v

    def kernel(loc: wp.array4d(dtype=Any), wgt: wp.array3d(dtype=Any), cw: wp.array4d(dtype=Any),
               cr: wp.array4d(dtype=wp.int32), npts: int, h0: int, w0: int, h1: int, w1: int,
               h2: int, w2: int, h3: int, w3: int, s0: int, s1: int, s2: int, s3: int, z: Any):
        n, qm, i = wp.tid()
        hh, ww, start = _level(i // npts, h0, w0, h1, w1, h2, w2, h3, w3, s0, s1, s2, s3)
        x, y, a, x0, y0, fx, fy = _point(loc, wgt, n, qm, i, ww, hh, z)
        r00, r01, r10, r11 = _cell_rows(x0, y0, ww, hh, start)
        k00, k01, k10, k11 = _cell_inside(x0, y0, ww, hh)
        c00, c01, c10, c11 = _corner_factors(fx, fy)
        put(cw, n, qm, i, 0, cw.dtype(c00))
        put(cw, n, qm, i, 1, cw.dtype(c01))
        put(cw, n, qm, i, 2, cw.dtype(c10))
        put(cw, n, qm, i, 3, cw.dtype(c11))
        put(cw, n, qm, i, 4, cw.dtype(a))
        put(cw, n, qm, i, 5, cw.dtype(_nonfinite(x, y)))
        put(cr, n, qm, i, 0, wp.where(k00, r00, -1))
        put(cr, n, qm, i, 1, wp.where(k01, r01, -1))
        put(cr, n, qm, i, 2, wp.where(k10, r10, -1))
        put(cr, n, qm, i, 3, wp.where(k11, r11, -1))

    kernel.__name__ = kernel.__qualname__ = name
    kernel.__doc__ = doc
    return wp.kernel(enable_backward=False)(kernel)


sample_cells = _sample_cells_kernel(0, "sample_cells", _CELLS_DOC)
sample_cells_t = _sample_cells_kernel(1, "sample_cells_t", _CELLS_T_DOC)


@wp.func
def _split_term(value: wp.array4d(dtype=Any), cw: wp.array4d(dtype=Any), cr: wp.array4d(dtype=wp.int32), n: int,
                qm: int, i: int, m: int, d: int, k: int, tr: int, z: Any):
    """Corner ``k``'s term of sample ``i``: its factor times ``value`` there, 0 outside the map
    (the read clamped to row 0, a select after it: a non-finite value there cannot leak in)."""
    r = _at(cr, n, qm, i, k, tr)
    v = type(z)(value[n, wp.max(r, 0), m, d])
    return wp.where(r >= 0, type(z)(_at(cw, n, qm, i, k, tr)) * v, type(z)(0.0))


@wp.func
def _split_sample(value: wp.array4d(dtype=Any), cw: wp.array4d(dtype=Any), cr: wp.array4d(dtype=wp.int32), n: int,
                  qm: int, i: int, m: int, d: int, tr: int, z: Any):
    """Weight times bilinear sample ``i`` of channel ``d`` from what :func:`sample_cells` wrote,
    the sums of :func:`_sample` in its order."""
    sample = type(z)(_at(cw, n, qm, i, 5, tr))
    sample += _split_term(value, cw, cr, n, qm, i, m, d, 0, tr, z)
    sample += _split_term(value, cw, cr, n, qm, i, m, d, 1, tr, z)
    sample += _split_term(value, cw, cr, n, qm, i, m, d, 2, tr, z)
    sample += _split_term(value, cw, cr, n, qm, i, m, d, 3, tr, z)
    return type(z)(_at(cw, n, qm, i, 4, tr)) * sample


_SPLIT_DOC = """The second pass of the ``split`` forward: a thread per ``(n, q, m, d)`` (launch
    ``(N, Q, M, D)``, as :func:`forward`) reads each sample's factors, weight and rows (the same
    addresses in every lane of a warp: one broadcast read each) and its four corners (one
    coalesced row segment each), and adds the sums :func:`forward` adds, in its order."""

_SPLIT4_DOC = """``forward_split`` four samples a step, from ``sample_cells_t``'s buffers
    (``deform_forward = "split4"``, D-60): the four samples' factor and row reads, then their
    sixteen corner reads, are in flight together, where ``forward_split`` waits for two
    dependent L2 round trips (a row, then the corner it names) per sample, 24 for the model's
    12 samples; added in sample order."""


_SPLIT4X2_DOC = """``forward_split4`` with two consecutive channels a thread (launch ``(N, Q, M, ceil(D/2))``;
    ``deform_forward = "split4x2"``, D-63): each sample's factor, weight and row reads (the same
    for both channels) are made once for both, so a thread's index arithmetic and those reads
    serve two channels; a warp spans two heads, one row segment of each per corner read."""

_SPLIT4X4_DOC = """``forward_split4x2`` with ``VCHANS`` = 4 consecutive channels a thread read as one vector
    (``deform_forward = "split4x4"``, D-67; the launcher views ``value`` ``(N, S, M, D)`` as
    ``(N, S, M, D/4)`` vectors, for ``D % 4 == 0``): launch ``(N, Q, M, D/4)``. A sample's factor,
    weight and row reads serve four channels, and a corner's four values are one address and
    constant offsets (Warp reads a vector element by element), where ``forward_split4x2``
    indexes each channel's read."""

#: channels a thread of ``forward_split4x4``: one vector read a corner
VCHANS = wp.constant(4)


@wp.func
def _vec_sample(value: wp.array4d(dtype=Any), cw: wp.array4d(dtype=Any), cr: wp.array4d(dtype=wp.int32), n: int,
                qm: int, i: int, m: int, dv: int, tr: int, z: Any):
    """:func:`_split_sample` for ``VCHANS`` consecutive channels at once (``value`` as vectors of
    them, element ``dv``): each corner is one address and ``VCHANS`` reads; the same sums in the
    same order, channel by channel."""
    zero = type(z)(0.0)
    smp = wp.vector(dtype=type(z), length=VCHANS)
    nf = type(z)(_at(cw, n, qm, i, 5, tr))
    for c in range(VCHANS):
        smp[c] = nf
    for k in range(4):
        r = _at(cr, n, qm, i, k, tr)
        f = type(z)(_at(cw, n, qm, i, k, tr))
        vv = value[n, wp.max(r, 0), m, dv]
        for c in range(VCHANS):
            smp[c] = smp[c] + wp.where(r >= 0, f * type(z)(vv[c]), zero)
    return type(z)(_at(cw, n, qm, i, 4, tr)) * smp


def _forward_split_kernel(unroll: int, transposed: int, chans: int, name: str, doc: str, *, vec: bool = False):
    """The split forward's second pass with ``unroll`` samples a step from ``[n, qm, i, k]`` or
    (``transposed``) ``[n, qm, k, i]`` buffers, ``chans`` consecutive channels a thread (captured
    constants): ``forward_split`` (1, plain, 1), ``forward_split4`` (4, transposed, 1),
    ``forward_split4x2`` (4, transposed, 2) and, with ``vec`` (``value`` as vectors of
    ``VCHANS`` channels, a thread per vector), ``forward_split4x4``: the one code of all four."""
    k_unroll = wp.constant(unroll)
    tr = wp.constant(transposed)
    k_chans = wp.constant(chans)
    per = wp.constant(chans if vec else 1)  # channels an element of ``value``

    def samples(value: wp.array4d(dtype=Any), cw: wp.array4d(dtype=Any), cr: wp.array4d(dtype=wp.int32), n: int,
                qm: int, i: int, m: int, dt: int, dd: int, z: Any):
        # sample i of the thread's channels dt * chans ..; past the head's last channel the
        # scalar form repeats that channel (clamped reads), which the kernel does not store
        v = wp.vector(dtype=type(z), length=k_chans)
        if wp.static(vec):
            v = _vec_sample(value, cw, cr, n, qm, i, m, dt, tr, z)
        else:
            for c in range(k_chans):
                v[c] = _split_sample(value, cw, cr, n, qm, i, m, wp.min(dt * k_chans + c, dd - 1), tr, z)
        return v

    samples.__name__ = samples.__qualname__ = f"{name}_samples"  # a func of its own per kernel
    samples = wp.func(samples)

    def kernel(value: wp.array4d(dtype=Any), cw: wp.array4d(dtype=Any), cr: wp.array4d(dtype=wp.int32),
               out: wp.array3d(dtype=Any), z: Any):
        n, q, m, dt = wp.tid()
        dd = value.shape[3] * per
        qm = q * value.shape[2] + m
        d0 = dt * k_chans
        acc = wp.vector(dtype=type(z), length=k_chans)
        nsamples = cw.shape[2]
        if tr != 0:
            nsamples = cw.shape[3]
        body = nsamples - nsamples % k_unroll
        for i0 in range(0, body, k_unroll):
            s = wp.matrix(dtype=type(z), shape=(k_unroll, k_chans))
            for u in range(k_unroll):  # independent until they are added
                v = samples(value, cw, cr, n, qm, i0 + u, m, dt, dd, z)  # one factor and row read a sample
                for c in range(k_chans):
                    s[u, c] = v[c]
            for u in range(k_unroll):
                for c in range(k_chans):
                    acc[c] += s[u, c]
        for i in range(body, nsamples):
            v = samples(value, cw, cr, n, qm, i, m, dt, dd, z)
            for c in range(k_chans):
                acc[c] += v[c]
        for c in range(k_chans):
            if wp.static(vec):  # whole vectors: every channel is the head's
                out[n, q, m * dd + d0 + c] = out.dtype(acc[c])
            elif d0 + c < dd:
                out[n, q, m * dd + d0 + c] = out.dtype(acc[c])

    kernel.__name__ = kernel.__qualname__ = name
    kernel.__doc__ = doc
    return wp.kernel(enable_backward=False)(kernel)


forward_split = _forward_split_kernel(1, 0, 1, "forward_split", _SPLIT_DOC)
forward_split4 = _forward_split_kernel(4, 1, 1, "forward_split4", _SPLIT4_DOC)
#: channels a thread of ``forward_split4x2``
SPLIT_CHANS = 2
forward_split4x2 = _forward_split_kernel(4, 1, SPLIT_CHANS, "forward_split4x2", _SPLIT4X2_DOC)
forward_split4x4 = _forward_split_kernel(4, 1, VCHANS, "forward_split4x4", _SPLIT4X4_DOC, vec=True)


@wp.kernel(enable_backward=False)
def backward_value(loc: wp.array4d(dtype=Any), wgt: wp.array3d(dtype=Any), grad: wp.array3d(dtype=Any),
                   g_value: wp.array4d(dtype=Any), nl: int, npts: int, h0: int, w0: int, h1: int, w1: int,
                   h2: int, w2: int, h3: int, w3: int, s0: int, s1: int, s2: int, s3: int, z: Any):
    """``g_value``: a thread per ``(n, q, m, d)`` (launch ``(N, Q, M, D)``) adds ``grad * weight *
    bilinear factor`` to each corner inside the map with ``atomic_add`` (coalesced over ``d``; the
    queries that sample one corner overlap in a data-dependent way)."""
    n, q, m, d = wp.tid()
    dd = g_value.shape[3]
    qm = q * g_value.shape[2] + m
    g = type(z)(grad[n, q, m * dd + d])
    for l in range(nl):
        hh, ww, start = _level(l, h0, w0, h1, w1, h2, w2, h3, w3, s0, s1, s2, s3)
        for p in range(npts):
            x, y, a, x0, y0, fx, fy = _point(loc, wgt, n, qm, l * npts + p, ww, hh, z)
            for c in range(4):
                cell, bx, by = _corner(x0, y0, fx, fy, c, ww, hh)
                if cell >= 0:
                    wp.atomic_add(g_value, n, start + cell, m, d, g_value.dtype(g * a * bx * by))


@wp.kernel(enable_backward=False)
def backward_points(value: wp.array4d(dtype=Any), loc: wp.array4d(dtype=Any), wgt: wp.array3d(dtype=Any),
                    grad: wp.array3d(dtype=Any), g_loc: wp.array4d(dtype=Any), g_wgt: wp.array3d(dtype=Any),
                    nl: int, npts: int, h0: int, w0: int, h1: int, w1: int, h2: int, w2: int, h3: int, w3: int,
                    s0: int, s1: int, s2: int, s3: int, z: Any):
    """``g_loc`` and ``g_wgt`` of one sample: a thread per ``(n, query*head, level*point)`` (launch
    ``(N, Q*M, L*P)``) sums the head's ``D`` channels in registers and writes each once (no
    atomics, deterministic). The cell's corners read clamped rows and a select drops those
    outside the map (no branch between the reads). At a non-finite position ``grid_sample``'s
    gradient is NaN for the OTHER coordinate (its weights along the bad one are NaN) and 0 for
    the bad one, and the weight's gradient is NaN (the sample is)."""
    n, qm, i = wp.tid()
    mm = value.shape[2]
    dd = value.shape[3]
    q = qm // mm
    m = qm - q * mm
    hh, ww, start = _level(i // npts, h0, w0, h1, w1, h2, w2, h3, w3, s0, s1, s2, s3)
    x, y, a, x0, y0, fx, fy = _point(loc, wgt, n, qm, i, ww, hh, z)
    one = type(z)(1.0)
    zero = type(z)(0.0)
    r00, r01, r10, r11 = _cell_rows(x0, y0, ww, hh, start)
    k00, k01, k10, k11 = _cell_inside(x0, y0, ww, hh)
    c00, c01, c10, c11 = _corner_factors(fx, fy)
    gw = zero
    gx = zero
    gy = zero
    for d in range(dd):
        g = type(z)(grad[n, q, m * dd + d])
        v00 = type(z)(value[n, r00, m, d])
        v01 = type(z)(value[n, r01, m, d])
        v10 = type(z)(value[n, r10, m, d])
        v11 = type(z)(value[n, r11, m, d])
        sample = _corner_sum(_nonfinite(x, y), k00, k01, k10, k11, c00, c01, c10, c11, v00, v01, v10, v11)
        # d sample / d x and d y (pixels), corner by corner as the forward adds them
        dx = _corner_sum(y - y, k00, k01, k10, k11, -(one - fy), one - fy, -fy, fy, v00, v01, v10, v11)
        dy = _corner_sum(x - x, k00, k01, k10, k11, -(one - fx), -fx, one - fx, fx, v00, v01, v10, v11)
        gw += g * sample
        gx += g * a * dx
        gy += g * a * dy
    g_wgt[n, qm, i] = g_wgt.dtype(gw)
    # x = loc_x * W - 0.5: d x / d loc_x = W
    g_loc[n, qm, i, 0] = g_loc.dtype(gx * type(z)(ww))
    g_loc[n, qm, i, 1] = g_loc.dtype(gy * type(z)(hh))


def _types(io, acc):
    return {"value": wp.array4d(dtype=io), "loc": wp.array4d(dtype=acc), "wgt": wp.array3d(dtype=io),
            "out": wp.array3d(dtype=io), "grad": wp.array3d(dtype=io), "g_value": wp.array4d(dtype=acc),
            "g_loc": wp.array4d(dtype=acc), "g_wgt": wp.array3d(dtype=acc), "z": acc}


def _forward_types(io, acc):
    return {k: v for k, v in _types(io, acc).items() if k not in ("grad", "g_value", "g_loc", "g_wgt")}


_c.overload_all(forward, _forward_types)
_c.overload_all(forward_channels, _forward_types)
for _k in (sample_cells, sample_cells_t):
    _c.overload_all(_k, lambda io, acc: {"loc": wp.array4d(dtype=acc), "wgt": wp.array3d(dtype=io),
                                         "cw": wp.array4d(dtype=acc), "cr": wp.array4d(dtype=wp.int32), "z": acc})
for _k in (forward_split, forward_split4, forward_split4x2):
    _c.overload_all(_k, lambda io, acc: {"value": wp.array4d(dtype=io), "cw": wp.array4d(dtype=acc),
                                         "cr": wp.array4d(dtype=wp.int32), "out": wp.array3d(dtype=io), "z": acc})
_c.overload_all(forward_split4x4, lambda io, acc: {"value": wp.array4d(dtype=wp.types.vector(length=4, dtype=io)),
                                                   "cw": wp.array4d(dtype=acc), "cr": wp.array4d(dtype=wp.int32),
                                                   "out": wp.array3d(dtype=io), "z": acc})
_c.overload_all(backward_value, lambda io, acc: {k: v for k, v in _types(io, acc).items()
                                                 if k in ("loc", "wgt", "grad", "g_value", "z")})
_c.overload_all(backward_points, lambda io, acc: {k: v for k, v in _types(io, acc).items()
                                                  if k not in ("out", "g_value")})
