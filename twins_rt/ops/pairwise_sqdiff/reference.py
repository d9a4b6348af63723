"""Pure-PyTorch references of the pairwise iteration differences."""

from __future__ import annotations

import torch
import torch.nn.functional as F


def pair_indices(k: int, device: torch.device | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """``(i, j)`` with ``i < j`` in lexicographic order ``(0,1), (0,2), ..., (1,2), ...``."""
    ij = torch.triu_indices(k, k, offset=1, device=device)
    return ij[0], ij[1]


def pairwise_sqdiff(preds: torch.Tensor, *, backend: str | None = None) -> torch.Tensor:
    """``(K, B, D, H, W)`` -> ``(B, P*D, H, W)``, channel ``p*D + d`` = ``(preds[i] - preds[j])**2``."""
    k, b, d, h, w = preds.shape
    i, j = pair_indices(k, preds.device)
    diff = (preds[i] - preds[j]) ** 2  # (P, B, D, H, W)
    return diff.permute(1, 0, 2, 3, 4).reshape(b, i.numel() * d, h, w)


def pairwise_sqdiff_linear(preds: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None = None,
                           *, backend: str | None = None) -> torch.Tensor:
    """1x1 convolution of :func:`pairwise_sqdiff` (materialises the ``P*D`` channels)."""
    return F.conv2d(pairwise_sqdiff(preds), weight[:, :, None, None], bias)
