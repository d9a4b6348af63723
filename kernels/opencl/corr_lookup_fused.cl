/* Fused correlation lookup: correlate f1 with pooled target features only at the taps
   each window needs; the volume is never allocated. Stereo: every level in one set of
   launches, pooled from the level-0 f2 inside the kernels; flow: one set per level.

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

/* ---- stereo: pooled in the kernels -------------------------------------------------------
   These take the level-0 f2 (B, C, H, W0) alone. Level l's pooled feature at x is the mean
   of f2 at the S = 2^l level-0 positions x*S .. x*S+S-1 (nested floor pooling equals one
   floor pooling by 2^l), x < Wl = W0 / S; it is summed on the fly, so no pooled copy, no
   pooling launch and no per-level gradient buffer exists. Every level goes in one launch:
   D (B, L*T, H, W), level l's taps at channels l*T .. l*T+T-1. */

long pow2(long l) { return ((long)1) << l; }

/* Level l (S = 2^l) of a pixel at level-0 position x: the window's first tap floor(x / S) - r
   (tap_x0's clamping), *Wl = W0 / S, *ax = x / S - floor(x / S). */
long level_first_tap(REAL x, long W0, long l, long r, long *Wl, REAL *ax)
{
    *Wl = W0 / pow2(l);
    return tap_x0(x * ((REAL)1 / (REAL)pow2(l)), *Wl, r, ax) - r;
}

/* The sum of the S level-0 features that level tap j pools: row[j*S .. j*S+S-1]. */
REAL pooled_sum(__global const REAL *row, long j, long S)
{
    REAL acc = 0;
    for (long k = 0; k < S; ++k) acc += row[j * S + k];
    return acc;
}

/* D[b, l*T + t, h, w]: one work-item per (b, l, t, h, w) */
KERNEL_1D void fused_stereo_dots_pooled(__global const REAL *f1, __global const REAL *f2, __global const REAL *coords,
                                       __global REAL *D, long B, long C, long H, long W, long W0, long L, long r,
                                       REAL cscale)
{
    const long T = 2 * r + 2;
    const long gid = get_global_id(0);
    if (gid >= B * L * T * H * W) return;
    const long w = gid % W, h = (gid / W) % H, lt = (gid / (W * H)) % (L * T), b = gid / (W * H * L * T);
    const long l = lt / T, S = pow2(l);
    long Wl;
    REAL ax;
    const long j = level_first_tap(coords[(b * H + h) * W + w], W0, l, r, &Wl, &ax) + lt % T;
    REAL acc = 0;
    if (j >= 0 && j < Wl) {
        __global const REAL *p1 = f1 + (b * C * H + h) * W + w;
        __global const REAL *p2 = f2 + (b * C * H + h) * W0;
        for (long c = 0; c < C; ++c) acc += p1[c * H * W] * pooled_sum(p2 + c * H * W0, j, S);
    }
    D[gid] = acc * cscale * ((REAL)1 / (REAL)S);
}

/* out[b, l*(2r+1) + k, h, w] = (1 - ax_l) D[l*T + k] + ax_l D[l*T + k + 1], every level;
   one work-item per pixel */
KERNEL_1D void fused_stereo_interp_pooled(__global const REAL *D, __global const REAL *coords, __global REAL *out,
                                         long B, long H, long W, long W0, long L, long r)
{
    const long gid = get_global_id(0);
    if (gid >= B * H * W) return;
    const long hw = gid % (H * W), b = gid / (H * W), T = 2 * r + 2, win = 2 * r + 1;
    for (long l = 0; l < L; ++l) {
        long Wl;
        REAL ax;
        level_first_tap(coords[gid], W0, l, r, &Wl, &ax);
        __global const REAL *d = D + (b * L * T + l * T) * H * W + hw;
        for (long k = 0; k < win; ++k)
            out[(b * L * win + l * win + k) * H * W + hw] = ((REAL)1 - ax) * d[k * H * W] + ax * d[(k + 1) * H * W];
    }
}

/* gD[b, l*T + t, h, w] = cscale / 2^l * adjoint of level l's interpolation (0 outside the
   level): the pooling's 1/2^l is folded in, so the gradient kernels only sum. */
