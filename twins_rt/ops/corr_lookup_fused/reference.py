"""References of the fused (no-volume) lookup.

``corr_lookup_fused`` here is the ground truth by definition: volume, pyramid, lookup.
``pool_targets`` and ``fused_lookup_torch`` are the torch backend's no-volume path:
averaging the volume over target positions equals correlating with target features
pooled the same way, and interpolation is linear, so each window value is an
interpolation of ``2r+2`` (stereo) or ``(2r+2)**2`` (flow) dot products of ``f1`` with
gathered, pooled ``f2`` features. Memory stays O(B*C*H*W + output).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from twins_rt.ops.corr_lookup.reference import corr_lookup, floor_index
from twins_rt.ops.corr_pyramid import corr_pyramid
from twins_rt.ops.corr_volume.reference import check_channels, corr_volume


def corr_lookup_fused(f1: torch.Tensor, f2: torch.Tensor, coords: torch.Tensor, num_levels: int,
                      radius: int, *, mode: str, backend: str | None = None) -> torch.Tensor:
    """Ground truth: ``corr_lookup(corr_pyramid(corr_volume(f1, f2)), coords)``."""
    check_channels(f1)
    return corr_lookup(corr_pyramid(corr_volume(f1, f2, mode=mode), num_levels, mode=mode),
                       coords, radius, mode=mode)


def check_pool_size(f2: torch.Tensor, num_levels: int, *, mode: str) -> None:
    """``ValueError`` unless every level of ``f2``'s pyramid keeps at least one position (the
    check of :func:`pool_targets`, for backends that pool in their kernels)."""
    check_channels(f2)
    w, h = f2.shape[-1], f2.shape[-2]
    for _ in range(num_levels - 1):
        if mode == "stereo":
            if w < 2:
                raise ValueError(f"f2 width {f2.shape[-1]} is too small for num_levels={num_levels}")
        elif w < 2 or h < 2:
            raise ValueError(f"f2 size {tuple(f2.shape[-2:])} is too small for num_levels={num_levels}")
        w, h = w // 2, h // 2


def launcher_levels(levels: tuple[torch.Tensor, ...], num_levels: int | None, mode: str) -> int:
    """Pyramid levels of a kernel launcher's call, and the one input rule of every backend's
    launchers: in a mode the backend pools itself (``Backend.pooled_fused_modes``) ``levels`` is
    the level-0 ``(f2,)`` and ``num_levels`` is given; otherwise ``levels`` are the pooled
    levels and ``num_levels`` is None. (Both backends with kernels pool stereo and not flow:
    a level-``l`` flow tap would sum ``4**l`` features.)"""
    if mode not in ("stereo", "flow"):
        raise ValueError(f"mode must be 'stereo' or 'flow', got {mode!r}")
    if mode == "stereo":
        if num_levels is None or len(levels) != 1:
            raise ValueError(f"stereo takes the level-0 f2 alone and num_levels (the kernels pool), "
                             f"got {len(levels)} target tensors and num_levels={num_levels!r}")
        return num_levels
    if num_levels is not None:
        raise ValueError(f"num_levels is for stereo's level-0 f2, got mode {mode!r}")
    return len(levels)


def pool_targets(f2: torch.Tensor, num_levels: int, *, mode: str) -> list[torch.Tensor]:
    """Target features pooled as the pyramid pools the volume (kernel 2, stride 2, floor)."""
    check_pool_size(f2, num_levels, mode=mode)
    levels = [f2]
    for _ in range(num_levels - 1):
        if mode == "stereo":
            levels.append(F.avg_pool2d(levels[-1], (1, 2), (1, 2)))
        else:
            levels.append(F.avg_pool2d(levels[-1], 2, 2))
    return levels


def _dots_stereo(f1: torch.Tensor, f2l: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """``<f1[b,:,h,w], f2l[b,:,h,idx[b,h,w]]>``, 0 where idx is outside the row."""
    wl = f2l.shape[-1]
    inside = (idx >= 0) & (idx <= wl - 1)
    g = torch.gather(f2l, 3, idx.clamp(0, wl - 1).unsqueeze(1).expand(-1, f1.shape[1], -1, -1))
    return torch.where(inside, (f1 * g).sum(1), torch.zeros((), dtype=f1.dtype, device=f1.device))


def _dots_flow(f1: torch.Tensor, f2l: torch.Tensor, yy: torch.Tensor, xx: torch.Tensor) -> torch.Tensor:
    b, c, h, w = f1.shape
    hl, wl = f2l.shape[-2:]
    inside = (xx >= 0) & (xx <= wl - 1) & (yy >= 0) & (yy <= hl - 1)
    idx = (yy.clamp(0, hl - 1) * wl + xx.clamp(0, wl - 1)).reshape(b, 1, h * w).expand(-1, c, -1)
    g = torch.gather(f2l.reshape(b, c, hl * wl), 2, idx).reshape(b, c, h, w)
    return torch.where(inside, (f1 * g).sum(1), torch.zeros((), dtype=f1.dtype, device=f1.device))


def fused_lookup_torch(f1: torch.Tensor, f2: torch.Tensor, coords: torch.Tensor, num_levels: int,
                       radius: int, *, mode: str) -> torch.Tensor:
    """No-volume lookup in plain torch (autograd by torch); same result as the reference."""
    check_channels(f1)
    scale = 1.0 / math.sqrt(f1.shape[1])
    coords = coords.detach()
    outs = []
    for level, f2l in enumerate(pool_targets(f2, num_levels, mode=mode)):
        s = 1.0 / 2**level
        x = coords[:, 0] * s
        x0f = torch.floor(x)
        # clamped to +-(W_l + r + 4): every tap x0 - r .. x0 + r + 1 of a clamped position is outside
        ax, x0 = (x - x0f).to(f1.dtype), floor_index(x0f, -(f2l.shape[-1] + radius + 4), f2l.shape[-1] + radius + 4)
        if mode == "stereo":
            dots = [_dots_stereo(f1, f2l, x0 + t) for t in range(-radius, radius + 2)]
            outs.extend((1 - ax) * dots[k] + ax * dots[k + 1] for k in range(2 * radius + 1))
        else:
            y = coords[:, 1] * s
            y0f = torch.floor(y)
            ay, y0 = (y - y0f).to(f1.dtype), floor_index(y0f, -(f2l.shape[-2] + radius + 4),
                                                         f2l.shape[-2] + radius + 4)
            n = 2 * radius + 2
            dots = [[_dots_flow(f1, f2l, y0 + ty, x0 + tx) for tx in range(-radius, radius + 2)]
                    for ty in range(-radius, radius + 2)]
            for i in range(n - 1):
                for j in range(n - 1):
                    outs.append((1 - ay) * ((1 - ax) * dots[i][j] + ax * dots[i][j + 1])
                                + ay * ((1 - ax) * dots[i + 1][j] + ax * dots[i + 1][j + 1]))
    return torch.stack(outs, dim=1) * scale
