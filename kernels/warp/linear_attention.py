"""Linear attention kernels (plain Warp), ``phi = elu + 1``.

Shapes are 3-D ``(B, rows, cols)``. The state is kept as ``SZ = [S | z]`` ``(B, D, E+1)``
(accumulator dtype): with ``Vext = [V | 1]`` one GEMM gives ``S = phi(K)^T V`` and
``z = phi(K)^T 1`` together. Tiles: ``T x T`` outputs, ``TILE_K`` reduction steps.

- ``state``: ``part[b, p] = phi(A_chunk)^T B_chunk`` over row chunk ``p`` (split-K so a
  few output tiles still fill the GPU); the launcher sums the ``P`` partials.
  Grid ``(B*P, ceil(D/T), ceil(E1/T))``. Padded rows give ``phi(0) * 0 = 0``.
- ``attend``: ``out = (phi(Q) @ S) / (phi(Q) @ z + eps)``, grid ``(B, ceil(N/T), ceil(E/T))``.
- ``state_simt`` and ``attend_simt`` (``attention_forward = "simt"``, opt-in, D-61): the same
  two passes register-blocked without tiles or shared memory (``RI x RJ`` and ``RT x RJ``
  outputs a thread), ``V`` extended by its ones column in the kernel.
- ``gemm_simt`` (``attention_backward = "simt"``, opt-in, D-61): the backward's three GEMMs
  register-blocked (``RT x RJ`` outputs a thread), ``phi`` / ones column / ``phi'`` by flags.
- ``state_vec`` and ``attend_vec`` (``attention_forward = "vec"``, opt-in, D-68; ``D`` and ``E``
  multiples of ``VW``): ``K``, ``V``, ``Q`` and ``S`` viewed as vectors of ``VW`` (one index
  computation for ``VW`` values), ``VW x VW`` sums a thread of the state (``z``'s ``VW`` beside
  them, no ones column), ``RV x VW`` outputs a thread of the attend pass; ``S`` and ``z`` in
  one flat buffer ``[S (D*E) | z (D)]`` per partial.
- ``state_vec_w``, ``rowstats_vec``, ``grad_rows_vec`` and ``rows_phi_vec``
  (``attention_backward = "vec"``, opt-in, D-69): the backward's passes in the same layout,
  ``attend_vec`` and they from one row-kernel factory.
- ``rowstats`` (thread per row; ``rowstats4``, the simt backward's, four reads a step):
  ``den_n``, ``c_n = g_n . out_n / den_n``, writes
  ``Gext = [g / den | -c]`` ``(B, N, E+1)``.
- ``gemm_nt_dphi``: ``out = (X @ Y^T) * phi'(Z)`` (``gq`` from ``Gext, SZ, q``; ``gk`` from
  ``Vext, gSZ, k``; ``Gext`` in the accumulator dtype). ``gemm_phi_nn``: ``out = phi(A) @ Y[:, :E]`` (``gv = phi(K) @ gS``).
"""

from __future__ import annotations

from typing import Any

import warp as wp

from twins_rt._kernel_loader import warp_module

_c = warp_module("common")

T = wp.constant(64)
TILE_K = wp.constant(32)


@wp.kernel(enable_backward=False)
def state(a: wp.array3d(dtype=Any), b: wp.array3d(dtype=Any), part: wp.array4d(dtype=Any),
          steps: int, scale: Any):
    bp, i, j = wp.tid()
    nparts = part.shape[1]
    bb = bp // nparts
    p = bp - bb * nparts
    acc = wp.tile_zeros(shape=(T, T), dtype=type(scale))
    for s in range(steps):
        m0 = (p * steps + s) * TILE_K
        at = wp.tile_map(_c.phi, wp.tile_astype(wp.tile_load(a[bb], shape=(TILE_K, T), offset=(m0, i * T)), type(scale)))
        bt = wp.tile_astype(wp.tile_load(b[bb], shape=(TILE_K, T), offset=(m0, j * T)), type(scale))
        wp.tile_matmul(wp.tile_transpose(at), bt, acc)
    wp.tile_store(part[bb, p], acc, offset=(i * T, j * T))


