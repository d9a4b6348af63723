"""Reference of the fused (no-volume) lookup: the ground truth by definition, volume, pyramid,
lookup. The torch backend's no-volume path is ``torch.py``; the launchers' input rule
(``launcher_levels``) and the target pooling live in the op's package."""

from __future__ import annotations

import torch

from twins_rt.ops.corr_lookup.reference import corr_lookup
from twins_rt.ops.corr_pyramid import corr_pyramid
from twins_rt.ops.corr_volume.reference import check_channels, corr_volume


def corr_lookup_fused(f1: torch.Tensor, f2: torch.Tensor, coords: torch.Tensor, num_levels: int,
                      radius: int, *, mode: str, backend: str | None = None) -> torch.Tensor:
    """Ground truth: ``corr_lookup(corr_pyramid(corr_volume(f1, f2)), coords)``."""
    check_channels(f1)
    return corr_lookup(corr_pyramid(corr_volume(f1, f2, mode=mode), num_levels, mode=mode),
                       coords, radius, mode=mode)

