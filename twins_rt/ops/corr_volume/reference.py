"""Pure-PyTorch reference of the all-pairs correlation volume (the ground truth)."""

from __future__ import annotations

import math

import torch


def check_channels(f1: torch.Tensor) -> None:
    """Every backend's check (correlation volume and fused lookup): ``C >= 1``.

    Decision D-01: with ``C = 0`` the ``1/sqrt(C)`` scale is undefined (``0/0``); the
    backends used to raise ``ZeroDivisionError``, a pooling ``RuntimeError`` or return
    zeros. All of them now raise this ``ValueError``.
    """
    if f1.shape[1] == 0:
        raise ValueError(f"f1 and f2 must have C >= 1 channels (the correlation is scaled by 1/sqrt(C)), "
                         f"got shape {tuple(f1.shape)}")


def corr_volume(f1: torch.Tensor, f2: torch.Tensor, *, mode: str, backend: str | None = None) -> torch.Tensor:
    """Stereo: ``(B, H, W, W)``; flow: ``(B, H, W, H, W)``; both scaled by ``1/sqrt(C)``."""
    check_channels(f1)
    scale = 1.0 / math.sqrt(f1.shape[1])
    if mode == "stereo":
        return torch.einsum("bchi,bchj->bhij", f1, f2) * scale
    if mode == "flow":
        return torch.einsum("bchw,bcxy->bhwxy", f1, f2) * scale
    raise ValueError(f"mode must be 'stereo' or 'flow', got {mode!r}")
