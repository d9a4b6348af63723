"""The torch backend of the fused lookup: no volume, autograd by torch.

Averaging the volume over target positions equals correlating with target features pooled
the same way, and interpolation is linear, so each window value is an interpolation of
``2r+2`` (stereo) or ``(2r+2)**2`` (flow) dot products of ``f1`` with gathered, pooled ``f2``
features. It gets the pooled levels (``Backend.pooled_fused_modes`` is empty for torch: the
op's package pools them, and autograd carries the pooled gradients back to ``f2``). Memory
stays O(B*C*H*W + output); the result equals the reference up to rounding.
"""

from __future__ import annotations

import math

import torch

from twins_rt.ops.corr_lookup.reference import floor_index
from twins_rt.ops.corr_volume.reference import check_channels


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


def forward(f1: torch.Tensor, coords: torch.Tensor, *levels: torch.Tensor, radius: int, mode: str) -> torch.Tensor:
    """``(B, L*(2r+1)[**2], H, W)`` from ``f1``, the constant ``coords`` and the pooled target levels."""
    check_channels(f1)
    scale = 1.0 / math.sqrt(f1.shape[1])
    coords = coords.detach()
    outs = []
    for level, f2l in enumerate(levels):
        s = 1.0 / 2**level
        x = coords[:, 0] * s
        x0f = torch.floor(x)
        # clamped to +-(W_l + r + 4): every tap x0 - r .. x0 + r + 1 of a clamped position is outside
        ax, x0 = (x - x0f).to(f1.dtype), floor_index(x0f, -(f2l.shape[-1] + radius + 4), f2l.shape[-1] + radius + 4)
        if mode == "stereo":
            dots = [_dots_stereo(f1, f2l, x0 + t) for t in range(-radius, radius + 2)]
            outs.extend((1 - ax) * dots[k] + ax * dots[k + 1] for k in range(2 * radius + 1))
        elif mode == "flow":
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
        else:
            raise ValueError(f"mode must be 'stereo' or 'flow', got {mode!r}")
    return torch.stack(outs, dim=1) * scale
