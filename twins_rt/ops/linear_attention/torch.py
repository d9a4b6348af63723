"""The torch backend of linear attention: the reference (einsums; float32 inside for half inputs)."""

from __future__ import annotations

import torch

from twins_rt.ops.linear_attention import reference


def forward(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, *, eps: float) -> torch.Tensor:
    return reference.linear_attention(q, k, v, eps=eps)
