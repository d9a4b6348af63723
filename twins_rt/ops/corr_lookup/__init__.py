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
"""

from __future__ import annotations

import torch

from twins_rt.ops import _checks
from twins_rt.ops._wiring import KernelCall, dispatch
from twins_rt.ops.corr_lookup import reference


def check_coords_dtype(coords: torch.Tensor, dtype: torch.dtype, what: str) -> None:
    """``coords`` has ``dtype`` or, for half-precision features, float32.

    Decision (the spec is silent): positions in float16 have a spacing of 0.25 px above 256
    (KITTI's stride-4 width is 312), so float32 coordinates are accepted with float16 /
    bfloat16 features and sampled in float32; any other mix is refused.
    """
    if coords.dtype == dtype or (coords.dtype == torch.float32 and dtype in (torch.float16, torch.bfloat16)):
        return
    raise TypeError(f"coords must have the dtype of {what} ({dtype}) or float32 for half-precision {what}, "
                    f"got {coords.dtype}")


def check_pyramid(pyramid: object, coords: torch.Tensor, mode: str) -> list[torch.Tensor]:
    """Validate a pyramid against ``coords``; returns the levels as a list."""
    if isinstance(pyramid, torch.Tensor) or not isinstance(pyramid, (list, tuple)) or not pyramid:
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


def corr_lookup(pyramid: list[torch.Tensor], coords: torch.Tensor, radius: int, *, mode: str,
                backend: str | None = None) -> torch.Tensor:
    """Sample every pyramid level around ``coords``.

    Args:
        pyramid: levels from :func:`corr_pyramid`: stereo ``(B, H, W, W_l)``, flow
            ``(B, H, W, H_l, W_l)``.
        coords: stereo ``(B, 1, H, W)`` target x at level 0; flow ``(B, 2, H, W)`` target
            ``(x, y)``. A constant: no gradient flows to it.
        radius: window half-size ``r >= 0``.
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
    return dispatch("corr_lookup", backend, device=coords.device, dtype=coords.dtype,
                    features=dict(mode=mode, radius=radius, num_levels=len(levels)),
                    reference=lambda: reference.corr_lookup(levels, coords, radius, mode=mode),
                    kernel=lambda _backend: KernelCall((coords.detach(), *levels), dict(radius=radius, mode=mode)))
