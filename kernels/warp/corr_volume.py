"""Batched tiled GEMMs for the correlation volume and its gradients (plain Warp).

All operands are 4-D ``(B, H, rows, cols)`` arrays with arbitrary strides (torch views),
so the stereo volume (one ``W x W`` product per image row) and the flow volume
(``H = 1``, one ``HW x HW`` product per image) share the kernels. Launch with
a tiled launch over ``(B*H, ceil(M/TILE_M), ceil(N/TILE_N))``: one block per
``TILE_M x TILE_N`` output tile, looping over the reduction in ``TILE_K`` steps through
shared-memory tiles (``tile_matmul``: cuBLASDx on CUDA when available, scalar on the CPU).
Out-of-range tile parts are zero-filled on load and skipped on store.
Accumulation is in ``type(scale)`` (float32 for float16/float32, float64 for float64).
"""

from __future__ import annotations

from typing import Any

import warp as wp

from twins_rt._kernel_loader import warp_module

_c = warp_module("common")

TILE_M = wp.constant(64)
TILE_N = wp.constant(64)
TILE_K = wp.constant(32)


@wp.kernel(enable_backward=False)
def gemm_tn(a: wp.array4d(dtype=Any), b: wp.array4d(dtype=Any), c: wp.array4d(dtype=Any), scale: Any):
    """``c[p,q] = scale * a[p,q]^T @ b[p,q]``; a ``(B,H,K,M)``, b ``(B,H,K,N)``, c ``(B,H,M,N)``."""
    bh, i, j = wp.tid()
    nh = a.shape[1]
    ab = a[bh // nh, bh % nh]
    bb = b[bh // nh, bh % nh]
    acc = wp.tile_zeros(shape=(TILE_M, TILE_N), dtype=type(scale))
    steps = (ab.shape[0] + TILE_K - 1) // TILE_K
    for k in range(steps):
        at = wp.tile_load(ab, shape=(TILE_K, TILE_M), offset=(k * TILE_K, i * TILE_M))
        bt = wp.tile_load(bb, shape=(TILE_K, TILE_N), offset=(k * TILE_K, j * TILE_N))
        wp.tile_matmul(wp.tile_transpose(at), bt, acc)
    wp.tile_store(c[bh // nh, bh % nh], wp.tile_astype(acc * scale, c.dtype), offset=(i * TILE_M, j * TILE_N))


@wp.kernel(enable_backward=False)
def gemm_nt(a: wp.array4d(dtype=Any), b: wp.array4d(dtype=Any), c: wp.array4d(dtype=Any), scale: Any):
    """``c[p,q] = scale * a[p,q] @ b[p,q]^T``; a ``(B,H,M,K)``, b ``(B,H,N,K)``, c ``(B,H,M,N)``."""
    bh, i, j = wp.tid()
    nh = a.shape[1]
    ab = a[bh // nh, bh % nh]
    bb = b[bh // nh, bh % nh]
    acc = wp.tile_zeros(shape=(TILE_M, TILE_N), dtype=type(scale))
    steps = (ab.shape[1] + TILE_K - 1) // TILE_K
    for k in range(steps):
        at = wp.tile_load(ab, shape=(TILE_M, TILE_K), offset=(i * TILE_M, k * TILE_K))
        bt = wp.tile_load(bb, shape=(TILE_N, TILE_K), offset=(j * TILE_N, k * TILE_K))
        wp.tile_matmul(at, wp.tile_transpose(bt), acc)
    wp.tile_store(c[bh // nh, bh % nh], wp.tile_astype(acc * scale, c.dtype), offset=(i * TILE_M, j * TILE_N))


@wp.kernel(enable_backward=False)
def gemm_nn(a: wp.array4d(dtype=Any), b: wp.array4d(dtype=Any), c: wp.array4d(dtype=Any), scale: Any):
    """``c[p,q] = scale * a[p,q] @ b[p,q]``; a ``(B,H,M,K)``, b ``(B,H,K,N)``, c ``(B,H,M,N)``."""
    bh, i, j = wp.tid()
    nh = a.shape[1]
    ab = a[bh // nh, bh % nh]
    bb = b[bh // nh, bh % nh]
    acc = wp.tile_zeros(shape=(TILE_M, TILE_N), dtype=type(scale))
    steps = (ab.shape[1] + TILE_K - 1) // TILE_K
    for k in range(steps):
        at = wp.tile_load(ab, shape=(TILE_M, TILE_K), offset=(i * TILE_M, k * TILE_K))
        bt = wp.tile_load(bb, shape=(TILE_K, TILE_N), offset=(k * TILE_K, j * TILE_N))
        wp.tile_matmul(at, bt, acc)
    wp.tile_store(c[bh // nh, bh % nh], wp.tile_astype(acc * scale, c.dtype), offset=(i * TILE_M, j * TILE_N))


def _types(io, acc):
    arr = wp.array4d(dtype=io)
    return {"a": arr, "b": arr, "c": arr, "scale": acc}


for _k in (gemm_tn, gemm_nt, gemm_nn):
    _c.overload_all(_k, _types)
