/* Correlation volume: one batched, strided, local-memory-tiled GEMM.

   out[z][m*o_sm + n*o_sn] = alpha * sum_k A[z][m*a_sm + k*a_sk] * B[z][k*b_sk + n*b_sn]

   with the batch index z = z1 * nz2 + z2 (z1 = batch b, z2 = row h for stereo, nz2 = 1 for
   flow) selecting the offsets z1*x_s1 + z2*x_s2 of A, B and out. The launcher expresses
   the forward volume and both gradients as this one kernel (see corr_volume/opencl.py).

   Work-group 16 x 16 work-items computes a 64 x 64 output tile; each work-item owns a
   4 x 4 register micro-tile at (ty + 16*i, tx + 16*j). The K dimension is walked in steps
   of 16: A and B tiles (16 x 64 each) are staged in __local memory, loaded so that
   consecutive work-items read consecutive addresses whichever stride of A / B is 1.
   Global size: (ceil(N/64)*16, ceil(M/64)*16, nz1*nz2), local (16, 16, 1).
*/
#define LX 16
#define LY 16
#define RM 4
#define RN 4
#define TM (LY * RM)
#define TN (LX * RN)
#define TK 16

__kernel __attribute__((reqd_work_group_size(LX, LY, 1)))
void gemm_strided(__global const REAL *A, __global const REAL *B, __global REAL *O,
                  long M, long N, long K, REAL alpha, long nz2,
                  long a_sm, long a_sk, long a_s1, long a_s2,
                  long b_sk, long b_sn, long b_s1, long b_s2,
                  long o_sm, long o_sn, long o_s1, long o_s2)
{
    __local REAL As[TK][TM + 1];
    __local REAL Bs[TK][TN + 1];

    const int tx = get_local_id(0), ty = get_local_id(1);
    const int lid = ty * LX + tx;
    const long n0 = (long)get_group_id(0) * TN, m0 = (long)get_group_id(1) * TM;
    const long z = get_global_id(2), z1 = z / nz2, z2 = z % nz2;
    A += z1 * a_s1 + z2 * a_s2;
    B += z1 * b_s1 + z2 * b_s2;
    O += z1 * o_s1 + z2 * o_s2;

    REAL acc[RM][RN];
    for (int i = 0; i < RM; ++i)
        for (int j = 0; j < RN; ++j) acc[i][j] = 0;
    for (long k0 = 0; k0 < K; k0 += TK) {
        for (int e = lid; e < TK * TM; e += LX * LY) {
            int kk, mm;
            if (a_sk == 1) { kk = e % TK; mm = e / TK; } else { mm = e % TM; kk = e / TM; }
            const long m = m0 + mm, k = k0 + kk;
            As[kk][mm] = (m < M && k < K) ? A[m * a_sm + k * a_sk] : (REAL)0;
        }
        for (int e = lid; e < TK * TN; e += LX * LY) {
            int kk, nn;
            if (b_sk == 1) { kk = e % TK; nn = e / TK; } else { nn = e % TN; kk = e / TN; }
            const long n = n0 + nn, k = k0 + kk;
            Bs[kk][nn] = (n < N && k < K) ? B[k * b_sk + n * b_sn] : (REAL)0;
        }
        barrier(CLK_LOCAL_MEM_FENCE);
        for (int kk = 0; kk < TK; ++kk) {
            REAL a[RM], b[RN];
            for (int i = 0; i < RM; ++i) a[i] = As[kk][ty + i * LY];
            for (int j = 0; j < RN; ++j) b[j] = Bs[kk][tx + j * LX];
            for (int i = 0; i < RM; ++i)
                for (int j = 0; j < RN; ++j) acc[i][j] += a[i] * b[j];
        }
        barrier(CLK_LOCAL_MEM_FENCE);
    }
    for (int i = 0; i < RM; ++i) {
        const long m = m0 + ty + i * LY;
        if (m >= M) break;
        for (int j = 0; j < RN; ++j) {
            const long n = n0 + tx + j * LX;
            if (n < N) O[m * o_sm + n * o_sn] = alpha * acc[i][j];
        }
    }
}
