"""The torch backend of the pyramid lookup: the reference (explicit gathers, autograd by torch)."""

from __future__ import annotations

import torch

from twins_rt.ops.corr_lookup import reference


def forward(coords: torch.Tensor, *levels: torch.Tensor, radius: int, mode: str) -> torch.Tensor:
    return reference.corr_lookup(list(levels), coords, radius, mode=mode)
