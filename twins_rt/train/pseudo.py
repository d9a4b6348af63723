"""Uncertainty-aware pseudo-label selection (paper Sect. III-D, Eq. 8).

``tau = mu + b * log(2 (1 - alpha))`` per image, with ``mu`` the median of the uncertainty
map and ``b`` the mean absolute deviation from that median (the maximum-likelihood Laplace
scale given the median); a pixel is a pseudo label where ``u < tau``.

What ``alpha`` selects: for a map that really is Laplace(mu, b), the share of pixels below tau is
``F(tau) = 1 - alpha`` when ``alpha >= 1/2`` (the log is <= 0, tau <= mu, and
``F = exp((tau - mu) / b) / 2 = 1 - alpha``), and ``1 - 1 / (4 (1 - alpha))`` when ``alpha < 1/2``
(tau above the median). So larger ``alpha`` is stricter; ``alpha = 0`` keeps 75 % and alpha
approaching 1 keeps nothing. ``selected_share(alpha)`` returns this value.

Decisions where the paper is silent: the median is ``torch.median`` (the lower of the two
middle values for an even count); ``valid`` (optional) restricts the statistics and the
mask to some pixels; ``alpha`` must lie in [0, 1).
"""

from __future__ import annotations

import math

import torch


def _check(u: torch.Tensor, alpha: float) -> None:
    if u.ndim != 4 or u.shape[1] != 1:
        raise ValueError(f"u: expected an uncertainty map (B,1,H,W), got {tuple(u.shape)}")
    if u.shape[-2:].numel() == 0:
        raise ValueError(f"u: expected at least one pixel per image, got {tuple(u.shape)}")
    if not 0.0 <= float(alpha) < 1.0:
        raise ValueError(f"alpha: expected a value in [0, 1), got {alpha}")


def selected_share(alpha: float) -> float:
    """Expected share of pixels below tau for a Laplace-distributed map (see the module docstring)."""
    if not 0.0 <= alpha < 1.0:
        raise ValueError(f"alpha: expected a value in [0, 1), got {alpha}")
    return 1.0 - alpha if alpha >= 0.5 else 1.0 - 1.0 / (4.0 * (1.0 - alpha))


def quantile_threshold(u: torch.Tensor, alpha: float, valid: torch.Tensor | None = None) -> torch.Tensor:
    """Per-image threshold ``tau`` ``(B,)`` of an uncertainty map ``u`` ``(B,1,H,W)``."""
    _check(u, alpha)
    flat = u.detach().float().flatten(1)
    c = math.log(2.0 * (1.0 - float(alpha)))
    if valid is None:
        mu = flat.median(dim=1).values
        b = (flat - mu[:, None]).abs().mean(dim=1)
        return mu + b * c
    if valid.shape != u.shape:
        raise ValueError(f"valid: expected the shape of u {tuple(u.shape)}, got {tuple(valid.shape)}")
    taus = []
    for x, m in zip(flat, valid.flatten(1).bool()):
        x = x[m]
        if x.numel() == 0:
            taus.append(flat.new_tensor(float("-inf")))
            continue
        mu = x.median()
        taus.append(mu + (x - mu).abs().mean() * c)
    return torch.stack(taus)


def pseudo_label_mask(u: torch.Tensor, alpha: float, valid: torch.Tensor | None = None) -> torch.Tensor:
    """``(B,1,H,W)`` bool: pixels whose uncertainty is below the image's ``tau``."""
    tau = quantile_threshold(u, alpha, valid)
    mask = u.detach().float() < tau.view(-1, 1, 1, 1)
    return mask if valid is None else mask & valid.bool()
