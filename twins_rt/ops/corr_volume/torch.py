"""The torch backend of the correlation volume: the reference (einsum; cuBLAS on CUDA)."""

from __future__ import annotations

import torch

from twins_rt.ops.corr_volume import reference


def forward(f1: torch.Tensor, f2: torch.Tensor, *, mode: str) -> torch.Tensor:
    return reference.corr_volume(f1, f2, mode=mode)