@wp.kernel(enable_backward=False)
def attend(q: wp.array3d(dtype=Any), sz: wp.array3d(dtype=Any), out: wp.array3d(dtype=Any), eps: Any):
    b, i, j = wp.tid()
    e = out.shape[2]
    num = wp.tile_zeros(shape=(T, T), dtype=type(eps))
    den = wp.tile_ones(shape=(T, 1), dtype=type(eps)) * eps
    steps = (q.shape[2] + TILE_K - 1) // TILE_K
    for s in range(steps):
        qt = wp.tile_map(_c.phi, wp.tile_astype(wp.tile_load(q[b], shape=(T, TILE_K), offset=(i * T, s * TILE_K)), type(eps)))
        st = wp.tile_load(sz[b], shape=(TILE_K, T), offset=(s * TILE_K, j * T))
        zt = wp.tile_load(sz[b], shape=(TILE_K, 1), offset=(s * TILE_K, e))
        wp.tile_matmul(qt, st, num)
        wp.tile_matmul(qt, zt, den)
    r = wp.tile_map(wp.div, num, wp.tile_broadcast(den, shape=(T, T)))
    wp.tile_store(out[b], wp.tile_astype(r, out.dtype), offset=(i * T, j * T))


def _rowstats_kernel(unroll: int, name: str, doc: str):
    """``rowstats`` with its two loops ``unroll`` steps a time (a captured constant): the step's
    reads first, in flight together, then the same sums in the same order."""
    ku = wp.constant(unroll)

    def kernel(q: wp.array3d(dtype=Any), sz: wp.array3d(dtype=Any), out: wp.array3d(dtype=Any),
               g: wp.array3d(dtype=Any), gext: wp.array3d(dtype=Any), eps: Any):
        b, n = wp.tid()
        e = out.shape[2]
        dd = q.shape[2]
        den = eps
        body = dd - dd % ku
        for d0 in range(0, body, ku):
            qv = wp.vector(dtype=type(eps), length=ku)
            zv = wp.vector(dtype=type(eps), length=ku)
            for u in range(ku):
                qv[u] = type(eps)(q[b, n, d0 + u])
                zv[u] = sz[b, d0 + u, e]
            for u in range(ku):
                den += _c.phi(qv[u]) * zv[u]
        for d in range(body, dd):
            den += _c.phi(type(eps)(q[b, n, d])) * sz[b, d, e]
        c = type(eps)(0.0)
        body = e - e % ku
        for k0 in range(0, body, ku):
            gv = wp.vector(dtype=type(eps), length=ku)
            ov = wp.vector(dtype=type(eps), length=ku)
            for u in range(ku):
                gv[u] = type(eps)(g[b, n, k0 + u])
                ov[u] = type(eps)(out[b, n, k0 + u])
            for u in range(ku):
                c += gv[u] * ov[u]
                gext[b, n, k0 + u] = gext.dtype(gv[u] / den)
        for k in range(body, e):
            gw = type(eps)(g[b, n, k])
            c += gw * type(eps)(out[b, n, k])
            gext[b, n, k] = gext.dtype(gw / den)
        gext[b, n, e] = gext.dtype(-c / den)

    kernel.__name__ = kernel.__qualname__ = name
    kernel.__doc__ = doc
    return wp.kernel(enable_backward=False)(kernel)


rowstats = _rowstats_kernel(1, "rowstats", """``Gext = [g / den | -c]`` of one row (a thread per row).""")
rowstats4 = _rowstats_kernel(4, "rowstats4", """``rowstats`` four reads a step (the simt backward, D-61): a
    thread per row makes 12,800 threads at the model's size, too few to hide one read's latency
    at a time.""")


