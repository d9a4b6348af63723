"""Depthwise 7x7 convolution kernels (plain Warp), channels-last: ConvNeXt's ``conv_dw``.

``x`` and ``out`` are ``(N, H, W, C)``; the weight comes transposed, ``wt`` ``(K*K, C)`` (tap
``ky*K + kx`` a row), so the lanes of a warp, which are consecutive channels, read one
contiguous segment of it; ``b`` ``(C,)``. Stride 1, zero padding ``K // 2`` (the output has
the input's size), ``K = KS = 7``: the loops over the taps are unrolled and the taps, the input
columns and the outputs of a thread live in registers (Warp vectors with constant indices).

- ``forward``: a thread per ``(n*H + y, strip, c)`` (launch ``(N*H, ceil(W / XT), C)``) computes
  the ``XT`` outputs ``x0 .. x0+XT-1`` of its row strip: per kernel row it reads the
  ``XT + KS - 1`` input columns the strip needs (clamped positions, a select for the zero
  padding: no branch between the reads, and a non-finite value outside the window cannot
  leak in) and the row's ``KS`` taps, then adds ``XT * KS`` products: 14 input reads and 7 tap
  reads for 56 multiply-adds, against 2 reads per multiply-add one output a thread would
  need. Accumulates in the accumulator dtype, adds the bias last. With ``flip = 1`` it reads
  the taps in reverse order, which is the input gradient (the correlation with the flipped
  kernel), so ``g_x`` is this kernel on ``grad`` (``use_bias = 0``).
- ``backward_weight``: a thread per ``(chunk, ky, c)`` (launch ``(CH, KS, C)``) sums the ``KS``
  taps ``grad * x[shifted]`` of its kernel row over the chunk's ``rows`` image rows, strip by
  strip as the forward reads: per ``XT`` outputs, ``XT`` gradient reads and the ``XIN`` input
  columns of the shifted row for ``XT * KS`` multiply-adds, all in registers. The ``ky = PAD``
  thread also sums ``grad`` (the bias). Each thread writes its partials once; the launcher adds
  the ``CH`` partials (deterministic, no atomics). A thread per tap read the gradient once per
  tap (50 times in all) and the input 49 times: on the H100 of 2026-12-25 it took 0.169 ms at
  ConvNeXt-T stage 1 (N 2, 160x80, C 96), where those reads alone at DRAM speed take about as
  long.
"""

from __future__ import annotations

from typing import Any

import warp as wp

from twins_rt._kernel_loader import warp_module

_c = warp_module("common")

KS = wp.constant(7)  # kernel size: ConvNeXt's depthwise convolution
PAD = wp.constant(3)  # KS // 2
XT = wp.constant(8)  # outputs along x a thread
XIN = wp.constant(14)  # XT + KS - 1 input columns a kernel row


@wp.func
def _row_cols(x: wp.array4d(dtype=Any), n: int, yy: int, x0: int, c: int, z: Any):
    """The ``XIN`` input columns ``x0 - PAD ..`` of row ``yy`` (inside the image) that a strip of
    ``XT`` outputs starting at ``x0`` reads, in the accumulator dtype: clamped positions, a select
    for the zero padding (no branch between the reads; a non-finite value outside the row cannot
    leak in). Clamped as ``max(min(i, size - 1), 0)``, an index the compiler sees is never
    negative, so the wrap of negative indices Warp's array access makes costs nothing."""
    ww = x.shape[2]
    zero = type(z)(0.0)
    cols = wp.vector(z, z, z, z, z, z, z, z, z, z, z, z, z, z)
    for j in range(XIN):
        xx = x0 + j - PAD
        v = type(z)(x[n, yy, wp.max(wp.min(xx, ww - 1), 0), c])
        cols[j] = wp.where(xx >= 0 and xx < ww, v, zero)
    return cols


@wp.func
def _any_row_cols(x: wp.array4d(dtype=Any), n: int, yy: int, x0: int, c: int, z: Any):
    """:func:`_row_cols` of any row: one outside the image reads the nearest row and gives zeros
    (a select, so its values cannot leak in). Apart, so the strips kernel, whose rows are all
    inside, pays no row test per column."""
    hh = x.shape[1]
    cols = _row_cols(x, n, wp.max(wp.min(yy, hh - 1), 0), x0, c, z)
    return wp.where(yy >= 0 and yy < hh, cols, type(cols)())


@wp.kernel(enable_backward=False)
def forward(x: wp.array4d(dtype=Any), wt: wp.array2d(dtype=Any), b: wp.array1d(dtype=Any),
            out: wp.array4d(dtype=Any), use_bias: int, flip: int, z: Any):
    ny, s, c = wp.tid()
    hh = x.shape[1]
    ww = x.shape[2]
    n = ny // hh
    y = ny - n * hh
    x0 = s * XT
    zero = type(z)(0.0)
    acc = wp.vector(z, z, z, z, z, z, z, z)
    # the kernel rows inside the image only (a runtime trip count: this loop is not unrolled,
    # which keeps a thread at about 100 registers instead of 255)
    for ky in range(wp.max(0, PAD - y), wp.min(KS, hh + PAD - y)):
        yy = y + ky - PAD
        cols = _row_cols(x, n, yy, x0, c, z)
        for kx in range(KS):
            tap = ky * KS + kx
            w = type(z)(wt[wp.where(flip != 0, KS * KS - 1 - tap, tap), c])
            for t in range(XT):
                acc[t] += w * cols[t + kx]
    bias = wp.where(use_bias != 0, type(z)(b[c]), zero)
    for t in range(XT):
        if x0 + t < ww:
            out[n, y, x0 + t, c] = out.dtype(acc[t] + bias)


