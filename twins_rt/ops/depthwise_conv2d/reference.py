"""Pure-PyTorch reference of the channels-last depthwise convolution: ``F.conv2d`` with
``groups = C``, stride 1 and zero padding ``K // 2``, on the NCHW view of the input."""

from __future__ import annotations

import torch
import torch.nn.functional as F


def depthwise_conv2d(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None = None, *,
                     backend: str | None = None) -> torch.Tensor:
    """x (N, H, W, C), weight (C, 1, K, K), bias (C,) or None -> (N, H, W, C) (a view)."""
    k = weight.shape[-1]
    out = F.conv2d(x.permute(0, 3, 1, 2), weight, bias, padding=k // 2, groups=x.shape[-1])
    return out.permute(0, 2, 3, 1)