@wp.kernel(enable_backward=False)
def gemm_nt_dphi(x: wp.array3d(dtype=Any), y: wp.array3d(dtype=Any), z: wp.array3d(dtype=Any),
                 out: wp.array3d(dtype=Any), scale: Any):
    b, i, j = wp.tid()
    acc = wp.tile_zeros(shape=(T, T), dtype=type(scale))
    steps = (x.shape[2] + TILE_K - 1) // TILE_K
    for s in range(steps):
        xt = wp.tile_astype(wp.tile_load(x[b], shape=(T, TILE_K), offset=(i * T, s * TILE_K)), type(scale))
        yt = wp.tile_load(y[b], shape=(T, TILE_K), offset=(j * T, s * TILE_K))
        wp.tile_matmul(xt, wp.tile_transpose(yt), acc)
    dz = wp.tile_map(_c.dphi, wp.tile_astype(wp.tile_load(z[b], shape=(T, T), offset=(i * T, j * T)), type(scale)))
    wp.tile_store(out[b], wp.tile_astype(wp.tile_map(wp.mul, acc, dz), out.dtype), offset=(i * T, j * T))


@wp.kernel(enable_backward=False)
def gemm_phi_nn(a: wp.array3d(dtype=Any), y: wp.array3d(dtype=Any), out: wp.array3d(dtype=Any), scale: Any):
    b, i, j = wp.tid()
    acc = wp.tile_zeros(shape=(T, T), dtype=type(scale))
    steps = (a.shape[2] + TILE_K - 1) // TILE_K
    for s in range(steps):
        at = wp.tile_map(_c.phi, wp.tile_astype(wp.tile_load(a[b], shape=(T, TILE_K), offset=(i * T, s * TILE_K)), type(scale)))
        yt = wp.tile_load(y[b], shape=(TILE_K, T), offset=(s * TILE_K, j * T))
        wp.tile_matmul(at, yt, acc)
    wp.tile_store(out[b], wp.tile_astype(acc, out.dtype), offset=(i * T, j * T))


RI = wp.constant(4)  # rows of SZ (the D of phi(K)) a thread of state_simt sums
RJ = wp.constant(8)  # columns a thread of the simt kernels holds
RT = wp.constant(4)  # rows a thread of attend_simt and gemm_simt computes


@wp.func
def _along_row(a: wp.array3d(dtype=Any), b: int, row: int, c0: int, cc: int, phi: int, scale: Any):
    """``a[b, row, c0 ..]``: the ``RJ`` values of columns ``c0 .. c0 + RJ - 1`` below ``cc``, through
    ``phi`` with ``phi``; the column at ``a``'s width (when ``cc`` reaches past it) is 1, the ones
    column of ``[V | 1]``; the rest 0. Reads are clamped into ``a`` and selected (a non-finite
    value outside cannot leak in)."""
    width = a.shape[2]
    zero = type(scale)(0.0)
    one = type(scale)(1.0)
    v = wp.vector(dtype=type(scale), length=RJ)
    for c in range(RJ):
        j = c0 + c
        x = type(scale)(a[b, row, wp.min(j, width - 1)])
        if phi != 0:
            x = _c.phi(x)
        v[c] = wp.where(j < cc and j < width, x, wp.where(j == width and j < cc, one, zero))
    return v


@wp.func
def _down_col(a: wp.array3d(dtype=Any), b: int, r0: int, rr: int, k: int, phi: int, ones: int, scale: Any):
    """``a[b, r0 .., k]``: the ``RT`` values of rows ``r0 .. r0 + RT - 1`` below ``rr`` in column
    ``k``, through ``phi`` with ``phi``; with ``ones``, column ``k`` = ``a``'s width is ones; the
    rest 0 (reads clamped and selected)."""
    width = a.shape[2]
    zero = type(scale)(0.0)
    one = type(scale)(1.0)
    v = wp.vector(dtype=type(scale), length=RT)
    for r in range(RT):
        x = type(scale)(a[b, wp.min(r0 + r, rr - 1), wp.min(k, width - 1)])
        if phi != 0:
            x = _c.phi(x)
        x = wp.where(k < width, x, wp.where(ones != 0 and k == width, one, zero))
        v[r] = wp.where(r0 + r < rr, x, zero)
    return v


