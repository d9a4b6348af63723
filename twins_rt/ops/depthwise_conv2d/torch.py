"""The torch backend of the depthwise convolution: the reference (``F.conv2d``; cuDNN on CUDA)."""

from __future__ import annotations

import torch

from twins_rt.ops.depthwise_conv2d import reference


def forward(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None) -> torch.Tensor:
    return reference.depthwise_conv2d(x, weight, bias)
