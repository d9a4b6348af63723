/* Non-causal linear attention, phi(x) = elu(x) + 1, forward and backward.

   Layouts: X (B, R, D) rows of queries or keys and PX = phi(X) (la_phi, computed once
   per call so no kernel re-evaluates exp), Y (B, R, E), T (B, D, E+1) the state [S | z]
   (column E holds z), row vectors rs / ex (B, R) (NULL reads as 1).
   All kernels are 1-D over a flattened index (work-group WORK_GROUP_1D).

   forward:  Tz  = la_state(phi(k), v)                S = phi(k)^T v, z = sum phi(k)
             out = la_apply(phi(q), Tz, normalise=1)   phi(q) S / (phi(q) z + eps)
   backward (g = d out):
             a_n = 1/den_n, c_n = -sum_e g_ne out_ne / den_n      (la_rowstats)
             gTz = la_state(phi(q), g, rs=a, ex=c)     gS = phi(q)^T (a g), gz = phi(q)^T c
             gq  = la_grad_x(q, g, a, c, Tz)           (a_n g_n S^T + c_n z) * phi'(q)
             gk  = la_grad_x(k, v, 1, 1, gTz)          (v_m gS^T + gz) * phi'(k)
             gv  = la_apply(phi(k), gTz, normalise=0)  phi(k) gS
*/

REAL phi(REAL x) { return x > (REAL)0 ? x + (REAL)1 : exp(x); }
REAL dphi(REAL x) { return x > (REAL)0 ? (REAL)1 : exp(x); }

/* PX[i] = phi(X[i]) */
KERNEL_1D void la_phi(__global const REAL *X, __global REAL *PX, long n)
{
    const long i = get_global_id(0);
    if (i < n) PX[i] = phi(X[i]);
}

/* out[chunk, b, d, e'] = sum_{r in chunk} PX[b,r,d] * Y'[b,r,e'],
   Y'[.., e'<E] = Y * rs, Y'[.., E] = ex. One work-item per (chunk, b, d, e'); rows are
   split into nchunks chunks of `per` rows (partials summed after by sum_chunks). */
KERNEL_1D void la_state(__global const REAL *PX, __global const REAL *Y, __global const REAL *rs,
                       __global const REAL *ex, __global REAL *out,
                       long B, long R, long D, long E, long nchunks, long per)
{
    const long E1 = E + 1;
    const long gid = get_global_id(0);
    if (gid >= nchunks * B * D * E1) return;
    const long e = gid % E1, d = (gid / E1) % D, b = (gid / (E1 * D)) % B, chunk = gid / (E1 * D * B);
    const long r0 = chunk * per, r1 = min(r0 + per, R);
    __global const REAL *x = PX + b * R * D + d;
    REAL acc = 0;
    if (e < E) {
        __global const REAL *y = Y + b * R * E + e;
        for (long r = r0; r < r1; ++r) {
            const REAL yv = rs ? y[r * E] * rs[b * R + r] : y[r * E];
            acc += x[r * D] * yv;
        }
    } else {
        for (long r = r0; r < r1; ++r) acc += ex ? x[r * D] * ex[b * R + r] : x[r * D];
    }
    out[gid] = acc;
}

/* out[b,r,e] = sum_d PX[b,r,d] T[b,d,e], divided by (sum_d PX T[b,d,E] + eps) when
   normalise. One work-item per (b, r, e). */
KERNEL_1D void la_apply(__global const REAL *PX, __global const REAL *T, __global REAL *out,
                       long B, long R, long D, long E, long normalise, REAL eps)
{
    const long gid = get_global_id(0);
    if (gid >= B * R * E) return;
    const long e = gid % E, r = (gid / E) % R, b = gid / (E * R);
    const long E1 = E + 1;
    __global const REAL *x = PX + (b * R + r) * D;
    __global const REAL *t = T + b * D * E1;
    REAL num = 0, den = 0;
    for (long d = 0; d < D; ++d) {
        const REAL p = x[d];
        num += p * t[d * E1 + e];
        if (normalise) den += p * t[d * E1 + E];
    }
    out[gid] = normalise ? num / (den + eps) : num;
}

/* a[b,n] = 1/den_n, c[b,n] = -(sum_e G[b,n,e] num_ne) / den_n^2. One work-item per (b, n). */
KERNEL_1D void la_rowstats(__global const REAL *PQ, __global const REAL *T, __global const REAL *G,
                          __global REAL *a, __global REAL *c, long B, long N, long D, long E, REAL eps)
{
    const long gid = get_global_id(0);
    if (gid >= B * N) return;
    const long b = gid / N, E1 = E + 1;
    __global const REAL *q = PQ + gid * D;
    __global const REAL *t = T + b * D * E1;
    __global const REAL *g = G + gid * E;
    REAL den = 0;
    for (long d = 0; d < D; ++d) den += q[d] * t[d * E1 + E];
    den += eps;
    REAL s = 0;
    for (long e = 0; e < E; ++e) {
        REAL num = 0;
        for (long d = 0; d < D; ++d) num += q[d] * t[d * E1 + e];
        s += g[e] * num;
    }
    const REAL inv = (REAL)1 / den;
    a[gid] = inv;
    c[gid] = -s * inv * inv;
}

/* out[b,r,d] = phi'(X[b,r,d]) * (rs[b,r] * sum_e Y[b,r,e] T[b,d,e] + ex[b,r] * T[b,d,E]).
   One work-item per (b, r, d). */
KERNEL_1D void la_grad_x(__global const REAL *X, __global const REAL *Y, __global const REAL *rs,
                        __global const REAL *ex, __global const REAL *T, __global REAL *out,
                        long B, long R, long D, long E)
{
    const long gid = get_global_id(0);
    if (gid >= B * R * D) return;
    const long d = gid % D, br = gid / D, b = br / R, E1 = E + 1;
    __global const REAL *y = Y + br * E;
    __global const REAL *t = T + (b * D + d) * E1;
    REAL acc = 0;
    for (long e = 0; e < E; ++e) acc += y[e] * t[e];
    if (rs) acc *= rs[br];
    acc += (ex ? ex[br] : (REAL)1) * t[E];
    out[gid] = acc * dphi(X[gid]);
}