@wp.kernel(enable_backward=False)
def state_simt(a: wp.array3d(dtype=Any), v: wp.array3d(dtype=Any), part: wp.array4d(dtype=Any), steps: int,
               scale: Any):
    """``part[b, p] = phi(A_chunk)^T [V_chunk | 1]`` over rows ``p*steps ..`` (SIMT,
    ``attention_forward = "simt"``, D-61): a thread per ``(b*P + p, RI rows of D, RJ columns of
    E+1)`` (launch ``(B*P, ceil(D/RI), ceil((E+1)/RJ))``) holds its ``RI x RJ`` sums in registers
    and reads, per row of the chunk, ``RI`` values of ``A`` and ``RJ`` of ``V`` (a warp's lanes
    are consecutive column groups: one segment of ``V``'s row, ``A`` broadcast). Where ``part`` has
    ``E + 1`` columns the last is ``z``'s (``V`` extended by ones in the kernel, no concatenated
    copy); with ``V``'s ``E`` it is ``phi(A)^T V`` (the backward's ``phi(Q)^T Gext``)."""
    bp, ib, jb = wp.tid()
    nparts = part.shape[1]
    bb = bp // nparts
    p = bp - bb * nparts
    d = a.shape[2]
    i0 = ib * RI
    j0 = jb * RJ
    zero = type(scale)(0.0)
    acc = wp.matrix(dtype=type(scale), shape=(RI, RJ))
    m0 = p * steps
    for t in range(m0, wp.min(m0 + steps, a.shape[1])):
        ka = wp.vector(dtype=type(scale), length=RI)
        for r in range(RI):
            x = type(scale)(a[bb, t, wp.min(i0 + r, d - 1)])
            ka[r] = wp.where(i0 + r < d, _c.phi(x), zero)
        acc += wp.outer(ka, _along_row(v, bb, t, j0, part.shape[3], 0, scale))
    for r in range(RI):
        for c in range(RJ):
            if i0 + r < d and j0 + c < part.shape[3]:
                part[bb, p, i0 + r, j0 + c] = part.dtype(acc[r, c])


@wp.kernel(enable_backward=False)
def attend_simt(q: wp.array3d(dtype=Any), sz: wp.array3d(dtype=Any), out: wp.array3d(dtype=Any), eps: Any):
    """``out = (phi(Q) @ S) / (phi(Q) @ z + eps)`` (``attention_forward = "simt"``, D-61): a thread
    per ``(b, RT rows, RJ columns)`` (launch ``(B, ceil(N/RT), ceil(E/RJ))``) holds ``RT x RJ``
    numerators and ``RT`` denominators in registers; per ``d`` it reads ``RT`` values of ``Q``
    (broadcast in a warp), ``RJ`` of ``S`` (one segment over the lanes) and one of ``z``."""
    b, tb, jb = wp.tid()
    n = q.shape[1]
    e = out.shape[2]
    t0 = tb * RT
    j0 = jb * RJ
    num = wp.matrix(dtype=type(eps), shape=(RT, RJ))
    den = wp.vector(dtype=type(eps), length=RT)
    for r in range(RT):
        den[r] = eps
    for i in range(q.shape[2]):
        qa = _down_col(q, b, t0, n, i, 1, 0, eps)
        den += qa * sz[b, i, e]
        num += wp.outer(qa, _along_row(sz, b, i, j0, e, 0, eps))
    for r in range(RT):
        for c in range(RJ):
            if t0 + r < n and j0 + c < e:
                out[b, t0 + r, j0 + c] = out.dtype(num[r, c] / den[r])


