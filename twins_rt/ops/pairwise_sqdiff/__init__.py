"""Pairwise differences of the K iterative predictions (the uncertainty head's input).

``pairwise_sqdiff(preds)`` materialises the ``P*D`` squared differences; the fused
``pairwise_sqdiff_linear`` lives in its own folder. See ``../shared/spec/ops.md`` 6.
"""

from __future__ import annotations

import torch

from twins_rt.ops import _checks
from twins_rt.ops._wiring import KernelCall, dispatch
from twins_rt.ops.pairwise_sqdiff import reference


def check_preds(preds: torch.Tensor) -> int:
    _checks.tensor("preds", preds, ndim=5)
    k = preds.shape[0]
    if k < 2:
        raise ValueError(f"preds must stack K >= 2 predictions in dimension 0 (K, B, D, H, W), "
                         f"got shape {tuple(preds.shape)}")
    return k


def pairwise_sqdiff(preds: torch.Tensor, *, backend: str | None = None) -> torch.Tensor:
    """Squared differences of every pair of iterations.

    Args:
        preds: ``(K, B, D, H, W)``, ``K >= 2`` (D = 1 disparity, 2 flow).

    Returns ``(B, P*D, H, W)``, ``P = K(K-1)/2``; channel ``p*D + d`` holds
    ``(preds[i,b,d] - preds[j,b,d])**2`` for the p-th pair ``i < j`` in lexicographic order.
    """
    k = check_preds(preds)
    return dispatch("pairwise_sqdiff", backend, device=preds.device, dtype=preds.dtype,
                    features=dict(k=k, d=preds.shape[2]),
                    reference=lambda: reference.pairwise_sqdiff(preds), kernel=lambda _backend: KernelCall((preds,)))

