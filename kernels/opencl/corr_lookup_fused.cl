/* Fused correlation lookup: correlate f1 with pooled target features only at the taps
   each window needs; the volume is never allocated. One set of launches per level.

   Layouts: f1 (B, C, H, W); f2l = f2 pooled to level l: stereo (B, C, H, Wl), flow
   (B, C, Hl, Wl); coords (B, 1|2, H, W); out / G (B, CT, H, W), level channels from ch0.
   Taps of a pixel: x0 = floor(x * lscale), ax = x * lscale - x0 (flow likewise y0, ay);
   tap t = 0 .. T-1 sits at x0 - r + t (stereo, T = 2r+2); flow taps t = ty*(2r+2) + tx at
   (y0 - r + ty, x0 - r + tx), T = (2r+2)^2. Taps outside the level hold 0.
   D (B, T, H, W) holds the tap dot products scaled by cscale = 1/sqrt(C); window value
   k = (1 - ax) D[k] + ax D[k+1] (bilinear likewise), as fused_lookup_torch computes.

   All kernels are 1-D over a flattened index (work-group WORK_GROUP_1D).
*/

long tap_x0(REAL x, long Wl, long r, REAL *ax)
{
    const long far = Wl + r + 4;
    return floor_clamped(x, -far, far, ax);
}

/* ---- stereo --------------------------------------------------------------------------- */

/* D[b, t, h, w]: one work-item per (b, t, h, w), a dot product over C */
KERNEL_1D void fused_stereo_dots(__global const REAL *f1, __global const REAL *f2l, __global const REAL *coords,
                                __global REAL *D, long B, long C, long H, long W, long Wl, long r,
                                REAL lscale, REAL cscale)
{
    const long T = 2 * r + 2;
    const long gid = get_global_id(0);
    if (gid >= B * T * H * W) return;
    const long w = gid % W, h = (gid / W) % H, t = (gid / (W * H)) % T, b = gid / (W * H * T);
    REAL ax;
    const long j = tap_x0(coords[(b * H + h) * W + w] * lscale, Wl, r, &ax) - r + t;
    REAL acc = 0;
    if (j >= 0 && j < Wl) {
        __global const REAL *p1 = f1 + (b * C * H + h) * W + w;
        __global const REAL *p2 = f2l + (b * C * H + h) * Wl + j;
        for (long c = 0; c < C; ++c) acc += p1[c * H * W] * p2[c * H * Wl];
    }
    D[gid] = acc * cscale;
}

/* out[b, ch0 + k, h, w] = (1 - ax) D[k] + ax D[k+1]; one work-item per pixel */
KERNEL_1D void fused_stereo_interp(__global const REAL *D, __global const REAL *coords, __global REAL *out,
                                  long B, long H, long W, long Wl, long r, long ch0, long CT, REAL lscale)
{
    const long gid = get_global_id(0);
    if (gid >= B * H * W) return;
    const long hw = gid % (H * W), b = gid / (H * W), T = 2 * r + 2;
    REAL ax;
    tap_x0(coords[gid] * lscale, Wl, r, &ax);
    __global const REAL *d = D + b * T * H * W + hw;
    for (long k = 0; k <= 2 * r; ++k)
        out[(b * CT + ch0 + k) * H * W + hw] = ((REAL)1 - ax) * d[k * H * W] + ax * d[(k + 1) * H * W];
}

/* gD[b, t, h, w] = cscale * adjoint of the interpolation (0 for taps outside the level) */
KERNEL_1D void fused_stereo_adjoint(__global const REAL *G, __global const REAL *coords, __global REAL *gD,
                                   long B, long H, long W, long Wl, long r, long ch0, long CT,
                                   REAL lscale, REAL cscale)
{
    const long T = 2 * r + 2;
    const long gid = get_global_id(0);
    if (gid >= B * T * H * W) return;
    const long hw = gid % (H * W), t = (gid / (H * W)) % T, b = gid / (H * W * T);
    REAL ax;
    const long j = tap_x0(coords[b * H * W + hw] * lscale, Wl, r, &ax) - r + t;
    REAL acc = 0;
    if (j >= 0 && j < Wl) {
        __global const REAL *g = G + (b * CT + ch0) * H * W + hw;
        if (t <= 2 * r) acc += ((REAL)1 - ax) * g[t * H * W];
        if (t >= 1) acc += ax * g[(t - 1) * H * W];
    }
    gD[gid] = acc * cscale;
}