_ROWS_DOC = """``forward``'s work with ``YT`` output rows a thread: a thread per ``(n*ceil(H/YT) + yb,
strip, c)`` (launch ``(N*ceil(H/YT), ceil(W/XT), C)``) computes the ``YT x XT`` outputs of rows
``yb*YT ..`` and columns ``strip*XT ..``. Its ``KS*KS`` taps are read once into registers; each
of the ``YT + KS - 1`` input rows the block needs is read once (``XIN`` columns) and feeds every
output row it reaches, all loops unrolled (constant tap indices: registers). Per ``YT = 4``
block: 49 tap reads and 10 x 14 input reads for 1568 multiply-adds, where ``forward`` makes 4 x
7 x 21 reads for the same work, and one thread's index arithmetic and stores serve 32 outputs,
not 8. Same padding, accumulation order (kernel rows, then columns), bias and ``flip`` as
``forward``."""


def _forward_rows_kernel(rows: int, name: str):
    """``forward`` with ``rows`` output rows a thread (a captured constant): one code for every
    row count."""
    yt = wp.constant(rows)
    yin = wp.constant(rows + KS - 1)  # input rows a block

    def kernel(x: wp.array4d(dtype=Any), wt: wp.array2d(dtype=Any), b: wp.array1d(dtype=Any),
               out: wp.array4d(dtype=Any), use_bias: int, flip: int, z: Any):
        nb, s, c = wp.tid()
        hh = x.shape[1]
        ww = x.shape[2]
        blocks = (hh + yt - 1) // yt
        n = nb // blocks
        y0 = (nb - n * blocks) * yt
        x0 = s * XT
        zero = type(z)(0.0)
        taps = wp.matrix(dtype=type(z), shape=(KS, KS))
        for ky in range(KS):
            for kx in range(KS):
                tap = ky * KS + kx
                taps[ky, kx] = type(z)(wt[wp.where(flip != 0, KS * KS - 1 - tap, tap), c])
        acc = wp.matrix(dtype=type(z), shape=(yt, XT))
        for r in range(yin):
            cols = _any_row_cols(x, n, y0 + r - PAD, x0, c, z)
            for t in range(yt):
                ky = r - t  # a constant once unrolled: the branch folds away
                if ky >= 0 and ky < KS:
                    for kx in range(KS):
                        for u in range(XT):
                            acc[t, u] += taps[ky, kx] * cols[u + kx]
        bias = wp.where(use_bias != 0, type(z)(b[c]), zero)
        for t in range(yt):
            if y0 + t < hh:
                for u in range(XT):
                    if x0 + u < ww:
                        out[n, y0 + t, x0 + u, c] = out.dtype(acc[t, u] + bias)

    kernel.__name__ = kernel.__qualname__ = name
    kernel.__doc__ = _ROWS_DOC.replace("``YT``", f"``YT = {rows}``", 1)
    return wp.kernel(enable_backward=False)(kernel)


#: the row counts the ``rows`` choice takes, largest first (the launcher takes the first whose
#: launch fills the card): ``forward_rows4`` only, the one timed faster than ``forward``;
#: ``forward_rows2`` is the ``rows2`` choice's
ROWS = (4,)
forward_rows4 = _forward_rows_kernel(4, "forward_rows4")
forward_rows2 = _forward_rows_kernel(2, "forward_rows2")


@wp.kernel(enable_backward=False)
def backward_weight(x: wp.array4d(dtype=Any), grad: wp.array4d(dtype=Any), part: wp.array3d(dtype=Any),
                    rows: int, z: Any):
    """``part[chunk, ky*KS + kx, c]``: ``sum grad[n, y, x, c] * x[n, y + ky - PAD, x + kx - PAD, c]``
    over the chunk's rows ``chunk*rows ..`` (zero padding), and from the ``ky = PAD`` thread
    (whose input row is every output row) ``part[chunk, KS*KS, c] = sum grad``."""
    chunk, ky, c = wp.tid()
    hh = x.shape[1]
    ww = x.shape[2]
    zero = type(z)(0.0)
    acc = wp.vector(z, z, z, z, z, z, z)
    sb = zero
    r0 = chunk * rows
    r1 = wp.min(r0 + rows, x.shape[0] * hh)
    for r in range(r0, r1):
        n = r // hh
        y = r - n * hh
        yy = y + ky - PAD
        if yy >= 0 and yy < hh:  # the same for every lane of a warp (they differ in c only)
            for s in range((ww + XT - 1) // XT):
                x0 = s * XT
                cols = _row_cols(x, n, yy, x0, c, z)
                for t in range(XT):
                    xo = x0 + t
                    # past the row's end a branch, not a zero gradient: 0 * a non-finite input
                    # column would be NaN (uniform across the warp, and only in the last strip)
                    if xo < ww:
                        g = type(z)(grad[n, y, xo, c])
                        sb += g
                        for kx in range(KS):
                            acc[kx] += g * cols[t + kx]
    for kx in range(KS):
        part[chunk, ky * KS + kx, c] = part.dtype(acc[kx])
    if ky == PAD:
        part[chunk, KS * KS, c] = part.dtype(sb)


def _types(io, acc):
    return {"x": wp.array4d(dtype=io), "wt": wp.array2d(dtype=io), "b": wp.array1d(dtype=io),
            "out": wp.array4d(dtype=io), "grad": wp.array4d(dtype=io), "part": wp.array3d(dtype=acc), "z": acc}


for _k in (forward, forward_rows4, forward_rows2):
    _c.overload_all(_k, lambda io, acc: {k: v for k, v in _types(io, acc).items() if k not in ("grad", "part")})
_c.overload_all(backward_weight, lambda io, acc: {k: v for k, v in _types(io, acc).items()
                                                  if k in ("x", "grad", "part", "z")})