@wp.kernel(enable_backward=False)
def gemm_simt(a: wp.array3d(dtype=Any), bm: wp.array3d(dtype=Any), z: wp.array3d(dtype=Any),
              out: wp.array3d(dtype=Any), phi_a: int, ones_a: int, dphi_z: int, scale: Any):
    """``out[b, r, c] = sum_k A'[b, r, k] Bm[b, k, c]``, times ``phi'(Z[b, r, c])`` with ``dphi_z``,
    over ``k < Bm.shape[1]``; ``A'`` is ``A``, or ``phi(A)`` with ``phi_a``, extended by a column of
    ones with ``ones_a`` (``attention_backward = "simt"``, D-61: ``gq``, ``gk``, ``gv``). A thread per
    ``(b, RT rows, RJ columns)`` (launch ``(B, ceil(R/RT), ceil(C/RJ))``) holds ``RT x RJ`` sums;
    per ``k`` it reads ``RT`` values of ``A`` (broadcast) and ``RJ`` of ``Bm``'s row (one segment
    over the lanes)."""
    b, rb, cb = wp.tid()
    rr = out.shape[1]
    cc = out.shape[2]
    r0 = rb * RT
    c0 = cb * RJ
    acc = wp.matrix(dtype=type(scale), shape=(RT, RJ))
    for k in range(bm.shape[1]):
        acc += wp.outer(_down_col(a, b, r0, rr, k, phi_a, ones_a, scale), _along_row(bm, b, k, c0, cc, 0, scale))
    for r in range(RT):
        for c in range(RJ):
            if r0 + r < rr and c0 + c < cc:
                val = acc[r, c]
                if dphi_z != 0:
                    val = val * _c.dphi(type(scale)(z[b, r0 + r, c0 + c]))
                out[b, r0 + r, c0 + c] = out.dtype(val)


VW = wp.constant(8)  # vector width of the vec kernels: D and E are read in vectors of VW
RV = wp.constant(4)  # rows a thread of the vec row kernels (attend_vec, grad_rows_vec, rows_phi_vec) computes


def _state_vec_kernel(weighted: bool, name: str, doc: str):
    """The vec state pass; ``weighted``: ``z``'s sums are of ``phi(A) * w`` (one value of ``w`` a
    row), else of ``phi(A)`` (a captured constant)."""

    def kernel(a: wp.array3d(dtype=Any), v: wp.array3d(dtype=Any), w: wp.array2d(dtype=Any),
               part: wp.array3d(dtype=Any), steps: int, scale: Any):
        bp, ib, jb = wp.tid()
        nparts = part.shape[1]
        bb = bp // nparts
        p = bp - bb * nparts
        e = v.shape[2] * VW
        d = a.shape[2] * VW
        acc = wp.matrix(dtype=type(scale), shape=(VW, VW))
        zs = wp.vector(dtype=type(scale), length=VW)
        m0 = p * steps
        for t in range(m0, wp.min(m0 + steps, a.shape[1])):
            kv = a[bb, t, ib]
            vv = v[bb, t, jb]
            ka = wp.vector(dtype=type(scale), length=VW)
            vb = wp.vector(dtype=type(scale), length=VW)
            for r in range(VW):
                ka[r] = _c.phi_sel(type(scale)(kv[r]))
                vb[r] = type(scale)(vv[r])
            acc += wp.outer(ka, vb)
            if wp.static(weighted):
                zs += ka * w[bb, t]
            else:
                zs += ka
        base = ib * VW * e + jb * VW
        for r in range(VW):
            for c in range(VW):
                part[bb, p, base + r * e + c] = acc[r, c]
        if jb == 0:
            for r in range(VW):
                part[bb, p, d * e + ib * VW + r] = zs[r]

    kernel.__name__ = kernel.__qualname__ = name
    kernel.__doc__ = doc
    return wp.kernel(enable_backward=False)(kernel)