/* gf1[b, c, h, w] (+)= sum_t gD[b, t, h, w] f2l[b, c, h, tap t]; one work-item per element */
KERNEL_1D void fused_stereo_grad_f1(__global const REAL *gD, __global const REAL *f2l, __global const REAL *coords,
                                   __global REAL *gf1, long B, long C, long H, long W, long Wl, long r,
                                   REAL lscale, long accumulate)
{
    const long gid = get_global_id(0);
    if (gid >= B * C * H * W) return;
    const long w = gid % W, h = (gid / W) % H, c = (gid / (W * H)) % C, b = gid / (W * H * C);
    const long T = 2 * r + 2;
    REAL ax;
    const long x0 = tap_x0(coords[(b * H + h) * W + w] * lscale, Wl, r, &ax) - r;
    __global const REAL *row = f2l + ((b * C + c) * H + h) * Wl;
    __global const REAL *d = gD + (b * T * H + h) * W + w;
    REAL acc = 0;
    for (long t = 0; t < T; ++t) {
        const long j = x0 + t;
        if (j >= 0 && j < Wl) acc += d[t * H * W] * row[j];
    }
    gf1[gid] = accumulate ? gf1[gid] + acc : acc;
}

/* gf2l[b, c, h, :] += scatter of gD[b, t, h, w] f1[b, c, h, w] onto the taps of every
   pixel of row h. One work-item owns the row (b, c, h): sequential, deterministic, no
   atomics. gf2l must be zero on entry. */
KERNEL_1D void fused_stereo_grad_f2(__global const REAL *gD, __global const REAL *f1, __global const REAL *coords,
                                   __global REAL *gf2l, long B, long C, long H, long W, long Wl, long r,
                                   REAL lscale)
{
    const long gid = get_global_id(0);
    if (gid >= B * C * H) return;
    const long h = gid % H, c = (gid / H) % C, b = gid / (H * C);
    const long T = 2 * r + 2;
    __global REAL *row = gf2l + ((b * C + c) * H + h) * Wl;
    __global const REAL *f = f1 + ((b * C + c) * H + h) * W;
    for (long w = 0; w < W; ++w) {
        REAL ax;
        const long x0 = tap_x0(coords[(b * H + h) * W + w] * lscale, Wl, r, &ax) - r;
        const REAL fv = f[w];
        __global const REAL *d = gD + (b * T * H + h) * W + w;
        for (long t = 0; t < T; ++t) {
            const long j = x0 + t;
            if (j >= 0 && j < Wl) row[j] += d[t * H * W] * fv;
        }
    }
}

/* ---- flow ----------------------------------------------------------------------------- */

KERNEL_1D void fused_flow_dots(__global const REAL *f1, __global const REAL *f2l, __global const REAL *coords,
                              __global REAL *D, long B, long C, long H, long W, long Hl, long Wl, long r,
                              REAL lscale, REAL cscale)
{
    const long n = 2 * r + 2, T = n * n;
    const long gid = get_global_id(0);
    if (gid >= B * T * H * W) return;
    const long hw = gid % (H * W), t = (gid / (H * W)) % T, b = gid / (H * W * T);
    REAL ax, ay;
    const long x = tap_x0(coords[(b * 2 + 0) * H * W + hw] * lscale, Wl, r, &ax) - r + t % n;
    const long y = tap_x0(coords[(b * 2 + 1) * H * W + hw] * lscale, Hl, r, &ay) - r + t / n;
    REAL acc = 0;
    if (x >= 0 && x < Wl && y >= 0 && y < Hl) {
        __global const REAL *p1 = f1 + b * C * H * W + hw;
        __global const REAL *p2 = f2l + b * C * Hl * Wl + y * Wl + x;
        for (long c = 0; c < C; ++c) acc += p1[c * H * W] * p2[c * Hl * Wl];
    }
    D[gid] = acc * cscale;
}

/* out[ch0 + i*(2r+1) + j] = bilinear of D[i..i+1][j..j+1]; one work-item per pixel */
KERNEL_1D void fused_flow_interp(__global const REAL *D, __global const REAL *coords, __global REAL *out,
                                long B, long H, long W, long Hl, long Wl, long r, long ch0, long CT, REAL lscale)
{
    const long gid = get_global_id(0);
    if (gid >= B * H * W) return;
    const long hw = gid % (H * W), b = gid / (H * W), n = 2 * r + 2, T = n * n, m = 2 * r + 1;
    REAL ax, ay;
    tap_x0(coords[(b * 2 + 0) * H * W + hw] * lscale, Wl, r, &ax);
    tap_x0(coords[(b * 2 + 1) * H * W + hw] * lscale, Hl, r, &ay);
    __global const REAL *d = D + b * T * H * W + hw;
    const long s = H * W;
    for (long i = 0; i < m; ++i)
        for (long j = 0; j < m; ++j) {
            const REAL top = ((REAL)1 - ax) * d[(i * n + j) * s] + ax * d[(i * n + j + 1) * s];
            const REAL bot = ((REAL)1 - ax) * d[((i + 1) * n + j) * s] + ax * d[((i + 1) * n + j + 1) * s];
            out[(b * CT + ch0 + i * m + j) * s + hw] = ((REAL)1 - ay) * top + ay * bot;
        }
}

