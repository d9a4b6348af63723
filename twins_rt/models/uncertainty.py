"""Uncertainty head: ``sigma = MLP(concat_{i<j} (X_i - X_j)**2)`` (the paper's Eq. (6)).

Decisions where the paper is silent:

- Full resolution: the head reads the K full-resolution predictions the model returns
  and gives sigma at full resolution directly (no upsampling of sigma).
- K is fixed at build time (``uncertainty_k``), because the first layer's weight is
  ``(O, K(K-1)/2 * D)``. A forward with ``iters != K`` reads K iterations evenly spaced
  over ``0 .. iters-1`` (rounded, first and last included); with ``iters < K`` some
  iterations repeat (their pairs are 0).
- Predictions are divided by ``scale`` pixels first (exactly the same op on scaled inputs),
  the first layer (``twins_rt.ops.pairwise_sqdiff_linear``) is followed by ``asinh``, a
  log-like squashing that keeps the head stable when early iterations differ by tens of
  pixels, then 1x1 conv + ReLU, 1x1 conv, ``softplus + floor``.
- Computed in float32 (outside autocast): it is tiny and sigma feeds a log.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from twins_rt import ops
from twins_rt.models._backends import OpsModule


def select_iterations(iters: int, k: int) -> list[int]:
    """Indices of the K iterations the head reads (evenly spaced, first and last included)."""
    if iters < 1:
        raise ValueError(f"iters must be >= 1, got {iters}")
    if iters == k:
        return list(range(k))
    return [round(i * (iters - 1) / (k - 1)) for i in range(k)]


class UncertaintyHead(OpsModule, nn.Module):
    keep_fp32 = True  # runs outside autocast: twins_rt.deploy.precision leaves its weights float32

    def __init__(self, *, k: int, state_dim: int, hidden: int = 64, scale: float = 4.0, floor: float = 1e-2,
                 detach: bool = True) -> None:
        super().__init__()
        self.k, self.state_dim, self.scale, self.floor, self.detach = k, state_dim, scale, floor, detach
        pairs = k * (k - 1) // 2
        self.weight = nn.Parameter(torch.empty(hidden, pairs * state_dim))
        self.bias = nn.Parameter(torch.zeros(hidden))
        nn.init.kaiming_uniform_(self.weight, a=5 ** 0.5)
        self.mlp = nn.Sequential(nn.Conv2d(hidden, hidden, 1), nn.ReLU(inplace=True), nn.Conv2d(hidden, 1, 1))

    def forward(self, preds: list[torch.Tensor]) -> torch.Tensor:
        chosen = [preds[i] for i in select_iterations(len(preds), self.k)]
        x = torch.stack(chosen, 0).float() / self.scale
        if self.detach:
            x = x.detach()
        with torch.autocast(device_type=x.device.type, enabled=False):
            h = ops.pairwise_sqdiff_linear(x, self.weight.float(), self.bias.float(), backend=self.backend_for("pairwise_sqdiff_linear"))
            sigma = F.softplus(self.mlp(torch.asinh(h))) + self.floor
        return sigma
