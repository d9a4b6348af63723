"""Shared Warp helpers for the twins_rt kernel modules (plain Warp, no torch).

Precision convention of every generic kernel: arrays carry the I/O dtype (float16,
float32 or float64) and a scalar argument (``scale`` or ``eps``) carries the ACCUMULATOR
dtype: float32 for float16/float32 I/O, float64 for float64 I/O. Kernels accumulate in
``type(scale)`` and convert on store. :func:`overload_all` instantiates each kernel for
those three pairs at import, so a module compiles once (not once per dtype on first use).
"""

from __future__ import annotations

from typing import Any, Callable

import warp as wp

# (I/O dtype, accumulator dtype) pairs every generic kernel is instantiated for.
DTYPE_PAIRS = ((wp.float16, wp.float32), (wp.float32, wp.float32), (wp.float64, wp.float64))


def overload_all(kernel: wp.Kernel, types: Callable[[Any, Any], dict[str, Any]]) -> wp.Kernel:
    """``wp.overload(kernel, types(io, acc))`` for every pair of :data:`DTYPE_PAIRS`."""
    for io, acc in DTYPE_PAIRS:
        wp.overload(kernel, types(io, acc))
    return kernel


@wp.func
def floor_clamped(x: Any, far: int):
    """``int(floor(x))`` clamped to ``[-far, far]``; NaN gives ``-far``.

    The one float -> int conversion of every lookup kernel: a non-finite or huge position
    (``int(3e9)`` overflows int32, ``int(nan)`` is undefined) never becomes an index.
    Callers pass ``far = size + radius + 4`` so a clamped position's taps all fall outside
    the level (they read 0 and take no gradient). The fractional weight stays
    ``x - floor(x)``, NaN for a NaN or infinite ``x``, as in the torch reference.
    """
    f = wp.floor(x)
    if f >= type(x)(-far) and f <= type(x)(far):
        return int(f)
    if f > type(x)(far):
        return far
    return -far  # below -far, or NaN (every comparison with NaN is false)


@wp.func
def phi(x: Any):
    """``elu(x) + 1``."""
    if x > type(x)(0.0):
        return x + type(x)(1.0)
    return wp.exp(x)


@wp.func
def phi_sel(x: Any):
    """``phi`` without a branch: ``exp(x)`` is always computed and selected away where ``x > 0``
    (an infinite ``exp`` included), so a warp whose lanes differ in sign does not diverge around
    the exponential (sm_90: ``phi``'s branch is a convergence barrier pair a value)."""
    return wp.where(x > type(x)(0.0), x + type(x)(1.0), wp.exp(x))


@wp.func
def dphi(x: Any):
    """Derivative of ``elu(x) + 1``: 1 for x > 0, exp(x) otherwise."""
    if x > type(x)(0.0):
        return type(x)(1.0)
    return wp.exp(x)
