"""Fused pairwise differences + 1x1 convolution (the uncertainty MLP's first layer).

``pairwise_sqdiff_linear(preds, weight, bias)`` equals
``conv1x1(pairwise_sqdiff(preds), weight, bias)``; the kernel backends never allocate the
``P*D`` channels (K = 22 gives 231 pairs): each pixel's K values stay in registers and the
pairs are accumulated straight into the O outputs. See ``../shared/spec/ops.md`` 6.
"""

from __future__ import annotations

import torch

from twins_rt.ops import _checks
from twins_rt.ops._wiring import KernelCall, dispatch
from twins_rt.ops.pairwise_sqdiff import check_preds
from twins_rt.ops.pairwise_sqdiff_linear import reference


def pairwise_sqdiff_linear(preds: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None = None,
                           *, backend: str | None = None) -> torch.Tensor:
    """``conv1x1(pairwise_sqdiff(preds), weight, bias)`` without the ``P*D`` channels.

    Args:
        preds: ``(K, B, D, H, W)``, ``K >= 2``.
        weight: ``(O, P*D)``; bias: ``(O,)`` or ``None``.

    Returns ``(B, O, H, W)``; gradients flow to ``preds``, ``weight`` and ``bias``.
    """
    k = check_preds(preds)
    d = preds.shape[2]
    pd = k * (k - 1) // 2 * d
    _checks.tensor("weight", weight, ndim=2)
    _checks.same(("preds", "weight"), (preds, weight), shape=False)
    _checks.dim("weight", weight, 1, pd, f"P*D for K={k}, D={d}")
    if bias is not None:
        _checks.tensor("bias", bias, ndim=1)
        _checks.same(("preds", "bias"), (preds, bias), shape=False)
        _checks.dim("bias", bias, 0, weight.shape[0], "O, the rows of weight")
    # the torch backend is the materialising reference: the kernels are the fused path
    return dispatch("pairwise_sqdiff_linear", backend, device=preds.device, dtype=preds.dtype,
                    features=dict(k=k, d=d, o=weight.shape[0], pixels=preds[0, :, 0].numel(),
                                  itemsize=preds.element_size()),
                    reference=lambda: reference.pairwise_sqdiff_linear(preds, weight, bias),
                    kernel=lambda _backend: KernelCall((preds, weight, bias)))
