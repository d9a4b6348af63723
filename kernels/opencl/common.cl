/* Shared prelude of every twins_rt OpenCL program (prepended by _opencl_runtime).

   Build options set REAL to float or double (-D REAL=double -D REAL_IS_DOUBLE=1).
   Conventions of every kernel in kernels/opencl/:
   - tensors are contiguous, row-major, in the layout their launcher documents;
   - every integer scalar argument is a `long`, every floating scalar a `REAL`
     (the launcher converts Python ints / floats accordingly);
   - 1-D kernels (KERNEL_1D) run over a flattened index space rounded up to the
     work-group size WG1D (a build option): they start with `if (gid >= total) return;`.
*/
#ifdef REAL_IS_DOUBLE
#pragma OPENCL EXTENSION cl_khr_fp64 : enable
#endif

#ifndef REAL
#error "REAL must be defined (-D REAL=float or -D REAL=double)"
#endif
#ifndef WG1D
#error "WG1D (the work-group size of 1-D kernels) must be defined"
#endif

/* every 1-D kernel: the launcher always uses local size (WG1D, 1, 1) */
#define KERNEL_1D __kernel __attribute__((reqd_work_group_size(WG1D, 1, 1)))

/* floor(p) as an integer clamped to [lo, hi], and the fractional part p - floor(p).
   Callers pass bounds outside the valid index range, so a clamped (far-away or
   non-finite) position still reads as outside and never overflows an int. This is the
   only float -> int conversion of a position in the lookup kernels.
   Non-finite policy (the torch reference's): NaN clamps to lo, +-Inf to hi / lo; the
   fraction stays p - floor(p), NaN for NaN and +-Inf, so the sample is NaN * 0 = NaN.
   NaN is tested explicitly rather than through fmin/fmax, whose NaN handling is lost
   under -cl-finite-math-only / fast-relaxed-math. */
long floor_clamped(REAL p, long lo, long hi, REAL *frac)
{
    const REAL f = floor(p);
    *frac = p - f;
    if (f >= (REAL)lo && f <= (REAL)hi) return (long)f;
    return (f > (REAL)hi) ? hi : lo;  /* below lo, or NaN (every comparison is false) */
}

/* out[i] = sum_{c < nchunks} partial[c * n + i]: the deterministic second pass of every
   kernel that writes per-chunk partial sums (fixed order over chunks). */
KERNEL_1D void sum_chunks(__global const REAL *partial, __global REAL *out, long n, long nchunks)
{
    long i = get_global_id(0);
    if (i >= n) return;
    REAL s = 0;
    for (long c = 0; c < nchunks; ++c) s += partial[c * n + i];
    out[i] = s;
}
