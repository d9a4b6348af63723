"""Input validation shared by the public op functions.

Every check names the argument, what was expected and what was given, and raises
``TypeError`` (not a tensor / wrong dtype family) or ``ValueError`` (shape, device,
values). Nothing is broadcast silently.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

from twins_rt._names import GEOMETRIES

FLOAT_DTYPES = (torch.float16, torch.bfloat16, torch.float32, torch.float64)


def tensor(name: str, t: object, *, ndim: int | Sequence[int], float_only: bool = True) -> torch.Tensor:
    if not isinstance(t, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(t).__name__}")
    dims = (ndim,) if isinstance(ndim, int) else tuple(ndim)
    if t.dim() not in dims:
        want = " or ".join(str(d) for d in dims)
        raise ValueError(f"{name} must have {want} dimensions, got shape {tuple(t.shape)}")
    if float_only and t.dtype not in FLOAT_DTYPES:
        raise TypeError(f"{name} must be a floating-point tensor, got dtype {t.dtype}")
    return t


def same(names: Sequence[str], tensors: Sequence[torch.Tensor], *, shape: bool = True) -> None:
    first_name, first = names[0], tensors[0]
    for name, t in zip(names[1:], tensors[1:]):
        if t.device != first.device:
            raise ValueError(f"{name} must be on the device of {first_name} ({first.device}), got {t.device}")
        if t.dtype != first.dtype:
            raise TypeError(f"{name} must have the dtype of {first_name} ({first.dtype}), got {t.dtype}")
        if shape and t.shape != first.shape:
            raise ValueError(f"{name} must have the shape of {first_name} {tuple(first.shape)}, got {tuple(t.shape)}")


def mode(value: object) -> str:
    if value not in GEOMETRIES:
        raise ValueError(f"mode must be 'stereo' or 'flow', got {value!r}")
    return value  # type: ignore[return-value]


def non_negative_int(name: str, value: object, *, minimum: int = 0) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise TypeError(f"{name} must be an int, got {type(value).__name__}")
    if value < minimum:
        raise ValueError(f"{name} must be >= {minimum}, got {value}")
    return value


def dim(name: str, t: torch.Tensor, axis: int, expected: int, what: str) -> None:
    if t.shape[axis] != expected:
        raise ValueError(f"{name} must have size {expected} ({what}) in dimension {axis}, "
                         f"got shape {tuple(t.shape)}")


# Size-driving arguments. Of the seven public ops only two scalar arguments decide an output's
# size on their own: ``radius`` (corr_lookup, corr_lookup_fused: ``(2r+1)`` stereo /
# ``(2r+1)**2`` flow channels per level) and ``num_levels`` (corr_pyramid, corr_lookup_fused:
# one level each). Every other size (corr_volume's W*W / (H*W)**2, pairwise's K*(K-1)/2 pairs,
# the weight's O) is the shape of an input tensor the caller already holds.

# RAFT and RAFT-Stereo (and the model's default, ``ModelConfig.corr_radius``) use radius 4:
# the floor keeps it, and any radius up to it, on inputs narrower than 4 positions.
RADIUS_FLOOR = 4


def radius(value: object, *, extent: int, what: str) -> int:
    """``radius`` as an int in ``0 .. max(extent, RADIUS_FLOOR)``.

    ``extent`` is the largest level-0 target size the window slides over (stereo: W, flow:
    max(H, W)). For a coordinate inside level 0, a tap ``|k| >= extent`` reads 0 on every level
    (level ``l`` is ``extent / 2**l`` wide and is sampled at ``x / 2**l + k``), so a larger
    radius only adds channels that are always 0 while its output grows as ``(2r+1)`` (flow:
    ``(2r+1)**2``): ``radius=10**6`` on a 4x6 input asked for gigabytes. Refused at once, naming
    the limit."""
    r = non_negative_int("radius", value)
    limit = max(int(extent), RADIUS_FLOOR)
    if r > limit:
        raise ValueError(f"radius must be <= {limit} (max({what} {extent}, {RADIUS_FLOOR}): a window tap farther "
                         f"than the level-0 target size reads 0 on every level), got {r}")
    return r


def num_levels(value: object, *, sizes: Sequence[int], what: str) -> int:
    """``num_levels`` as an int in ``1 .. 1 + floor(log2(min(sizes)))``: every level halves the
    target ``sizes`` (floor), and a level with an empty dimension has nothing to sample, so
    deeper pyramids are refused (as corr_pyramid always did, now before any pooling runs)."""
    n = non_negative_int("num_levels", value, minimum=1)
    smallest = min(int(s) for s in sizes)
    limit = max(smallest, 1).bit_length()  # levels while the smallest size stays >= 1
    if n > limit:
        raise ValueError(f"num_levels must be <= {limit} ({what} {tuple(int(s) for s in sizes)} is too small for "
                         f"more: pooling by 2 empties it after {limit} levels), got {n}")
    return n
