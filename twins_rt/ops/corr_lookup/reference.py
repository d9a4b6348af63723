"""Pure-PyTorch reference of the pyramid lookup (the ground truth).

Linear (stereo) / bilinear (flow) interpolation with zeros outside each level: the
semantics of ``grid_sample(align_corners=True, padding_mode="zeros")``, written with
explicit gathers so the indexing is the spec's, word for word. ``coords`` is a constant.
"""

from __future__ import annotations

import torch


def _take(v: torch.Tensor, idx: torch.Tensor, size: int) -> torch.Tensor:
    """``v[..., idx]`` along the last axis, 0 where ``idx`` is outside ``[0, size-1]``."""
    inside = (idx >= 0) & (idx <= size - 1)
    vals = torch.gather(v, -1, idx.clamp(0, size - 1))
    return vals * inside.to(v.dtype)


def lookup_stereo_level(v: torch.Tensor, x: torch.Tensor, radius: int) -> torch.Tensor:
    """``v`` ``(B,H,W,Wl)``, ``x`` ``(B,H,W)`` level-l positions -> ``(B, 2r+1, H, W)``."""
    b, h, w, wl = v.shape
    offs = torch.arange(-radius, radius + 1, device=v.device, dtype=x.dtype)
    p = x.unsqueeze(-1) + offs  # (B,H,W,2r+1)
    i0f = torch.floor(p)
    a = (p - i0f).to(v.dtype)
    i0 = i0f.long()
    out = (1 - a) * _take(v, i0, wl) + a * _take(v, i0 + 1, wl)
    return out.permute(0, 3, 1, 2)


def lookup_flow_level(v: torch.Tensor, x: torch.Tensor, y: torch.Tensor, radius: int) -> torch.Tensor:
    """``v`` ``(B,H,W,Hl,Wl)``, ``x, y`` ``(B,H,W)`` -> ``(B, (2r+1)**2, H, W)``, row-major (dy, dx)."""
    b, h, w, hl, wl = v.shape
    flat = v.reshape(b, h, w, hl * wl)
    offs = torch.arange(-radius, radius + 1, device=v.device, dtype=x.dtype)
    py = (y.unsqueeze(-1) + offs).unsqueeze(-1)  # (B,H,W,2r+1,1)  dy
    px = (x.unsqueeze(-1) + offs).unsqueeze(-2)  # (B,H,W,1,2r+1)  dx
    x0f, y0f = torch.floor(px), torch.floor(py)
    ax, ay = (px - x0f).to(v.dtype), (py - y0f).to(v.dtype)
    x0, y0 = x0f.long(), y0f.long()
    n = 2 * radius + 1

    def corner(yy: torch.Tensor, xx: torch.Tensor) -> torch.Tensor:
        yy, xx = torch.broadcast_tensors(yy, xx)
        inside = (xx >= 0) & (xx <= wl - 1) & (yy >= 0) & (yy <= hl - 1)
        idx = (yy.clamp(0, hl - 1) * wl + xx.clamp(0, wl - 1)).reshape(b, h, w, n * n)
        vals = torch.gather(flat, -1, idx)
        return vals * inside.reshape(b, h, w, n * n).to(v.dtype)

    wx1, wy1 = ax.expand(-1, -1, -1, n, n), ay.expand(-1, -1, -1, n, n)
    wx1, wy1 = wx1.reshape(b, h, w, n * n), wy1.reshape(b, h, w, n * n)
    out = ((1 - wy1) * (1 - wx1) * corner(y0, x0) + (1 - wy1) * wx1 * corner(y0, x0 + 1)
           + wy1 * (1 - wx1) * corner(y0 + 1, x0) + wy1 * wx1 * corner(y0 + 1, x0 + 1))
    return out.permute(0, 3, 1, 2)


def corr_lookup(pyramid: list[torch.Tensor], coords: torch.Tensor, radius: int, *, mode: str,
                backend: str | None = None) -> torch.Tensor:
    coords = coords.detach()
    outs = []
    for level, v in enumerate(pyramid):
        scale = 1.0 / 2**level
        if mode == "stereo":
            outs.append(lookup_stereo_level(v, coords[:, 0] * scale, radius))
        elif mode == "flow":
            outs.append(lookup_flow_level(v, coords[:, 0] * scale, coords[:, 1] * scale, radius))
        else:
            raise ValueError(f"mode must be 'stereo' or 'flow', got {mode!r}")
    return torch.cat(outs, dim=1)