KERNEL_1D void fused_stereo_adjoint_pooled(__global const REAL *G, __global const REAL *coords, __global REAL *gD,
                                          long B, long H, long W, long W0, long L, long r, REAL cscale)
{
    const long T = 2 * r + 2, win = 2 * r + 1;
    const long gid = get_global_id(0);
    if (gid >= B * L * T * H * W) return;
    const long hw = gid % (H * W), lt = (gid / (H * W)) % (L * T), b = gid / (H * W * L * T);
    const long l = lt / T, t = lt % T;
    long Wl;
    REAL ax;
    const long j = level_first_tap(coords[b * H * W + hw], W0, l, r, &Wl, &ax) + t;
    REAL acc = 0;
    if (j >= 0 && j < Wl) {
        __global const REAL *g = G + (b * L * win + l * win) * H * W + hw;
        if (t <= 2 * r) acc += ((REAL)1 - ax) * g[t * H * W];
        if (t >= 1) acc += ax * g[(t - 1) * H * W];
    }
    gD[gid] = acc * cscale * ((REAL)1 / (REAL)pow2(l));
}

/* gf1[b, c, h, w] = sum_{l, t} gD[b, l*T + t, h, w] * sum_k f2[b, c, h, j_lt*2^l + k];
   one work-item per element, written once */
KERNEL_1D void fused_stereo_grad_f1_pooled(__global const REAL *gD, __global const REAL *f2, __global const REAL *coords,
                                          __global REAL *gf1, long B, long C, long H, long W, long W0, long L, long r)
{
    const long gid = get_global_id(0);
    if (gid >= B * C * H * W) return;
    const long w = gid % W, h = (gid / W) % H, c = (gid / (W * H)) % C, b = gid / (W * H * C);
    const long T = 2 * r + 2;
    const REAL x = coords[(b * H + h) * W + w];
    __global const REAL *row = f2 + ((b * C + c) * H + h) * W0;
    REAL acc = 0;
    for (long l = 0; l < L; ++l) {
        long Wl;
        REAL ax;
        const long x0 = level_first_tap(x, W0, l, r, &Wl, &ax);
        __global const REAL *d = gD + ((b * L * T + l * T) * H + h) * W + w;
        for (long t = 0; t < T; ++t) {
            const long j = x0 + t;
            if (j >= 0 && j < Wl) acc += d[t * H * W] * pooled_sum(row, j, pow2(l));
        }
    }
    gf1[gid] = acc;
}

/* gf2[b, c, h, :] = scatter of gD[b, l*T + t, h, w] f1[b, c, h, w] onto the 2^l level-0
   positions of every tap of every pixel of row h, all levels. One work-item owns the row
   (b, c, h): sequential, deterministic, no atomics; the row is zeroed here (no fill launch). */
KERNEL_1D void fused_stereo_grad_f2_pooled(__global const REAL *gD, __global const REAL *f1, __global const REAL *coords,
                                          __global REAL *gf2, long B, long C, long H, long W, long W0, long L, long r)
{
    const long gid = get_global_id(0);
    if (gid >= B * C * H) return;
    const long h = gid % H, c = (gid / H) % C, b = gid / (H * C);
    const long T = 2 * r + 2;
    __global REAL *row = gf2 + ((b * C + c) * H + h) * W0;
    for (long p = 0; p < W0; ++p) row[p] = 0;
    __global const REAL *f = f1 + ((b * C + c) * H + h) * W;
    for (long w = 0; w < W; ++w) {
        const REAL fv = f[w], x = coords[(b * H + h) * W + w];
        for (long l = 0; l < L; ++l) {
            const long S = pow2(l);
            long Wl;
            REAL ax;
            const long x0 = level_first_tap(x, W0, l, r, &Wl, &ax);
            __global const REAL *d = gD + ((b * L * T + l * T) * H + h) * W + w;
            for (long t = 0; t < T; ++t) {
                const long j = x0 + t;
                if (j >= 0 && j < Wl) {
                    const REAL v = d[t * H * W] * fv;
                    for (long k = 0; k < S; ++k) row[j * S + k] += v;
                }
            }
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
