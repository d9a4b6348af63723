"""The torch backend of the pairwise differences: the reference (one gather, autograd by torch)."""

from __future__ import annotations

import torch

from twins_rt.ops.pairwise_sqdiff import reference


def forward(preds: torch.Tensor) -> torch.Tensor:
    return reference.pairwise_sqdiff(preds)
