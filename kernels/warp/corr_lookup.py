"""Pyramid lookup kernels (plain Warp): forward gather and deterministic backward.

Levels are 4-D: stereo ``(B, H, W, W_l)``; flow ``(B, H*W, H_l, W_l)`` (the launcher
flattens the source pixel). ``coords`` is ``(B, 1|2, H, W)``; the sample at level ``l``,
offset ``k`` is taken at ``x/2**l + k`` decomposed as ``i0 = floor(x/2**l) + k``,
``a = x/2**l - floor(x/2**l)`` (the same fractional weight for every offset; equal to the
spec's ``floor(x/2**l + k)`` up to rounding, and interpolation is continuous there).

- ``*_fwd``: one thread per output element ``(b, channel, h, w)`` for a group of up to
  four levels (``v0..v3``; unused slots repeat ``v0``), launch ``(B, nl*per_level, H, W)``.
- ``*_bwd``: one thread per element of ONE level's gradient, gathering the (at most 2 /
  4) window taps that read it: no atomics, deterministic, every element written.
Accumulation in ``type(scale)`` where ``scale = 2**-level0``.

Non-finite policy (the torch reference's, see ``corr_lookup``): ``floor(x)`` becomes an
index only through ``common.floor_clamped`` (clamped to ``+-(W_l + r + 4)``, NaN to the
low end), so no position can index out of bounds; a clamped position's taps are all
outside the level. Outside taps read 0 and are still multiplied by their weight, so a
NaN weight (``x`` NaN or +-Inf: ``a = x - floor(x)`` is NaN) gives NaN, and a huge finite
``x`` gives 0. The backward finds no tap of a clamped position: it contributes 0.
"""

from __future__ import annotations

from typing import Any

import warp as wp

from twins_rt._kernel_loader import warp_module

_c = warp_module("common")


@wp.func
def _tap_stereo(v: wp.array4d(dtype=Any), b: int, h: int, w: int, i: int, wt: Any):
    """``wt * v[b, h, w, i]``, ``wt * 0`` outside (a NaN weight stays NaN, as in the reference).
    The read is at a clamped position and a select drops it outside: no branch between a
    sample's reads, so they are in flight together (``corr_lookup`` refuses empty levels)."""
    inside = i >= 0 and i < v.shape[3]
    x = type(wt)(v[b, h, w, wp.clamp(i, 0, v.shape[3] - 1)])
    return wt * wp.where(inside, x, type(wt)(0.0))


@wp.func
def _sample_stereo(v: wp.array4d(dtype=Any), b: int, h: int, w: int, x: Any, k: int, radius: int):
    a = x - wp.floor(x)
    i0 = _c.floor_clamped(x, v.shape[3] + radius + 4) + k
    one = type(x)(1.0)
    return _tap_stereo(v, b, h, w, i0, one - a) + _tap_stereo(v, b, h, w, i0 + 1, a)


@wp.kernel(enable_backward=False)
def stereo_fwd(coords: wp.array4d(dtype=Any), v0: wp.array4d(dtype=Any), v1: wp.array4d(dtype=Any),
               v2: wp.array4d(dtype=Any), v3: wp.array4d(dtype=Any), out: wp.array4d(dtype=Any),
               radius: int, ch0: int, scale: Any):
    """out[b, ch0 + l*(2r+1) + k + r, h, w] for the levels of this group (l = 0..3)."""
    b, ch, h, w = wp.tid()
    n = 2 * radius + 1
    l = ch // n
    k = ch - l * n - radius
    s = scale
    for _ in range(l):
        s = s * type(scale)(0.5)
    x = type(scale)(coords[b, 0, h, w]) * s
    val = type(scale)(0.0)
    if l == 0:
        val = _sample_stereo(v0, b, h, w, x, k, radius)
    elif l == 1:
        val = _sample_stereo(v1, b, h, w, x, k, radius)
    elif l == 2:
        val = _sample_stereo(v2, b, h, w, x, k, radius)
    else:
        val = _sample_stereo(v3, b, h, w, x, k, radius)
    out[b, ch0 + ch, h, w] = out.dtype(val)


@wp.kernel(enable_backward=False)
def stereo_bwd(coords: wp.array4d(dtype=Any), grad: wp.array4d(dtype=Any), gv: wp.array4d(dtype=Any),
               radius: int, ch0: int, scale: Any):
    """gv[b,h,w,j] (one level, ``scale = 2**-l``) from grad channels ``ch0 .. ch0+2r``."""
    b, h, w, j = wp.tid()
    x = type(scale)(coords[b, 0, h, w]) * scale
    a = x - wp.floor(x)
    t = j - _c.floor_clamped(x, gv.shape[3] + radius + 4)
    acc = type(scale)(0.0)
    if t >= -radius and t <= radius:
        acc += (type(scale)(1.0) - a) * type(scale)(grad[b, ch0 + t + radius, h, w])
    if t - 1 >= -radius and t - 1 <= radius:
        acc += a * type(scale)(grad[b, ch0 + t - 1 + radius, h, w])
    gv[b, h, w, j] = gv.dtype(acc)


