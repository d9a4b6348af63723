/* Pairwise squared differences of K iterative predictions, plain and fused with a 1x1
   convolution. Pairs (i, j), i < j, in lexicographic order; p(i, j) = i(2K-i-1)/2 + j-i-1.

   Layouts: preds (K, B, D, S) with S = H*W; plain output / grad (B, P*D, S), channel p*D+d;
   weight (O, P*D), bias (O,) or NULL; fused output / grad (B, O, S).
   All kernels are 1-D over a flattened index (work-group WORK_GROUP_1D).
   MAX_KD (build option, default 128) bounds K*D for the fused kernels, which keep a
   pixel's K*D values in private memory.
*/
#ifndef MAX_KD
#define MAX_KD 128
#endif

long pair_index(long i, long j, long K) { return i * (2 * K - i - 1) / 2 + (j - i - 1); }

/* one work-item per (b, d, s): loops over the P pairs */
KERNEL_1D void pw_forward(__global const REAL *preds, __global REAL *out, long K, long B, long D, long S)
{
    const long gid = get_global_id(0);
    if (gid >= B * D * S) return;
    const long s = gid % S, d = (gid / S) % D, b = gid / (S * D);
    const long stride = B * D * S;                      /* between iterations */
    __global const REAL *x = preds + (b * D + d) * S + s;
    const long P = K * (K - 1) / 2;
    long p = 0;
    for (long i = 0; i < K; ++i) {
        const REAL xi = x[i * stride];
        for (long j = i + 1; j < K; ++j, ++p) {
            const REAL diff = xi - x[j * stride];
            out[((b * P + p) * D + d) * S + s] = diff * diff;
        }
    }
}

/* gpreds[k, b, d, s] = sum_{j != k} 2 (x_k - x_j) G[p(min, max)]: one work-item per element */
KERNEL_1D void pw_backward(__global const REAL *preds, __global const REAL *G, __global REAL *gpreds,
                          long K, long B, long D, long S)
{
    const long gid = get_global_id(0);
    if (gid >= K * B * D * S) return;
    const long s = gid % S, d = (gid / S) % D, b = (gid / (S * D)) % B, k = gid / (S * D * B);
    const long stride = B * D * S, P = K * (K - 1) / 2;
    __global const REAL *x = preds + (b * D + d) * S + s;
    __global const REAL *g = G + (b * P * D + d) * S + s;   /* + p * D * S */
    const REAL xk = x[k * stride];
    REAL acc = 0;
    for (long j = 0; j < K; ++j) {
        if (j == k) continue;
        const long p = j > k ? pair_index(k, j, K) : pair_index(j, k, K);
        acc += (REAL)2 * (xk - x[j * stride]) * g[p * D * S];
    }
    gpreds[gid] = acc;
}

/* out[b, o, s] = bias[o] + sum_{p, d} W[o, p*D+d] (x_i - x_j)^2: one work-item per (b, o, s),
   the pixel's K*D values in private memory */
KERNEL_1D void pwl_forward(__global const REAL *preds, __global const REAL *W, __global const REAL *bias,
                          __global REAL *out, long K, long B, long D, long S, long O)
{
    const long gid = get_global_id(0);
    if (gid >= B * O * S) return;
    const long s = gid % S, o = (gid / S) % O, b = gid / (S * O);
    const long stride = B * D * S, P = K * (K - 1) / 2, PD = P * D;
    REAL x[MAX_KD];
    for (long i = 0; i < K; ++i)
        for (long d = 0; d < D; ++d) x[i * D + d] = preds[i * stride + (b * D + d) * S + s];
    __global const REAL *w = W + o * PD;
    REAL acc = bias ? bias[o] : (REAL)0;
    long c = 0;
    for (long i = 0; i < K; ++i)
        for (long j = i + 1; j < K; ++j)
            for (long d = 0; d < D; ++d, ++c) {
                const REAL diff = x[i * D + d] - x[j * D + d];
                acc += w[c] * diff * diff;
            }
    out[gid] = acc;
}

/* gpreds for the fused op: one work-item per pixel (b, s); per pair channel c the
   gradient of the squared difference is sum_o W[o, c] G[b, o, s] (never stored) */
KERNEL_1D void pwl_backward_preds(__global const REAL *preds, __global const REAL *W, __global const REAL *G,
                                 __global REAL *gpreds, long K, long B, long D, long S, long O)
{
    const long gid = get_global_id(0);
    if (gid >= B * S) return;
    const long s = gid % S, b = gid / S;
    const long stride = B * D * S, P = K * (K - 1) / 2, PD = P * D;
    REAL x[MAX_KD], gx[MAX_KD];
    for (long i = 0; i < K; ++i)
        for (long d = 0; d < D; ++d) {
            x[i * D + d] = preds[i * stride + (b * D + d) * S + s];
            gx[i * D + d] = 0;
        }
    __global const REAL *g = G + b * O * S + s;
    long c = 0;
    for (long i = 0; i < K; ++i)
        for (long j = i + 1; j < K; ++j)
            for (long d = 0; d < D; ++d, ++c) {
                REAL gsq = 0;
                for (long o = 0; o < O; ++o) gsq += W[o * PD + c] * g[o * S];
                const REAL t = (REAL)2 * (x[i * D + d] - x[j * D + d]) * gsq;
                gx[i * D + d] += t;
                gx[j * D + d] -= t;
            }
    for (long i = 0; i < K; ++i)
        for (long d = 0; d < D; ++d) gpreds[i * stride + (b * D + d) * S + s] = gx[i * D + d];
}

/* partial[chunk, o, c] = sum over the pixels q (flattened b*S + s) of the chunk of
   G[b, o, s] * sq_c(q), with sq_c = (x_i - x_j)^2 for c < PD and 1 for c = PD (the bias
   column). One work-item per (chunk, o, c); summed over chunks after by sum_chunks. */
KERNEL_1D void pwl_backward_weight(__global const REAL *preds, __global const REAL *G, __global REAL *partial,
                                  long K, long B, long D, long S, long O, long nchunks, long per)
{
    const long P = K * (K - 1) / 2, PD = P * D, C1 = PD + 1;
    const long gid = get_global_id(0);
    if (gid >= nchunks * O * C1) return;
    const long c = gid % C1, o = (gid / C1) % O, chunk = gid / (C1 * O);
    long i = 0, j = 0, d = 0;
    if (c < PD) {
        long rem = c / D;
        d = c % D;
        while (rem >= K - 1 - i) { rem -= K - 1 - i; ++i; }
        j = i + 1 + rem;
    }
    const long stride = B * D * S;
    const long q0 = chunk * per, q1 = min(q0 + per, B * S);
    REAL acc = 0;
    for (long q = q0; q < q1; ++q) {
        const long b = q / S, s = q % S;
        const REAL gv = G[(b * O + o) * S + s];
        if (c < PD) {
            const long base = (b * D + d) * S + s;
            const REAL diff = preds[i * stride + base] - preds[j * stride + base];
            acc += gv * diff * diff;
        } else {
            acc += gv;
        }
    }
    partial[gid] = acc;
}
