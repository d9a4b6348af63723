"""Fused pairwise differences + 1x1 convolution (the uncertainty MLP's first layer).

``pairwise_sqdiff_linear(preds, weight, bias)`` equals
``conv1x1(pairwise_sqdiff(preds), weight, bias)``; the kernel backends never allocate the
``P*D`` channels (K = 22 gives 231 pairs): each pixel's K values stay in registers and the
pairs are accumulated straight into the O outputs. See ``../shared/spec/ops.md`` 6. The torch
backend materialises them, in row chunks within ``AUTO_MATERIALISE_BUDGET_BYTES`` when no
gradient is needed (so auto keeps cuDNN's 1x1 convolution for inference at any batch size;
with autograd, auto moves to the kernels above that size).
"""

from __future__ import annotations

import torch

from twins_rt.ops import _checks, _registry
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
    needs_grad = torch.is_grad_enabled() and any(t is not None and t.requires_grad for t in (preds, weight, bias))
    return dispatch("pairwise_sqdiff_linear", backend, device=preds.device, dtype=preds.dtype,
                    features=dict(k=k, d=d, o=weight.shape[0], pixels=preds[0, :, 0].numel(),
                                  itemsize=preds.element_size(), needs_grad=needs_grad),
                    reference=lambda: _materialised(preds, weight, bias, chunked=not needs_grad),
                    kernel=lambda _backend: KernelCall((preds, weight, bias)))


def _materialised(preds: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None, *,
                  chunked: bool) -> torch.Tensor:
    """The torch backend: materialise the ``P*D`` channels and convolve. Without autograd
    (``chunked``) rows of the image go in chunks whose channels stay within
    ``AUTO_MATERIALISE_BUDGET_BYTES``: each output pixel depends on its own pixel only, so the
    result is the same and the memory is bounded (inference at batch 8, 640x320, K = 12
    would otherwise materialise 432 MB). With autograd the whole tensor is materialised (the
    chunks would all be saved for backward anyway)."""
    k, b, d, h, w = preds.shape
    row_bytes = _registry.pair_channel_bytes(k, d, b * w, preds.element_size())
    rows = max(1, _registry.AUTO_MATERIALISE_BUDGET_BYTES // max(row_bytes, 1))
    if not chunked or rows >= h:
        return reference.pairwise_sqdiff_linear(preds, weight, bias)
    out = preds.new_empty((b, weight.shape[0], h, w))
    for r0 in range(0, h, rows):
        out[:, :, r0:r0 + rows] = reference.pairwise_sqdiff_linear(preds[..., r0:r0 + rows, :], weight, bias)
    return out