state_vec = _state_vec_kernel(False, "state_vec", """``part[b, p] = [phi(A_chunk)^T V_chunk | phi(A_chunk)^T 1]``
    flat (``D*E`` then ``D``) over rows ``p*steps ..`` (``attention_forward = "vec"``, D-68; ``w``
    unread). ``a`` ``(B, M, D/VW)`` and ``v`` ``(B, M, E/VW)`` hold vectors of ``VW``; a thread per
    ``(b*P + p, VW rows of D, VW columns of E)`` (launch ``(B*P, D/VW, E/VW)``) keeps its ``VW x VW``
    sums and ``VW`` sums of ``phi(A)`` in registers and reads one vector of each operand a row:
    ``VW * VW`` multiply-adds for two index computations (``state_simt``: 32 for 12, each clamped
    and selected). The thread of column block 0 writes ``z``.""")
state_vec_w = _state_vec_kernel(True, "state_vec_w", """``state_vec`` with ``z``'s part ``phi(A_chunk)^T w_chunk``
    (``attention_backward = "vec"``, D-69: ``[gS | gz] = phi(Q)^T [g / den | -c]``, ``w`` ``(B, M)``
    the ``-c`` column).""")


def _rows_vec_kernel(phi_a: bool, trans: bool, epilogue: str, name: str, doc: str):
    """A vec row kernel: ``out[b, n, j] = epilogue(sum_i f(A[b, n, i]) M[b, i, j])`` with ``f`` =
    ``phi`` (``phi_a``) or the identity, ``M`` read as ``m[b, i, j]`` or, with ``trans``, as
    ``m[b, j, i]`` (its 8x8 blocks transposed as they are read); ``epilogue``: ``"attend"``
    (divided by ``f(A[b, n]) . zz[b] + eps``), ``"grad"`` (plus ``w[b, n] * zz[b, j]``, ``w`` = 1
    where ``has_w`` is 0, times ``phi'(x[b, n, j])``) or ``"plain"``. ``a`` ``(B, N, I/VW)`` and
    ``m`` hold vectors of ``VW``; a thread per ``(b, RV rows, VW columns)`` (launch ``(B,
    ceil(N/RV), J/VW)``) keeps ``RV x VW`` sums in registers and reads per block of ``VW`` of ``I``
    one ``VW x VW`` block of ``M`` (``VW`` vectors) and one vector of each of its rows of ``A``:
    ``RV * VW * VW`` multiply-adds. Rows past ``N`` read row ``N - 1`` and store nothing."""
    attend = epilogue == "attend"
    grad = epilogue == "grad"
    if epilogue not in ("attend", "grad", "plain"):
        raise ValueError(f"epilogue must be 'attend', 'grad' or 'plain', got {epilogue!r}")

    def kernel(a: wp.array3d(dtype=Any), m: wp.array3d(dtype=Any), zz: wp.array2d(dtype=Any),
               w: wp.array2d(dtype=Any), has_w: int, x: wp.array3d(dtype=Any), out: wp.array3d(dtype=Any),
               eps: Any):
        b, tb, jb = wp.tid()
        n = a.shape[1]
        t0 = tb * RV
        num = wp.matrix(dtype=type(eps), shape=(RV, VW))
        den = wp.vector(dtype=type(eps), length=RV)
        for r in range(RV):
            den[r] = eps
        for dc in range(a.shape[2]):
            sm = wp.matrix(dtype=type(eps), shape=(VW, VW))
            zc = wp.vector(dtype=type(eps), length=VW)
            for u in range(VW):
                if wp.static(trans):
                    sv = m[b, jb * VW + u, dc]
                    for c in range(VW):
                        sm[c, u] = type(eps)(sv[c])
                else:
                    sv = m[b, dc * VW + u, jb]
                    for c in range(VW):
                        sm[u, c] = type(eps)(sv[c])
                if wp.static(attend):
                    zc[u] = zz[b, dc * VW + u]
            for r in range(RV):
                qv = a[b, wp.min(t0 + r, n - 1), dc]
                for u in range(VW):
                    xv = type(eps)(qv[u])
                    if wp.static(phi_a):
                        xv = _c.phi_sel(xv)
                    if wp.static(attend):
                        den[r] += xv * zc[u]
                    for c in range(VW):
                        num[r, c] += xv * sm[u, c]
        for r in range(RV):
            row = t0 + r
            if row < n:
                if wp.static(attend):
                    # one division a row (each is a checked slow path on sm_90); a denominator
                    # below 1 / max (a subnormal eps) divides, as the reference does (0, not 0 * inf)
                    inv = type(eps)(1.0) / den[r]
                    if wp.isinf(inv):
                        for c in range(VW):
                            out[b, row, jb * VW + c] = out.dtype(num[r, c] / den[r])
                    else:
                        for c in range(VW):
                            out[b, row, jb * VW + c] = out.dtype(num[r, c] * inv)
                elif wp.static(grad):
                    wr = type(eps)(1.0)
                    if has_w != 0:
                        wr = w[b, row]
                    for c in range(VW):
                        j = jb * VW + c
                        g = (num[r, c] + wr * zz[b, j]) * _c.dphi(type(eps)(x[b, row, j]))
                        out[b, row, j] = out.dtype(g)
                else:
                    for c in range(VW):
                        out[b, row, jb * VW + c] = out.dtype(num[r, c])

    kernel.__name__ = kernel.__qualname__ = name
    kernel.__doc__ = doc
    return wp.kernel(enable_backward=False)(kernel)


