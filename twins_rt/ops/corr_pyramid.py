"""Correlation pyramid: average pooling of the volume over the TARGET dimensions only.

``corr_pyramid`` is plain PyTorch on every device (it is one pooling per level, memory
bound and already optimal in torch); it has no ``backend`` argument by contract.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from twins_rt.ops import _checks


def corr_pyramid(volume: torch.Tensor, num_levels: int, *, mode: str) -> list[torch.Tensor]:
    """Level 0 is ``volume``; level ``l+1`` pools level ``l`` with kernel 2, stride 2, floor.

    Stereo ``(B, H, W, W_l)``: pooled over the last axis ``j``. Flow
    ``(B, H, W, H_l, W_l)``: pooled over the last two axes ``(h2, w2)``.
    Gradients flow back to ``volume``.

    ``num_levels`` is at most ``1 + floor(log2(min target size))``: a deeper level would be
    empty (``ValueError`` naming ``num_levels`` and that limit).
    """
    _checks.mode(mode)
    _checks.non_negative_int("num_levels", num_levels, minimum=1)
    _checks.tensor("volume", volume, ndim=4 if mode == "stereo" else 5)
    # bounded by the volume's target size before any pooling runs (see _checks.num_levels)
    _checks.num_levels(num_levels, sizes=volume.shape[3:], what="volume target size")
    levels = [volume]
    for _ in range(num_levels - 1):
        v = levels[-1]
        if mode == "stereo":
            b, h, w, wt = v.shape
            if wt < 2:
                raise ValueError(f"volume target width {volume.shape[-1]} is too small for "
                                 f"num_levels={num_levels} (a level would be empty)")
            pooled = F.avg_pool1d(v.reshape(b * h * w, 1, wt), 2, 2).reshape(b, h, w, wt // 2)
        else:
            b, h, w, ht, wt = v.shape
            if ht < 2 or wt < 2:
                raise ValueError(f"volume target size {tuple(volume.shape[-2:])} is too small "
                                 f"for num_levels={num_levels} (a level would be empty)")
            pooled = F.avg_pool2d(v.reshape(b * h * w, 1, ht, wt), 2, 2).reshape(b, h, w, ht // 2, wt // 2)
        levels.append(pooled)
    return levels
