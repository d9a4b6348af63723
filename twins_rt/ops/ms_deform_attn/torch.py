"""The torch backend of deformable attention sampling: the reference (``grid_sample`` per level)."""

from __future__ import annotations

import torch

from twins_rt.ops.ms_deform_attn import reference


def forward(value: torch.Tensor, locations: torch.Tensor, weights: torch.Tensor, *,
            shapes: list[list[int]]) -> torch.Tensor:
    return reference.ms_deform_attn(value, locations, weights, shapes=tuple((h, w) for h, w in shapes))
