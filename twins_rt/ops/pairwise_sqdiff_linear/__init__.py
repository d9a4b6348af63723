"""Fused pairwise differences + 1x1 convolution (the uncertainty MLP's first layer).

``pairwise_sqdiff_linear(preds, weight, bias)`` equals
``conv1x1(pairwise_sqdiff(preds), weight, bias)``; the kernel backends never allocate the
``P*D`` channels (K = 22 gives 231 pairs): each pixel's K values stay in registers and the
pairs are accumulated straight into the O outputs. See ``../shared/spec/ops.md`` 6. The torch
backend (``torch.py``) materialises them, in row chunks within ``AUTO_MATERIALISE_BUDGET_BYTES``
when no gradient is needed (so auto keeps cuDNN's 1x1 convolution for inference at any batch
size; with autograd, auto moves to the kernels above that size).

This file never names the library ``torch``: the package's ``torch`` attribute is its torch
backend module once that is imported (see ``corr_volume``).
"""

from __future__ import annotations

import math

from torch import Tensor, float16, float32, is_grad_enabled

from twins_rt.ops import _cases, _checks
from twins_rt.ops._spec import BenchCase, BenchInputs, Case, OpSpec, register
from twins_rt.ops._wiring import KernelCall, dispatch
from twins_rt.ops.pairwise_sqdiff import check_preds
from twins_rt.ops.pairwise_sqdiff_linear import reference


def pairwise_sqdiff_linear(preds: Tensor, weight: Tensor, bias: Tensor | None = None,
                           *, backend: str | None = None) -> Tensor:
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
    needs_grad = is_grad_enabled() and any(t is not None and t.requires_grad for t in (preds, weight, bias))
    return dispatch("pairwise_sqdiff_linear", backend, device=preds.device, dtype=preds.dtype,
                    features=dict(k=k, d=d, o=weight.shape[0], pixels=preds[0, :, 0].numel(),
                                  itemsize=preds.element_size(), needs_grad=needs_grad),
                    call=lambda _backend: KernelCall((preds, weight, bias)))


def _fake(preds: Tensor, weight: Tensor, bias: Tensor | None) -> Tensor:
    _, b, _, h, w = preds.shape
    return preds.new_empty((b, weight.shape[0], h, w))


def _case(k: int, b: int, d: int, h: int, w: int, o: int, bias: bool) -> Case:
    p = k * (k - 1) // 2

    def build(gen, device, dtype):
        x = {"preds": _cases.rand(gen, (k, b, d, h, w), device, dtype, scale=3.0),
             "weight": _cases.rand(gen, (o, p * d), device, dtype, scale=1.0 / math.sqrt(p * d))}
        if bias:
            x["bias"] = _cases.rand(gen, (o,), device, dtype)
        return x

    return Case("pairwise_sqdiff_linear", f"K{k}-B{b}-D{d}-H{h}-W{w}-O{o}-{'bias' if bias else 'nobias'}",
                build, lambda x, be: pairwise_sqdiff_linear(x["preds"], x["weight"], x.get("bias"), backend=be),
                ("preds", "weight", "bias") if bias else ("preds", "weight"),
                lambda x: reference.pairwise_sqdiff_linear(x["preds"], x["weight"], x.get("bias")))


def _bench_inputs(*, device, dtype, generator, k: int, o: int, h: int, w: int) -> BenchInputs:
    p = k * (k - 1) // 2
    preds = _cases.rand(generator, (k, 1, 1, h, w), device, dtype, scale=3.0).requires_grad_(True)
    weight = _cases.rand(generator, (o, p), device, dtype, scale=1 / math.sqrt(p)).requires_grad_(True)
    bias = _cases.rand(generator, (o,), device, dtype).requires_grad_(True)
    return BenchInputs((preds, weight, bias))


def _bench(k: int, *, h: int = 320, w: int = 640, half: bool = False, **more) -> BenchCase:
    """K predictions of one channel at full resolution into the uncertainty MLP's 64 outputs."""
    o, p = 64, k * (k - 1) // 2
    elem = 2 if half else 4
    return BenchCase("pairwise_sqdiff_linear", f"K{k}-O{o}-{w}x{h}" + ("-fp16" if half else ""),
                     dict(k=k, o=o, h=h, w=w), _bench_inputs, dtype=float16 if half else float32,
                     bytes_min=(k * h * w + o * h * w) * elem, flops=3 * p * h * w + 2 * p * o * h * w, **more)


# K12 is the model's (``uncertainty_k``: the compiled Tiny profile's 12 iterations), in quick runs
# too: the deployed forward's shape; K22 the paper's iteration count (8 and 32 around it), also in
# float16 (target: >= 5x the reference). Memory target: the forward within 1/10 of the
# reference's (no P*D channels).
BENCH_CASES = (
    _bench(8, benchmarks=frozenset({"ops"})),
    _bench(12, quick=True, benchmarks=frozenset({"ops"})),
    _bench(22, quick=True, labels={"ncu": "pairwise_sqdiff_linear-K22-O64"}, memory_target=0.1,
           small=_bench(22, h=80, w=160)),
    _bench(32, benchmarks=frozenset({"ops"})),
    _bench(22, half=True, benchmarks=frozenset({"ops"})),
)

SPEC = register(OpSpec(
    name="pairwise_sqdiff_linear", package=__name__, function=pairwise_sqdiff_linear,
    reference=reference.pairwise_sqdiff_linear, fake=_fake,
    cases={
        "gradcheck": lambda: [_case(4, 1, 2, 2, 3, 3, True)],
        "test": lambda: [_case(2, 1, 1, 3, 5, 1, False), _case(3, 2, 2, 5, 7, 7, True),
                         _case(22, 1, 1, 4, 6, 64, True), _case(5, 2, 2, 9, 9, 16, False)],
    },
    # H100 forward at the model's shapes: torch 0.20-1.58 ms vs warp 0.88-8.4 ms, warp using 1/10 the
    # memory (benchmarks/results/h100-2026-12-13-run1/ops.md); confirmed K22 0.777 vs 1.566 ms
    # (benchmarks/results/h100-2026-12-16-session2/part2/ops/ops.md). Above the materialisation
    # budget with autograd, the torch module's auto_skip moves auto to warp.
    auto_priority={"cuda": ("torch", "warp")},
    tune_rank=4,
    bench_cases=BENCH_CASES,
))
