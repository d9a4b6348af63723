"""Pure-PyTorch reference of non-causal linear attention (Katharopoulos et al. 2020)."""

from __future__ import annotations

import torch
import torch.nn.functional as F


def phi(x: torch.Tensor) -> torch.Tensor:
    """Feature map ``elu(x) + 1`` (positive)."""
    return F.elu(x) + 1


def linear_attention(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, *, eps: float = 1e-6,
                     backend: str | None = None) -> torch.Tensor:
    """``out_n = phi(q_n)^T S / (phi(q_n)^T z + eps)``, ``S = sum_m phi(k_m) v_m^T``, ``z = sum_m phi(k_m)``.

    Half-precision inputs are computed in float32 and the result cast back: the sums over
    ``M`` overflow float16 at the model's sizes (N = 12800 tokens).
    """
    if q.dtype in (torch.float16, torch.bfloat16):
        return linear_attention(q.float(), k.float(), v.float(), eps=eps).to(q.dtype)
    pq, pk = phi(q), phi(k)
    s = torch.einsum("...md,...me->...de", pk, v)
    z = pk.sum(dim=-2)
    num = torch.einsum("...nd,...de->...ne", pq, s)
    den = torch.einsum("...nd,...d->...n", pq, z) + eps
    return num / den.unsqueeze(-1)