@wp.func
def _tap_flow(v: wp.array4d(dtype=Any), b: int, p: int, y: int, x: int, wt: Any):
    """As :func:`_tap_stereo`, at ``(y, x)`` of level map ``p``."""
    inside = x >= 0 and x < v.shape[3] and y >= 0 and y < v.shape[2]
    val = type(wt)(v[b, p, wp.clamp(y, 0, v.shape[2] - 1), wp.clamp(x, 0, v.shape[3] - 1)])
    return wt * wp.where(inside, val, type(wt)(0.0))


@wp.func
def _sample_flow(v: wp.array4d(dtype=Any), b: int, p: int, x: Any, y: Any, dx: int, dy: int, radius: int):
    ax = x - wp.floor(x)
    ay = y - wp.floor(y)
    x0 = _c.floor_clamped(x, v.shape[3] + radius + 4) + dx
    y0 = _c.floor_clamped(y, v.shape[2] + radius + 4) + dy
    one = type(x)(1.0)
    top = _tap_flow(v, b, p, y0, x0, (one - ay) * (one - ax)) + _tap_flow(v, b, p, y0, x0 + 1, (one - ay) * ax)
    bot = _tap_flow(v, b, p, y0 + 1, x0, ay * (one - ax)) + _tap_flow(v, b, p, y0 + 1, x0 + 1, ay * ax)
    return top + bot


@wp.kernel(enable_backward=False)
def flow_fwd(coords: wp.array4d(dtype=Any), v0: wp.array4d(dtype=Any), v1: wp.array4d(dtype=Any),
             v2: wp.array4d(dtype=Any), v3: wp.array4d(dtype=Any), out: wp.array4d(dtype=Any),
             radius: int, ch0: int, scale: Any):
    """out[b, ch0 + l*(2r+1)**2 + (dy+r)*(2r+1) + dx+r, h, w] for this group's levels."""
    b, ch, h, w = wp.tid()
    n = 2 * radius + 1
    l = ch // (n * n)
    rem = ch - l * n * n
    dy = rem // n - radius
    dx = rem - (rem // n) * n - radius
    s = scale
    for _ in range(l):
        s = s * type(scale)(0.5)
    x = type(scale)(coords[b, 0, h, w]) * s
    y = type(scale)(coords[b, 1, h, w]) * s
    p = h * out.shape[3] + w
    val = type(scale)(0.0)
    if l == 0:
        val = _sample_flow(v0, b, p, x, y, dx, dy, radius)
    elif l == 1:
        val = _sample_flow(v1, b, p, x, y, dx, dy, radius)
    elif l == 2:
        val = _sample_flow(v2, b, p, x, y, dx, dy, radius)
    else:
        val = _sample_flow(v3, b, p, x, y, dx, dy, radius)
    out[b, ch0 + ch, h, w] = out.dtype(val)


@wp.func
def _wsel(t: int, d: int, a: Any):
    """Weight of corner ``t - d`` (0: ``1 - a``, 1: ``a``)."""
    if t == d:
        return type(a)(1.0) - a
    return a


@wp.kernel(enable_backward=False)
def flow_bwd(coords: wp.array4d(dtype=Any), grad: wp.array4d(dtype=Any), gv: wp.array4d(dtype=Any),
             width: int, radius: int, ch0: int, scale: Any):
    """gv[b, h*W+w, yy, xx] of one level (``scale = 2**-l``) from grad channels at ``ch0``."""
    b, p, yy, xx = wp.tid()
    h = p // width
    w = p - h * width
    x = type(scale)(coords[b, 0, h, w]) * scale
    y = type(scale)(coords[b, 1, h, w]) * scale
    ax = x - wp.floor(x)
    ay = y - wp.floor(y)
    tx = xx - _c.floor_clamped(x, gv.shape[3] + radius + 4)
    ty = yy - _c.floor_clamped(y, gv.shape[2] + radius + 4)
    n = 2 * radius + 1
    acc = type(scale)(0.0)
    for i in range(2):
        dy = ty - i
        if dy >= -radius and dy <= radius:
            wy = _wsel(ty, dy, ay)
            for j in range(2):
                dx = tx - j
                if dx >= -radius and dx <= radius:
                    g = type(scale)(grad[b, ch0 + (dy + radius) * n + dx + radius, h, w])
                    acc += wy * _wsel(tx, dx, ax) * g
    gv[b, p, yy, xx] = gv.dtype(acc)


def _fwd_types(io, acc):
    a = wp.array4d(dtype=io)
    return {"coords": wp.array4d(dtype=acc), "v0": a, "v1": a, "v2": a, "v3": a, "out": a, "radius": int, "ch0": int,
            "scale": acc}


def _bwd_types(io, acc):
    a = wp.array4d(dtype=io)
    return {"coords": wp.array4d(dtype=acc), "grad": a, "gv": a, "scale": acc}


for _k in (stereo_fwd, flow_fwd):
    _c.overload_all(_k, _fwd_types)
for _k in (stereo_bwd, flow_bwd):
    _c.overload_all(_k, _bwd_types)
