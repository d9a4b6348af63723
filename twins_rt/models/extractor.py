"""Feature extraction: the paper's alignment of ConvNeXt features to the GRU width (Eq. 2) and
RAFT-Stereo's own encoders (``context="independent"``, the baseline).

Decision: RAFT-Stereo's norms: instance norm in the feature encoder (correlation
features), batch norm in the context encoder.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


class ConvAlign(nn.Sequential):
    """Eq. (2) of the paper: ``ReLU(GroupNorm(Conv1x1(x)))``."""

    def __init__(self, in_dim: int, out_dim: int, groups: int = 8) -> None:
        super().__init__(nn.Conv2d(in_dim, out_dim, 1), nn.GroupNorm(groups, out_dim), nn.ReLU(inplace=True))


def _norm(kind: str, dim: int) -> nn.Module:
    if kind == "batch":
        return nn.BatchNorm2d(dim)
    if kind == "instance":
        return nn.InstanceNorm2d(dim)
    if kind == "group":
        return nn.GroupNorm(dim // 8, dim)
    raise ValueError(f"norm must be 'batch', 'instance' or 'group', got {kind!r}")


class ResidualBlock(nn.Module):
    def __init__(self, in_dim: int, dim: int, norm: str, stride: int = 1) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(in_dim, dim, 3, padding=1, stride=stride)
        self.conv2 = nn.Conv2d(dim, dim, 3, padding=1)
        self.norm1, self.norm2 = _norm(norm, dim), _norm(norm, dim)
        self.down = None
        if stride != 1 or in_dim != dim:
            self.down = nn.Sequential(nn.Conv2d(in_dim, dim, 1, stride=stride), _norm(norm, dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = F.relu(self.norm1(self.conv1(x)))
        y = F.relu(self.norm2(self.conv2(y)))
        return F.relu((x if self.down is None else self.down(x)) + y)


def _layer(in_dim: int, dim: int, norm: str, stride: int) -> nn.Sequential:
    return nn.Sequential(ResidualBlock(in_dim, dim, norm, stride), ResidualBlock(dim, dim, norm, 1))


class FeatureEncoder(nn.Module):
    """RAFT-Stereo's ``BasicEncoder`` (instance norm, stride 4, 256 channels): correlation features."""

    def __init__(self, out_dim: int = 256, norm: str = "instance") -> None:
        super().__init__()
        self.stem = nn.Sequential(nn.Conv2d(3, 64, 7, padding=3), _norm(norm, 64), nn.ReLU(inplace=True))
        self.layers = nn.Sequential(_layer(64, 64, norm, 1), _layer(64, 96, norm, 2), _layer(96, 128, norm, 2))
        self.out = nn.Conv2d(128, out_dim, 1)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        return self.out(self.layers(self.stem(2 * images - 1)))


class ContextEncoder(nn.Module):
    """RAFT-Stereo's ``MultiBasicEncoder`` (batch norm): (hidden, context) at strides 4, 8, 16."""

    def __init__(self, dim: int = 128, norm: str = "batch") -> None:
        super().__init__()
        self.stem = nn.Sequential(nn.Conv2d(3, 64, 7, padding=3), _norm(norm, 64), nn.ReLU(inplace=True))
        self.trunk = nn.Sequential(_layer(64, 64, norm, 1), _layer(64, 96, norm, 2), _layer(96, 128, norm, 2))
        self.down08 = _layer(128, 128, norm, 2)
        self.down16 = _layer(128, 128, norm, 2)
        self.heads = nn.ModuleList()
        for level in range(3):
            pair = nn.ModuleList()
            for _ in range(2):  # hidden, context
                if level < 2:
                    pair.append(nn.Sequential(ResidualBlock(128, 128, norm), nn.Conv2d(128, dim, 3, padding=1)))
                else:
                    pair.append(nn.Conv2d(128, dim, 3, padding=1))
            self.heads.append(pair)

    def forward(self, images: torch.Tensor) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
        x04 = self.trunk(self.stem(2 * images - 1))
        x08 = self.down08(x04)
        x16 = self.down16(x08)
        hidden, context = [], []
        for x, (hh, ch) in zip((x04, x08, x16), self.heads):
            hidden.append(torch.tanh(hh(x)))
            context.append(F.relu(ch(x)))
        return hidden, context
