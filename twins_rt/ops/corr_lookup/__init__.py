"""Pyramid lookup: ``corr_lookup(pyramid, coords, radius, *, mode, backend=None)``.

See ``../shared/spec/ops.md`` section 3. ``coords`` is treated as a constant and gets no
gradient: the refinement loop detaches the coordinates every iteration, as RAFT-Stereo
does. Gradients flow to every pyramid level.

Non-finite and huge coordinates (one policy for every lookup op, backend and direction;
the torch reference defines it, ``tests/test_nonfinite.py`` checks it):

- a finite position, however large (``3e9``, ``-3e9``, ``1e30``, the dtype's max), is
  outside every level: its samples are 0 and it passes no gradient;
- NaN or +-Inf in ``x`` (flow: in ``x`` or ``y``) makes every output channel of that pixel
  NaN (the weight ``p - floor(p)`` is NaN and NaN * 0 = NaN), so a diverged model's NaN
  shows rather than turning into plausible zeros; the pixel passes no gradient (0, not NaN)
  to the levels (to ``f1`` / ``f2`` in the fused op);
- ``floor(p)`` is clamped before any float -> int conversion in every kernel, so no
  coordinate can index out of bounds.

A level with an empty target dimension (``W_l = 0``, flow also ``H_l = 0``) is refused
with ``ValueError`` by every backend, as ``corr_pyramid`` refuses to build one.

This file never names the library ``torch``: the package's ``torch`` attribute is its torch
backend module once that is imported (see ``corr_volume``).
"""

from __future__ import annotations

from torch import Tensor, float16, float32, bfloat16
from torch import dtype as DType

from twins_rt.ops import _cases, _checks
from twins_rt.ops._spec import Case, OpSpec, register
from twins_rt.ops._wiring import KernelCall, dispatch
from twins_rt.ops.corr_lookup import reference


def check_coords_dtype(coords: Tensor, dtype: DType, what: str, *, name: str = "coords") -> None:
    """``coords`` (called ``name`` in the message) has ``dtype`` or, for half-precision
    features, float32.

    Decision (the spec is silent): positions in float16 have a spacing of 0.25 px above 256
    (KITTI's stride-4 width is 312), so float32 coordinates are accepted with float16 /
    bfloat16 features and sampled in float32; any other mix is refused.
    """
    if coords.dtype == dtype or (coords.dtype == float32 and dtype in (float16, bfloat16)):
        return
    raise TypeError(f"{name} must have the dtype of {what} ({dtype}) or float32 for half-precision {what}, "
                    f"got {coords.dtype}")


def check_pyramid(pyramid: object, coords: Tensor, mode: str) -> list[Tensor]:
    """Validate a pyramid against ``coords``; returns the levels as a list."""
    if isinstance(pyramid, Tensor) or not isinstance(pyramid, (list, tuple)) or not pyramid:
        raise TypeError(f"pyramid must be a non-empty list of tensors, got {type(pyramid).__name__}")
    levels = list(pyramid)
    ndim = 4 if mode == "stereo" else 5
    b, _, h, w = coords.shape
    for i, v in enumerate(levels):
        _checks.tensor(f"pyramid[{i}]", v, ndim=ndim)
        _checks.same(("pyramid[0]", f"pyramid[{i}]"), (levels[0], v), shape=False)
        if tuple(v.shape[:3]) != (b, h, w):
            raise ValueError(f"pyramid[{i}] must start with (B, H, W) = {(b, h, w)} of coords, "
                             f"got shape {tuple(v.shape)}")
    if coords.device != levels[0].device:
        raise ValueError(f"coords must be on the device of the pyramid ({levels[0].device}), got {coords.device}")
    check_coords_dtype(coords, levels[0].dtype, "the pyramid")
    return levels


