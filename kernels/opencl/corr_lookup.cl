/* Pyramid lookup (one launch per level), forward and deterministic-gather backward.

   Layouts (contiguous): stereo level V (B, H, W, Wl), coords (B, 1, H, W);
   flow level V (B, H, W, Hl, Wl), coords (B, 2, H, W) holding (x, y);
   out / grad G (B, CT, H, W), this level's channels start at ch0.
   `scale` = 1 / 2**level. Sample positions are computed exactly as the reference does
   (p = coords * scale + k, i0 = floor(p), a = p - i0) so that the backward finds the same
   taps as the forward.

   Every kernel is 1-D over a flattened index (work-group WORK_GROUP_1D, set by the launcher).
*/

/* ---- stereo --------------------------------------------------------------------------- */

/* one work-item per pixel (b, h, w); loops over the 2r+1 offsets of the window */
KERNEL_1D void lookup_stereo_fwd(__global const REAL *V, __global const REAL *coords, __global REAL *out,
                                long B, long H, long W, long Wl, long r, long ch0, long CT, REAL scale)
{
    const long gid = get_global_id(0);
    if (gid >= B * H * W) return;
    const long w = gid % W, h = (gid / W) % H, b = gid / (W * H);
    const REAL xs = coords[gid] * scale;
    __global const REAL *row = V + gid * Wl;
    const long far = Wl + r + 4;
    for (long k = -r; k <= r; ++k) {
        REAL a;
        const long i0 = floor_clamped(xs + (REAL)k, -far, far, &a);
        const REAL v0 = (i0 >= 0 && i0 < Wl) ? row[i0] : (REAL)0;
        const REAL v1 = (i0 + 1 >= 0 && i0 + 1 < Wl) ? row[i0 + 1] : (REAL)0;
        out[((b * CT + ch0 + k + r) * H + h) * W + w] = ((REAL)1 - a) * v0 + a * v1;
    }
}

/* one work-item per level element (b, h, w, j): gathers from the offsets k whose taps
   i0(k) or i0(k)+1 equal j. i0(k) = floor(xs) + k up to one unit of rounding, so the
   candidates are k in [j - floor(xs) - 2, j - floor(xs) + 1]; each is recomputed exactly. */
KERNEL_1D void lookup_stereo_bwd(__global const REAL *G, __global const REAL *coords, __global REAL *gV,
                                long B, long H, long W, long Wl, long r, long ch0, long CT, REAL scale)
{
    const long gid = get_global_id(0);
    if (gid >= B * H * W * Wl) return;
    const long j = gid % Wl, pix = gid / Wl;
    const long w = pix % W, h = (pix / W) % H, b = pix / (W * H);
    const REAL xs = coords[pix] * scale;
    const long far = Wl + r + 4;
    REAL a;
    const long x0 = floor_clamped(xs, -far, far, &a);
    const long kc = j - x0;
    REAL acc = 0;
    for (long k = kc - 2; k <= kc + 1; ++k) {
        if (k < -r || k > r) continue;
        const long i0 = floor_clamped(xs + (REAL)k, -far, far, &a);
        const REAL g = G[((b * CT + ch0 + k + r) * H + h) * W + w];
        if (i0 == j) acc += ((REAL)1 - a) * g;
        if (i0 + 1 == j) acc += a * g;
    }
    gV[gid] = acc;
}

/* ---- flow ----------------------------------------------------------------------------- */

