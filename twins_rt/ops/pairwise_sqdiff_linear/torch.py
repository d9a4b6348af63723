"""The torch backend of the fused pairwise layer: materialise the ``P*D`` channels, convolve.

Auto selection also keeps memory in check here: with autograd every materialised channel is
saved for backward, so above :data:`AUTO_MATERIALISE_BUDGET_BYTES` :func:`auto_skip` makes auto
take the next backend (warp: no ``P*D`` tensor); without autograd (inference) :func:`forward`
materialises in row chunks within the budget, so it stays the choice at any size.
"""

from __future__ import annotations

import torch

from twins_rt.ops.pairwise_sqdiff_linear import reference

AUTO_MATERIALISE_BUDGET_BYTES = 256 * 2**20


def pair_channel_bytes(k: int, d: int, pixels: int, itemsize: int) -> int:
    """Bytes of the ``P*D`` pair channels (``P = K(K-1)/2``) materialised over ``pixels``
    (batch x height x width)."""
    return k * (k - 1) // 2 * d * pixels * itemsize


def auto_skip(*, k: int | None = None, d: int | None = None, pixels: int | None = None,
              itemsize: int | None = None, needs_grad: bool = True, **_features: object) -> str | None:
    """Why auto should take the next backend for this size, or None (the registry's hook;
    without the sizes, as ``select_backend`` may be asked, there is nothing to skip)."""
    if None in (k, d, pixels, itemsize) or not needs_grad:
        return None
    size = pair_channel_bytes(int(k), int(d), int(pixels), int(itemsize))
    if size > AUTO_MATERIALISE_BUDGET_BYTES:
        return f"would materialise {size / 2**20:.0f} MiB of pair channels"
    return None


def forward(preds: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None) -> torch.Tensor:
    """Materialise the ``P*D`` channels and convolve. Without autograd, rows of the image go in
    chunks whose channels stay within :data:`AUTO_MATERIALISE_BUDGET_BYTES`: each output pixel
    depends on its own pixel only, so the result is the same and the memory is bounded
    (inference at batch 8, 640x320, K = 12 would otherwise materialise 432 MB). With autograd
    the whole tensor is materialised (the chunks would all be saved for backward anyway)."""
    k, b, d, h, w = preds.shape
    chunked = not (torch.is_grad_enabled() and any(t is not None and t.requires_grad for t in (preds, weight, bias)))
    row_bytes = pair_channel_bytes(k, d, b * w, preds.element_size())
    rows = max(1, AUTO_MATERIALISE_BUDGET_BYTES // max(row_bytes, 1))
    if not chunked or rows >= h:
        return reference.pairwise_sqdiff_linear(preds, weight, bias)
    out = preds.new_empty((b, weight.shape[0], h, w))
    for r0 in range(0, h, rows):
        out[:, :, r0:r0 + rows] = reference.pairwise_sqdiff_linear(preds[..., r0:r0 + rows, :], weight, bias)
    return out