def corr_lookup(pyramid: list[Tensor], coords: Tensor, radius: int, *, mode: str,
                backend: str | None = None) -> Tensor:
    """Sample every pyramid level around ``coords``.

    Args:
        pyramid: levels from :func:`corr_pyramid`: stereo ``(B, H, W, W_l)``, flow
            ``(B, H, W, H_l, W_l)``.
        coords: stereo ``(B, 1, H, W)`` target x at level 0; flow ``(B, 2, H, W)`` target
            ``(x, y)``. A constant: no gradient flows to it.
        radius: window half-size ``0 <= r <= max(level-0 target size, 4)`` (stereo ``W_0``,
            flow ``max(H_0, W_0)``): a farther tap reads 0 on every level for a coordinate
            inside level 0, and the output grows with ``r``; 4 (RAFT's radius) is always
            accepted. A larger radius raises ``ValueError`` naming the limit.
        mode: ``"stereo"`` or ``"flow"``.

    Returns ``(B, L*(2r+1), H, W)`` (stereo) or ``(B, L*(2r+1)**2, H, W)`` (flow); channel
    ``l*(2r+1) + (k+r)``, resp. ``l*(2r+1)**2 + (dy+r)*(2r+1) + (dx+r)``. Samples are
    linear / bilinear with zeros outside ``[0, W_l-1]`` (x ``[0, H_l-1]``).
    """
    _checks.mode(mode)
    _checks.tensor("coords", coords, ndim=4)
    _checks.dim("coords", coords, 1, 1 if mode == "stereo" else 2, f"{mode} coordinates")
    _checks.non_negative_int("radius", radius)
    levels = check_pyramid(pyramid, coords, mode)
    _checks.radius(radius, extent=max(levels[0].shape[3:]), what="level-0 target size")
    return dispatch("corr_lookup", backend, device=coords.device, dtype=coords.dtype,
                    features=dict(mode=mode, radius=radius, num_levels=len(levels)),
                    call=lambda _backend: KernelCall((coords.detach(), *levels), dict(radius=radius, mode=mode)))


def lookup_shape(coords: Tensor, levels: int, *, radius: int, mode: str) -> tuple[int, ...]:
    """The output shape of a lookup of ``levels`` levels around ``coords``."""
    b, _, h, w = coords.shape
    win = 2 * radius + 1
    return (b, levels * (win if mode == "stereo" else win ** 2), h, w)


def _fake(coords: Tensor, *levels: Tensor, radius: int, mode: str) -> Tensor:
    return levels[0].new_empty(lookup_shape(coords, len(levels), radius=radius, mode=mode))


def _level_shapes(mode: str, h: int, w: int, levels: int) -> list[tuple[int, ...]]:
    out, hh, ww = [], h, w
    for _ in range(levels):
        out.append((ww,) if mode == "stereo" else (hh, ww))
        hh, ww = hh // 2, ww // 2
    return out


def _case(mode: str, b: int, h: int, w: int, levels: int, radius: int) -> Case:
    def build(gen, device, dtype):
        inputs = {f"level{i}": _cases.rand(gen, (b, h, w, *s), device, dtype)
                  for i, s in enumerate(_level_shapes(mode, h, w, levels))}
        inputs["coords"] = _cases.make_coords(gen, b, h, w, mode=mode, radius=radius, device=device, dtype=dtype)
        return inputs

    def call(x, be, fn=corr_lookup):
        pyramid = [x[f"level{i}"] for i in range(levels)]
        return fn(pyramid, x["coords"], radius, mode=mode, backend=be)

    return Case("corr_lookup", f"{mode}-B{b}-H{h}-W{w}-L{levels}-r{radius}", build, call,
                tuple(f"level{i}" for i in range(levels)), lambda x: call(x, None, reference.corr_lookup))


SPEC = register(OpSpec(
    name="corr_lookup", package=__name__, function=corr_lookup, reference=reference.corr_lookup, fake=_fake,
    cases={
        "gradcheck": lambda: [_case("stereo", 2, 2, 7, 2, 1), _case("flow", 1, 3, 5, 2, 1)],
        "test": lambda: [_case("stereo", 2, 3, 13, 3, 4), _case("stereo", 1, 4, 7, 1, 0),
                         _case("stereo", 2, 5, 16, 3, 1), _case("flow", 2, 5, 7, 1, 0),
                         _case("flow", 1, 6, 9, 3, 4), _case("flow", 2, 8, 8, 2, 2)],
    },
    # not benchmarked alone, so Warp's gather kernels stay first; in the whole Tiny model (tune,
    # H100, benchmarks/results/h100-2026-12-16-session2/part2) warp 18.43 ms vs torch 20.48 ms
    auto_priority={"cuda": ("warp", "torch")},
    tune_rank=2,
))