@wp.kernel(enable_backward=False)
def rowstats_vec(q: wp.array3d(dtype=Any), z: wp.array2d(dtype=Any), out: wp.array3d(dtype=Any),
                 g: wp.array3d(dtype=Any), gs: wp.array3d(dtype=Any), cneg: wp.array2d(dtype=Any), eps: Any):
    """``rowstats`` of the vec backward (D-69), a thread per row: ``den = phi(q_n) . z + eps``,
    ``c = g_n . out_n / den``; writes ``gs = g / den`` ``(B, N, E)`` and ``cneg = -c`` ``(B, N)``
    (both in the accumulator dtype), ``q``, ``out`` and ``g`` read as vectors of ``VW``."""
    b, n = wp.tid()
    den = eps
    for dc in range(q.shape[2]):
        qv = q[b, n, dc]
        for u in range(VW):
            den += _c.phi_sel(type(eps)(qv[u])) * z[b, dc * VW + u]
    inv = type(eps)(1.0) / den
    exact = wp.isinf(inv)  # a denominator below 1 / max divides (attend_vec's rule)
    c = type(eps)(0.0)
    for jc in range(g.shape[2]):
        gv = g[b, n, jc]
        ov = out[b, n, jc]
        for u in range(VW):
            gg = type(eps)(gv[u])
            c += gg * type(eps)(ov[u])
            gs[b, n, jc * VW + u] = wp.where(exact, gg / den, gg * inv)
    cneg[b, n] = wp.where(exact, -c / den, -c * inv)


attend_vec = _rows_vec_kernel(True, False, "attend", "attend_vec", """``out = (phi(Q) @ S) / (phi(Q) @ z + eps)``
    (``attention_forward = "vec"``, D-68): ``a`` = ``Q``, ``m`` = ``S`` ``(B, D, E/VW)``, ``zz`` = ``z``
    ``(B, D)``; ``w``, ``has_w`` and ``x`` unread.""")
grad_rows_vec = _rows_vec_kernel(False, True, "grad", "grad_rows_vec", """``out = (A @ M^T + w zz^T) * phi'(X)``
    (``attention_backward = "vec"``, D-69): ``gq`` from ``A`` = ``g / den`` ``(B, N, E)``, ``M`` = ``S``
    ``(B, D, E)``, ``w`` = ``-c``, ``zz`` = ``z``, ``X`` = ``Q``; ``gk`` from ``A`` = ``V``, ``M`` =
    ``gS``, no ``w`` (ones), ``zz`` = ``gz``, ``X`` = ``K``.""")
rows_phi_vec = _rows_vec_kernel(True, False, "plain", "rows_phi_vec", """``out = phi(A) @ M`` (``attention_backward
    = "vec"``, D-69: ``gv = phi(K) @ gS``); ``zz``, ``w``, ``has_w`` and ``x`` unread.""")

