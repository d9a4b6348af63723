"""Pure-PyTorch reference of the all-pairs correlation volume (the ground truth)."""

from __future__ import annotations

import math

import torch


def corr_volume(f1: torch.Tensor, f2: torch.Tensor, *, mode: str, backend: str | None = None) -> torch.Tensor:
    """Stereo: ``(B, H, W, W)``; flow: ``(B, H, W, H, W)``; both scaled by ``1/sqrt(C)``."""
    scale = 1.0 / math.sqrt(f1.shape[1])
    if mode == "stereo":
        return torch.einsum("bchi,bchj->bhij", f1, f2) * scale
    if mode == "flow":
        return torch.einsum("bchw,bcxy->bhwxy", f1, f2) * scale
    raise ValueError(f"mode must be 'stereo' or 'flow', got {mode!r}")
