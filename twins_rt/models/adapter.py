"""Cross-task adapter (CTA, the paper's Eq. (4)) and the ablation fusions.

Per stage i (1..3; optionally 4), with ``F`` the target's stage features (B, C_i, H_i, W_i)
and ``H`` the final GRU hidden state of the same stride:

    H~  = ReLU(GN(Conv1x1(H)))                       channel alignment (Eq. (2)'s form)
    G   = MLP(RMSNorm(LinAttn(Q = F Wq, K = H~ Wk, V = H~ Wv)))
    F^f = F + Wo LinAttn(Q' = G Wq', K' = F Wk', V' = F Wv')

``LinAttn`` is :func:`twins_rt.ops.linear_attention` (phi = elu + 1), called with the
adapter's ``backend``. Decisions where the paper is silent: the residual ``F + Wo(...)``
(without it every fused feature would be a global average of ``F`` and the decoder would
lose all spatial detail), a single head by default (the paper's formula), MLP ratio 4 with
GELU, and the GRU strides (4, 8, 16) match the stage strides, so no resampling is needed
except for the optional stage 4 (stride-16 hidden state average-pooled x2).

Under autocast the two linear attentions run in float32 by default (``cta_fp32``): in half
precision the normaliser ``phi(q)^T z`` sums over all M keys and D channels (about 1e6 at
stride 4 of 640x320) and overflows float16 in the torch reference. Kernels that accumulate
in float32 can take half-precision inputs with ``cta_fp32=False``.

``FFM`` (S3M-Net): ``F^f = F + Conv1x1(H)``; ``none``: ``F^f = F``.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from twins_rt import ops
from twins_rt.models._backends import OpsModule
from twins_rt.models.extractor import ConvAlign


def _split_heads(x: torch.Tensor, heads: int) -> torch.Tensor:
    b, n, c = x.shape
    return x.view(b, n, heads, c // heads).transpose(1, 2) if heads > 1 else x


def _merge_heads(x: torch.Tensor) -> torch.Tensor:
    if x.dim() == 3:
        return x
    b, h, n, d = x.shape
    return x.transpose(1, 2).reshape(b, n, h * d)


def _match(hidden: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    if hidden.shape[-2:] == like.shape[-2:]:
        return hidden
    return F.interpolate(hidden, like.shape[-2:], mode="bilinear", align_corners=False)


class CTAStage(OpsModule, nn.Module):
    """One stage of the cross-task adapter."""

    def __init__(self, dim: int, hidden_dim: int, *, heads: int = 1, mlp_ratio: float = 4.0, groups: int = 8,
                 fp32: bool = True) -> None:
        super().__init__()
        self.fp32 = fp32
        if dim % heads:
            raise ValueError(f"cta_heads ({heads}) must divide the stage width {dim}")
        self.heads = heads
        self.align = ConvAlign(hidden_dim, dim, groups=groups)
        self.q1 = nn.Linear(dim, dim)
        self.kv1 = nn.Linear(dim, 2 * dim)
        self.norm = nn.RMSNorm(dim, eps=1e-6)
        hid = int(round(dim * mlp_ratio))
        self.mlp = nn.Sequential(nn.Linear(dim, hid), nn.GELU(), nn.Linear(hid, dim))
        self.q2 = nn.Linear(dim, dim)
        self.kv2 = nn.Linear(dim, 2 * dim)
        self.proj = nn.Linear(dim, dim)

    def _attend(self, q: torch.Tensor, kv: torch.Tensor, dtype: torch.dtype | None = None) -> torch.Tensor:
        """Linear attention over heads; the result in ``dtype`` (default: ``q``'s)."""
        k, v = kv.chunk(2, dim=-1)
        h = self.heads
        dtype = dtype or q.dtype
        if self.fp32:
            q, k, v = q.float(), k.float(), v.float()
        with torch.autocast(device_type=q.device.type, enabled=not self.fp32):
            out = ops.linear_attention(_split_heads(q, h), _split_heads(k.contiguous(), h),
                                       _split_heads(v.contiguous(), h), backend=self.backend_for("linear_attention"))
        return _merge_heads(out).to(dtype)

    def forward(self, feat: torch.Tensor, hidden: torch.Tensor) -> torch.Tensor:
        b, c, hh, ww = feat.shape
        geo = self.align(_match(hidden, feat)).flatten(2).transpose(1, 2)
        f = feat.flatten(2).transpose(1, 2)
        # RMSNorm in float32 (its weight's dtype): under autocast a half input would miss the
        # fused kernel (torch falls back to ~6 elementwise ops) and lose precision
        g = self.mlp(self.norm(self._attend(self.q1(f), self.kv1(geo), torch.float32)))
        fused = f + self.proj(self._attend(self.q2(g), self.kv2(f)))
        return fused.transpose(1, 2).reshape(b, c, hh, ww)


class FFMStage(nn.Module):
    """S3M-Net-style element-wise addition: ``F + Conv1x1(H)``."""

    def __init__(self, dim: int, hidden_dim: int) -> None:
        super().__init__()
        self.proj = nn.Conv2d(hidden_dim, dim, 1)

    def forward(self, feat: torch.Tensor, hidden: torch.Tensor) -> torch.Tensor:
        return feat + self.proj(_match(hidden, feat))


class Fusion(nn.Module):
    """Fuses GRU hidden states (strides 4, 8, 16) into the target's 4 stage features."""

    def __init__(self, kind: str, dims: tuple[int, ...], hidden_dim: int, *, stages: int = 3, heads: int = 1,
                 mlp_ratio: float = 4.0, groups: int = 8, fp32: bool = True) -> None:
        super().__init__()
        self.kind = kind
        if kind == "cta":
            self.stages = nn.ModuleList(CTAStage(d, hidden_dim, heads=heads, mlp_ratio=mlp_ratio, groups=groups,
                                                 fp32=fp32)
                                        for d in dims[:stages])
        elif kind == "ffm":
            self.stages = nn.ModuleList(FFMStage(d, hidden_dim) for d in dims[:stages])
        elif kind == "none":
            self.stages = nn.ModuleList()
        else:
            raise ValueError(f"kind must be 'cta', 'ffm' or 'none', got {kind!r}")

    def forward(self, feats: list[torch.Tensor], hidden: list[torch.Tensor]) -> list[torch.Tensor]:
        out = list(feats)
        for i, stage in enumerate(self.stages):
            h = hidden[i] if i < 3 else F.avg_pool2d(hidden[2], 2)
            out[i] = stage(feats[i], h)
        return out