def _a3(t):
    return wp.array3d(dtype=t)


def _va3(t):
    return wp.array3d(dtype=wp.types.vector(length=VW, dtype=t))


_c.overload_all(state, lambda io, acc: {"a": _a3(io), "b": _a3(io), "part": wp.array4d(dtype=acc), "scale": acc})
_c.overload_all(attend, lambda io, acc: {"q": _a3(io), "sz": _a3(acc), "out": _a3(io), "eps": acc})
# ``Gext = [g / den | -c]`` is kept in the accumulator dtype: at N = 12800 rows ``g / den`` is about
# 1e-6, in float16's subnormal range (below 6.1e-5), where float16 keeps 1-2 significant bits.
for _k in (rowstats, rowstats4):
    _c.overload_all(_k, lambda io, acc: {"q": _a3(io), "sz": _a3(acc), "out": _a3(io), "g": _a3(io),
                                         "gext": _a3(acc), "eps": acc})
_c.overload_all(gemm_nt_dphi, lambda io, acc: {"x": _a3(io), "y": _a3(acc), "z": _a3(io), "out": _a3(io), "scale": acc})
_c.overload_all(state_simt, lambda io, acc: {"a": _a3(io), "v": _a3(io), "part": wp.array4d(dtype=acc), "scale": acc})
_c.overload_all(gemm_simt, lambda io, acc: {"a": _a3(io), "bm": _a3(acc), "z": _a3(io), "out": _a3(io), "scale": acc})
for _io, _acc in _c.DTYPE_PAIRS:
    if _io != _acc:  # the float32 Gext of a float16 call: gq = (Gext @ SZ^T) * phi'(q), gSZ = phi(q)^T Gext
        wp.overload(gemm_nt_dphi, {"x": _a3(_acc), "y": _a3(_acc), "z": _a3(_io), "out": _a3(_io), "scale": _acc})
        wp.overload(state, {"a": _a3(_io), "b": _a3(_acc), "part": wp.array4d(dtype=_acc), "scale": _acc})
        wp.overload(gemm_simt, {"a": _a3(_acc), "bm": _a3(_acc), "z": _a3(_io), "out": _a3(_io), "scale": _acc})
        wp.overload(state_simt, {"a": _a3(_io), "v": _a3(_acc), "part": wp.array4d(dtype=_acc), "scale": _acc})
_c.overload_all(attend_simt, lambda io, acc: {"q": _a3(io), "sz": _a3(acc), "out": _a3(io), "eps": acc})
_c.overload_all(gemm_phi_nn, lambda io, acc: {"a": _a3(io), "y": _a3(acc), "out": _a3(io), "scale": acc})
for _io, _acc in _c.DTYPE_PAIRS:
    # the vec kernels' operands: io dtype, or the accumulator's where a float32 g / den or S comes in
    for _k, _av in dict.fromkeys(((state_vec, _io), (state_vec_w, _io), (state_vec_w, _acc))):
        wp.overload(_k, {"a": _va3(_io), "v": _va3(_av), "w": wp.array2d(dtype=_acc), "part": _a3(_acc),
                         "scale": _acc})
    for _k, _an in dict.fromkeys(((attend_vec, _io), (rows_phi_vec, _io), (grad_rows_vec, _io), (grad_rows_vec, _acc))):
        wp.overload(_k, {"a": _va3(_an), "m": _va3(_acc), "zz": wp.array2d(dtype=_acc), "w": wp.array2d(dtype=_acc),
                         "has_w": int, "x": _a3(_io), "out": _a3(_io), "eps": _acc})
_c.overload_all(rowstats_vec, lambda io, acc: {"q": _va3(io), "z": wp.array2d(dtype=acc), "out": _va3(io), "g": _va3(io),
                                               "gs": _a3(acc), "cneg": wp.array2d(dtype=acc), "eps": acc})
