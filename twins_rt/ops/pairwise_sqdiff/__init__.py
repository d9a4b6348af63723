"""Pairwise differences of the K iterative predictions (the uncertainty head's input).

``pairwise_sqdiff(preds)`` materialises the ``P*D`` squared differences; the fused
``pairwise_sqdiff_linear`` lives in its own folder. See ``../shared/spec/ops.md`` 6.

This file never names the library ``torch``: the package's ``torch`` attribute is its torch
backend module once that is imported (see ``corr_volume``).
"""

from __future__ import annotations

from torch import Tensor

from twins_rt.ops import _cases, _checks
from twins_rt.ops._spec import Case, OpSpec, register
from twins_rt.ops._wiring import KernelCall, dispatch
from twins_rt.ops.pairwise_sqdiff import reference


def check_preds(preds: Tensor) -> int:
    _checks.tensor("preds", preds, ndim=5)
    k = preds.shape[0]
    if k < 2:
        raise ValueError(f"preds must stack K >= 2 predictions in dimension 0 (K, B, D, H, W), "
                         f"got shape {tuple(preds.shape)}")
    return k


def pairwise_sqdiff(preds: Tensor, *, backend: str | None = None) -> Tensor:
    """Squared differences of every pair of iterations.

    Args:
        preds: ``(K, B, D, H, W)``, ``K >= 2`` (D = 1 disparity, 2 flow).

    Returns ``(B, P*D, H, W)``, ``P = K(K-1)/2``; channel ``p*D + d`` holds
    ``(preds[i,b,d] - preds[j,b,d])**2`` for the p-th pair ``i < j`` in lexicographic order.
    """
    k = check_preds(preds)
    return dispatch("pairwise_sqdiff", backend, device=preds.device, dtype=preds.dtype,
                    features=dict(k=k, d=preds.shape[2]),
                    call=lambda _backend: KernelCall((preds,)))


def _fake(preds: Tensor) -> Tensor:
    k, b, d, h, w = preds.shape
    return preds.new_empty((b, k * (k - 1) // 2 * d, h, w))


def _case(k: int, b: int, d: int, h: int, w: int) -> Case:
    def build(gen, device, dtype):
        return {"preds": _cases.rand(gen, (k, b, d, h, w), device, dtype, scale=3.0)}

    return Case("pairwise_sqdiff", f"K{k}-B{b}-D{d}-H{h}-W{w}", build,
                lambda x, be: pairwise_sqdiff(x["preds"], backend=be), ("preds",),
                lambda x: reference.pairwise_sqdiff(x["preds"]))


SPEC = register(OpSpec(
    name="pairwise_sqdiff", package=__name__, function=pairwise_sqdiff, reference=reference.pairwise_sqdiff,
    fake=_fake,
    cases={
        "gradcheck": lambda: [_case(3, 2, 2, 2, 3)],
        "test": lambda: [_case(2, 1, 1, 3, 5), _case(3, 2, 2, 5, 7), _case(22, 1, 1, 4, 6)],
    },
    auto_priority={"cuda": ("warp", "torch")},  # not benchmarked alone: Warp's gather kernel stays first
))
