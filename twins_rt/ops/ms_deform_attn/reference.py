"""Pure-PyTorch reference of multi-scale deformable attention sampling (Deformable DETR's
``ms_deform_attn_core_pytorch``, as Mask2Former's pixel decoder uses it)."""

from __future__ import annotations

import torch
import torch.nn.functional as F


def ms_deform_attn(value: torch.Tensor, locations: torch.Tensor, weights: torch.Tensor, *,
                   shapes: tuple[tuple[int, int], ...], backend: str | None = None) -> torch.Tensor:
    """value (N, S, M, D), locations (N, Q, M, L, P, 2) in [0, 1], weights (N, Q, M, L, P) -> (N, Q, M*D).

    ``grid_sample(align_corners=False, padding_mode="zeros")`` per level; each level's samples
    are weighted and summed over its points as they come, and the levels are added: the same
    sum as ``ms_deform_attn_core_pytorch``, which stacks the L levels' samples into one
    ``(N*M, D, Q, L*P)`` tensor first (that stack was the largest single kernel of the eager
    fp16 forward on an H100, 104 us per pixel-decoder layer at 640x320).
    """
    n, _, m, d = value.shape
    _, lq, _, nl, p, _ = locations.shape
    values = value.split([h * w for h, w in shapes], dim=1)
    grids = 2 * locations - 1
    w_ = weights.transpose(1, 2).reshape(n * m, 1, lq, nl, p).to(value.dtype)
    out = None
    for lid, (h, w) in enumerate(shapes):
        v = values[lid].flatten(2).transpose(1, 2).reshape(n * m, d, h, w)
        g = grids[:, :, :, lid].transpose(1, 2).flatten(0, 1).to(v.dtype)
        level = (F.grid_sample(v, g, mode="bilinear", padding_mode="zeros", align_corners=False)
                 * w_[..., lid, :]).sum(-1)
        out = level if out is None else out + level
    return out.view(n, m * d, lq).transpose(1, 2).contiguous()