KERNEL_1D void fused_flow_adjoint(__global const REAL *G, __global const REAL *coords, __global REAL *gD,
                                 long B, long H, long W, long Hl, long Wl, long r, long ch0, long CT,
                                 REAL lscale, REAL cscale)
{
    const long n = 2 * r + 2, T = n * n, m = 2 * r + 1;
    const long gid = get_global_id(0);
    if (gid >= B * T * H * W) return;
    const long hw = gid % (H * W), t = (gid / (H * W)) % T, b = gid / (H * W * T);
    const long ty = t / n, tx = t % n, s = H * W;
    REAL ax, ay;
    const long x = tap_x0(coords[(b * 2 + 0) * s + hw] * lscale, Wl, r, &ax) - r + tx;
    const long y = tap_x0(coords[(b * 2 + 1) * s + hw] * lscale, Hl, r, &ay) - r + ty;
    REAL acc = 0;
    if (x >= 0 && x < Wl && y >= 0 && y < Hl) {
        __global const REAL *g = G + (b * CT + ch0) * s + hw;
        /* window (i, j) reads tap (i, j) with (1-ay)(1-ax), (i, j+1) with (1-ay) ax, ... */
        for (long i = ty - 1; i <= ty; ++i) {
            if (i < 0 || i >= m) continue;
            const REAL wy = (i == ty) ? (REAL)1 - ay : ay;
            for (long j = tx - 1; j <= tx; ++j) {
                if (j < 0 || j >= m) continue;
                const REAL wx = (j == tx) ? (REAL)1 - ax : ax;
                acc += wy * wx * g[(i * m + j) * s];
            }
        }
    }
    gD[gid] = acc * cscale;
}

KERNEL_1D void fused_flow_grad_f1(__global const REAL *gD, __global const REAL *f2l, __global const REAL *coords,
                                 __global REAL *gf1, long B, long C, long H, long W, long Hl, long Wl, long r,
                                 REAL lscale, long accumulate)
{
    const long gid = get_global_id(0);
    if (gid >= B * C * H * W) return;
    const long s = H * W, hw = gid % s, c = (gid / s) % C, b = gid / (s * C);
    const long n = 2 * r + 2;
    REAL ax, ay;
    const long x0 = tap_x0(coords[(b * 2 + 0) * s + hw] * lscale, Wl, r, &ax) - r;
    const long y0 = tap_x0(coords[(b * 2 + 1) * s + hw] * lscale, Hl, r, &ay) - r;
    __global const REAL *img = f2l + (b * C + c) * Hl * Wl;
    __global const REAL *d = gD + b * n * n * s + hw;
    REAL acc = 0;
    for (long ty = 0; ty < n; ++ty) {
        const long y = y0 + ty;
        if (y < 0 || y >= Hl) continue;
        for (long tx = 0; tx < n; ++tx) {
            const long x = x0 + tx;
            if (x >= 0 && x < Wl) acc += d[(ty * n + tx) * s] * img[y * Wl + x];
        }
    }
    gf1[gid] = accumulate ? gf1[gid] + acc : acc;
}

/* gf2l[b, c] += scatter over the pixels [chunk*per, (chunk+1)*per) of image (b, c).
   One work-item per (chunk, b, c) owns its destination slab
   gf2l + chunk * B*C*Hl*Wl (chunk partials, summed after by sum_chunks when nchunks > 1):
   sequential, deterministic, no atomics. The slab must be zero on entry. */
KERNEL_1D void fused_flow_grad_f2(__global const REAL *gD, __global const REAL *f1, __global const REAL *coords,
                                 __global REAL *gf2l, long B, long C, long H, long W, long Hl, long Wl, long r,
                                 REAL lscale, long nchunks, long per)
{
    const long gid = get_global_id(0);
    if (gid >= nchunks * B * C) return;
    const long c = gid % C, b = (gid / C) % B, chunk = gid / (C * B);
    const long s = H * W, n = 2 * r + 2;
    __global REAL *img = gf2l + ((chunk * B + b) * C + c) * Hl * Wl;
    __global const REAL *f = f1 + (b * C + c) * s;
    const long end = min((chunk + 1) * per, s);
    for (long hw = chunk * per; hw < end; ++hw) {
        REAL ax, ay;
        const long x0 = tap_x0(coords[(b * 2 + 0) * s + hw] * lscale, Wl, r, &ax) - r;
        const long y0 = tap_x0(coords[(b * 2 + 1) * s + hw] * lscale, Hl, r, &ay) - r;
        const REAL fv = f[hw];
        __global const REAL *d = gD + b * n * n * s + hw;
        for (long ty = 0; ty < n; ++ty) {
            const long y = y0 + ty;
            if (y < 0 || y >= Hl) continue;
            for (long tx = 0; tx < n; ++tx) {
                const long x = x0 + tx;
                if (x >= 0 && x < Wl) img[y * Wl + x] += d[(ty * n + tx) * s] * fv;
            }
        }
    }
}