/* one work-item per pixel; loops over the (2r+1)^2 window, row-major (dy, dx) */
KERNEL_1D void lookup_flow_fwd(__global const REAL *V, __global const REAL *coords, __global REAL *out,
                              long B, long H, long W, long Hl, long Wl, long r, long ch0, long CT, REAL scale)
{
    const long gid = get_global_id(0);
    if (gid >= B * H * W) return;
    const long w = gid % W, h = (gid / W) % H, b = gid / (W * H);
    const long hw = h * W + w;
    const REAL xs = coords[(b * 2 + 0) * H * W + hw] * scale;
    const REAL ys = coords[(b * 2 + 1) * H * W + hw] * scale;
    __global const REAL *img = V + gid * Hl * Wl;
    const long farx = Wl + r + 4, fary = Hl + r + 4, n = 2 * r + 1;
    for (long dy = -r; dy <= r; ++dy) {
        REAL ay;
        const long y0 = floor_clamped(ys + (REAL)dy, -fary, fary, &ay);
        const int iny0 = y0 >= 0 && y0 < Hl, iny1 = y0 + 1 >= 0 && y0 + 1 < Hl;
        for (long dx = -r; dx <= r; ++dx) {
            REAL ax;
            const long x0 = floor_clamped(xs + (REAL)dx, -farx, farx, &ax);
            const int inx0 = x0 >= 0 && x0 < Wl, inx1 = x0 + 1 >= 0 && x0 + 1 < Wl;
            const REAL v00 = (iny0 && inx0) ? img[y0 * Wl + x0] : (REAL)0;
            const REAL v01 = (iny0 && inx1) ? img[y0 * Wl + x0 + 1] : (REAL)0;
            const REAL v10 = (iny1 && inx0) ? img[(y0 + 1) * Wl + x0] : (REAL)0;
            const REAL v11 = (iny1 && inx1) ? img[(y0 + 1) * Wl + x0 + 1] : (REAL)0;
            const REAL val = ((REAL)1 - ay) * (((REAL)1 - ax) * v00 + ax * v01)
                           + ay * (((REAL)1 - ax) * v10 + ax * v11);
            out[((b * CT + ch0 + (dy + r) * n + (dx + r)) * H + h) * W + w] = val;
        }
    }
}

/* the 1-D interpolation weight of each candidate offset onto index j (see the stereo
   backward); writes up to 4 (offset, weight) pairs, returns how many */
int taps_onto(REAL s, long j, long r, long far, long *offs, REAL *wts)
{
    REAL a;
    const long c = j - floor_clamped(s, -far, far, &a);
    int n = 0;
    for (long k = c - 2; k <= c + 1; ++k) {
        if (k < -r || k > r) continue;
        const long i0 = floor_clamped(s + (REAL)k, -far, far, &a);
        REAL wt = 0;
        if (i0 == j) wt += (REAL)1 - a;
        if (i0 + 1 == j) wt += a;
        if (i0 == j || i0 + 1 == j) { offs[n] = k; wts[n] = wt; ++n; }
    }
    return n;
}

/* one work-item per level element (b, h, w, yl, xl): separable gather over <= 4 x 4
   candidate window offsets (dy, dx) */
KERNEL_1D void lookup_flow_bwd(__global const REAL *G, __global const REAL *coords, __global REAL *gV,
                              long B, long H, long W, long Hl, long Wl, long r, long ch0, long CT, REAL scale)
{
    const long gid = get_global_id(0);
    if (gid >= B * H * W * Hl * Wl) return;
    const long xl = gid % Wl, yl = (gid / Wl) % Hl, pix = gid / (Wl * Hl);
    const long w = pix % W, h = (pix / W) % H, b = pix / (W * H);
    const long hw = h * W + w, n = 2 * r + 1;
    const REAL xs = coords[(b * 2 + 0) * H * W + hw] * scale;
    const REAL ys = coords[(b * 2 + 1) * H * W + hw] * scale;
    long oy[4], ox[4];
    REAL wy[4], wx[4];
    const int ny = taps_onto(ys, yl, r, Hl + r + 4, oy, wy);
    if (ny == 0) { gV[gid] = 0; return; }
    const int nx = taps_onto(xs, xl, r, Wl + r + 4, ox, wx);
    REAL acc = 0;
    for (int iy = 0; iy < ny; ++iy) {
        REAL row = 0;
        for (int ix = 0; ix < nx; ++ix)
            row += wx[ix] * G[((b * CT + ch0 + (oy[iy] + r) * n + (ox[ix] + r)) * H + h) * W + w];
        acc += wy[iy] * row;
    }
    gV[gid] = acc;
}
