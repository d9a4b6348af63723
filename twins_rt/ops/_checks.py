"""Input validation shared by the public op functions.

Every check names the argument, what was expected and what was given, and raises
``TypeError`` (not a tensor / wrong dtype family) or ``ValueError`` (shape, device,
values). Nothing is broadcast silently.
"""

from __future__ import annotations

import os
from collections.abc import Sequence

import torch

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
    if value not in ("stereo", "flow"):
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


def env_choice(name: str, choices: tuple[str, ...], default: str) -> str:
    """Environment switch ``name``: one of ``choices``, ``default`` when unset; anything else
    raises ``ValueError`` naming the variable, what it takes and what it holds."""
    value = os.environ.get(name, default)
    if value not in choices:
        raise ValueError(f"{name} must be {' or '.join(repr(c) for c in choices)}, got {value!r}")
    return value
