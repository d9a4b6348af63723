"""Pure-PyTorch reference of the pyramid lookup (the ground truth).

Linear (stereo) / bilinear (flow) interpolation with zeros outside each level: the
semantics of ``grid_sample(align_corners=True, padding_mode="zeros")``, written with
explicit gathers so the indexing is the spec's, word for word. ``coords`` is a constant.

Non-finite positions (the policy every backend follows; see ``corr_lookup``): ``floor(p)``
is clamped in floating point (NaN to the low end) by :func:`floor_index` before it becomes
an integer, so the conversion is always defined and a clamped position's taps are all
outside the level. Outside taps are selected away with ``torch.where`` (not multiplied by
an inside mask), so they read exactly 0 and pass no gradient, even when the weight is NaN
or the clamped-to element of the level is infinite.
"""

from __future__ import annotations

import torch


def floor_index(f: torch.Tensor, lo: int, hi: int) -> torch.Tensor:
    """``floor`` values ``f`` as int64 clamped to ``[lo, hi]``; NaN gives ``lo``.

    ``f.long()`` of NaN, +-Inf or ``|f| >= 2**63`` is undefined (x86 gives ``-2**63``, ARM
    saturates, NaN to 0); clamping first makes it the same everywhere. Callers choose
    bounds outside the level, so every tap of a clamped position reads 0.
    """
    return torch.nan_to_num(f, nan=float(lo)).clamp(lo, hi).long()


def check_levels(levels: list[torch.Tensor] | tuple[torch.Tensor, ...], mode: str) -> None:
    """Every backend's check: no level may have an empty target dimension.

    Decision D-01: a level with ``W_l = 0`` (flow: or ``H_l = 0``) has no element to
    interpolate, so every sample would be padding; rather than return zeros, every backend
    raises this ``ValueError`` (``corr_pyramid`` already refuses to build such a level).
    An empty image (``B*H*W = 0``: nothing is sampled) stays accepted and gives an empty output.
    """
    dims = (3,) if mode == "stereo" else (3, 4)
    for i, v in enumerate(levels):
        if v.shape[0] * v.shape[1] * v.shape[2] == 0:
            continue
        for d in dims:
            if v.shape[d] == 0:
                name = "W_l" if d == v.dim() - 1 else "H_l"
                raise ValueError(f"pyramid[{i}] must have a non-empty target dimension ({name} >= 1), "
                                 f"got shape {tuple(v.shape)}; use fewer levels (corr_pyramid refuses this too)")


def _take(v: torch.Tensor, idx: torch.Tensor, size: int) -> torch.Tensor:
    """``v[..., idx]`` along the last axis, 0 (and no gradient) where ``idx`` is outside ``[0, size-1]``."""
    inside = (idx >= 0) & (idx <= size - 1)
    vals = torch.gather(v, -1, idx.clamp(0, size - 1))
    return torch.where(inside, vals, torch.zeros((), dtype=vals.dtype, device=vals.device))


def lookup_stereo_level(v: torch.Tensor, x: torch.Tensor, radius: int) -> torch.Tensor:
    """``v`` ``(B,H,W,Wl)``, ``x`` ``(B,H,W)`` level-l positions -> ``(B, 2r+1, H, W)``."""
    b, h, w, wl = v.shape
    offs = torch.arange(-radius, radius + 1, device=v.device, dtype=x.dtype)
    p = x.unsqueeze(-1) + offs  # (B,H,W,2r+1)
    i0f = torch.floor(p)
    a = (p - i0f).to(v.dtype)
    i0 = floor_index(i0f, -2, wl)  # both taps outside when clamped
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
    x0, y0 = floor_index(x0f, -2, wl), floor_index(y0f, -2, hl)  # corners outside when clamped
    n = 2 * radius + 1

    def corner(yy: torch.Tensor, xx: torch.Tensor) -> torch.Tensor:
        yy, xx = torch.broadcast_tensors(yy, xx)
        inside = (xx >= 0) & (xx <= wl - 1) & (yy >= 0) & (yy <= hl - 1)
        idx = (yy.clamp(0, hl - 1) * wl + xx.clamp(0, wl - 1)).reshape(b, h, w, n * n)
        vals = torch.gather(flat, -1, idx)
        return torch.where(inside.reshape(b, h, w, n * n), vals, torch.zeros((), dtype=v.dtype, device=v.device))

    wx1, wy1 = ax.expand(-1, -1, -1, n, n), ay.expand(-1, -1, -1, n, n)
    wx1, wy1 = wx1.reshape(b, h, w, n * n), wy1.reshape(b, h, w, n * n)
    out = ((1 - wy1) * (1 - wx1) * corner(y0, x0) + (1 - wy1) * wx1 * corner(y0, x0 + 1)
           + wy1 * (1 - wx1) * corner(y0 + 1, x0) + wy1 * wx1 * corner(y0 + 1, x0 + 1))
    return out.permute(0, 3, 1, 2)


def corr_lookup(pyramid: list[torch.Tensor], coords: torch.Tensor, radius: int, *, mode: str,
                backend: str | None = None) -> torch.Tensor:
    check_levels(pyramid, mode)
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
