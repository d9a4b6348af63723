"""Channels-last depthwise convolution: ``depthwise_conv2d(x, weight, bias=None, *, backend=None)``.

ConvNeXt's ``conv_dw`` (7x7, one filter per channel, stride 1, zero padding ``K // 2``), as
the encoder calls it (decision D-53): an op of this runtime beyond the contract's
(``../shared/spec/ops.md`` is silent on it). On the H100 of 2026-12-24 cuDNN's kernel for it
(``conv2d_c1_k1_nhwc``) took 0.525 ms of the 9.8 ms compiled Tiny forward at 640x320 for its 18
calls, in the profile and its torch-only twin alike, about ten times the memory floor of the
work. The layout is channels-last, ``(N, H, W, C)``, the one ConvNeXt's LayerNorm and MLP
read next, so neither side of the call needs a transpose. The torch backend is the
reference; the Warp backend has a forward and a backward kernel (kernel size 7 only);
OpenCL does not implement it. Auto selection takes Warp first on CUDA (measured on the H100 of
2026-12-25, session 19, in one call: graph replay 0.037 against cuDNN's 0.056 ms forward, fp16
forward + backward 0.144 against 0.156 ms; in the compiled Tiny forward its 18 calls took 0.324
against cuDNN's 0.531 ms), torch elsewhere and for other kernel sizes.

This file never names the library ``torch``: the package's ``torch`` attribute is its torch
backend module once that is imported (see ``corr_volume``).
"""

from __future__ import annotations

from torch import Tensor, float16, float32

from twins_rt.ops import _cases, _checks
from twins_rt.ops._registry import BACKENDS
from twins_rt.ops._spec import BenchCase, BenchInputs, Case, OpSpec, register
from twins_rt.ops._wiring import KernelCall, dispatch
from twins_rt.ops.depthwise_conv2d import reference


def depthwise_conv2d(x: Tensor, weight: Tensor, bias: Tensor | None = None, *,
                     backend: str | None = None) -> Tensor:
    """Each channel of ``x`` convolved with its own ``K x K`` filter (zero padding, same size).

    Args:
        x: ``(N, H, W, C)`` (channels-last; a channels-last NCHW tensor's ``permute(0, 2, 3, 1)``
            is this without a copy).
        weight: ``(C, 1, K, K)``, ``nn.Conv2d(C, C, K, groups=C)``'s weight; ``K`` odd.
        bias: ``(C,)`` or ``None``.

    Returns ``(N, H, W, C)``: ``out[n, y, x, c] = bias[c] + sum_{i,j} weight[c, 0, i, j] *
    x[n, y + i - K//2, x + j - K//2, c]`` (outside the image: 0). Gradients flow to every input.
    Non-finite values of ``x``, ``bias`` and the upstream gradient spread as the reference spreads
    them; with a non-finite ``weight`` the borders may differ from it (decision D-53).
    """
    _checks.tensor("x", x, ndim=4)
    _checks.tensor("weight", weight, ndim=4)
    _checks.same(("x", "weight"), (x, weight), shape=False)
    c, k = x.shape[3], weight.shape[-1]
    if weight.shape != (c, 1, k, k) or k % 2 == 0:
        raise ValueError(f"weight must be (C, 1, K, K) = (C={c}, 1, K, K) with K odd (x is (N, H, W, C) = "
                         f"{tuple(x.shape)}), got {tuple(weight.shape)}")
    if bias is not None:
        _checks.tensor("bias", bias, ndim=1)
        _checks.same(("x", "bias"), (x, bias), shape=False)
        if bias.shape != (c,):
            raise ValueError(f"bias must be (C,) = ({c},), got {tuple(bias.shape)}")

    def call(chosen: str) -> KernelCall | Tensor:
        if x.numel() == 0:  # nothing to launch: the reference handles it
            return reference.depthwise_conv2d(x, weight, bias)
        if BACKENDS[chosen].torch_autograd:
            return KernelCall((x, weight, bias))
        # kernel backends take the weight as its taps, (K*K, C) (D-71): transposed here (a copy
        # in eager, as the launcher made; a graph op when compiled, which inductor's freezing
        # folds into a constant), autograd carrying the taps' gradient back to the weight
        return KernelCall((x, weight.reshape(c, k * k).t().contiguous(), bias))

    return dispatch("depthwise_conv2d", backend, device=x.device, dtype=x.dtype,
                    features=dict(kernel=k, channels=c), call=call)


def _fake(x: Tensor, weight: Tensor, bias: Tensor | None = None) -> Tensor:
    return x.new_empty(x.shape)


def _inputs(gen, device, dtype, n: int, h: int, w: int, c: int, k: int, bias: bool) -> dict:
    x = {"x": _cases.rand(gen, (n, h, w, c), device, dtype),
         "weight": _cases.rand(gen, (c, 1, k, k), device, dtype, scale=1.0 / k)}
    if bias:
        x["bias"] = _cases.rand(gen, (c,), device, dtype)
    return x


def _case(n: int, h: int, w: int, c: int, *, k: int = 7, bias: bool = True) -> Case:
    names = ("x", "weight", "bias") if bias else ("x", "weight")
    return Case("depthwise_conv2d", f"N{n}-{h}x{w}-C{c}-K{k}" + ("" if bias else "-nobias"),
                lambda gen, device, dtype: _inputs(gen, device, dtype, n, h, w, c, k, bias),
                lambda x, be: depthwise_conv2d(x["x"], x["weight"], x.get("bias"), backend=be), names,
                lambda x: reference.depthwise_conv2d(x["x"], x["weight"], x.get("bias")))


def _bench_inputs(*, device, dtype, generator, n: int, h: int, w: int, c: int) -> BenchInputs:
    x = _inputs(generator, device, dtype, n, h, w, c, 7, True)
    for t in x.values():
        t.requires_grad_(True)
    return BenchInputs((x["x"], x["weight"], x["bias"]))


def _bench(stage: int, n: int, h: int, w: int, c: int, *, half: bool = False, **more) -> BenchCase:
    """ConvNeXt-T's ``conv_dw`` of stage ``stage`` at 640x320 (both images of a pair: batch 2);
    ``half``: float16, the dtype of the deployed fp16 model's call."""
    size = 2 if half else 4
    return BenchCase("depthwise_conv2d", f"convnext-t-s{stage}-640x320-N{n}" + ("-fp16" if half else ""),
                     dict(n=n, h=h, w=w, c=c), _bench_inputs, dtype=float16 if half else float32,
                     bytes_min=2 * n * h * w * c * size, flops=2 * 49 * n * h * w * c, **more)


BENCH_CASES = (_bench(1, 2, 80, 160, 96, quick=True, benchmarks=frozenset({"ops", "ncu"})),
               _bench(1, 2, 80, 160, 96, half=True, quick=True, benchmarks=frozenset({"ops"})),
               # stages 2-4 in quick runs too: the default ``rows`` takes rows4 at stages 1-3 and
               # the strips kernel at stage 4 (D-62), where the forced rows4 choice is timed against it
               _bench(2, 2, 40, 80, 192, half=True, quick=True, benchmarks=frozenset({"ops"})),
               _bench(3, 2, 20, 40, 384, half=True, quick=True, benchmarks=frozenset({"ops"})),
               _bench(4, 2, 10, 20, 768, half=True, quick=True, benchmarks=frozenset({"ops"})))

SPEC = register(OpSpec(
    name="depthwise_conv2d", package=__name__, function=depthwise_conv2d, reference=reference.depthwise_conv2d,
    fake=_fake,
    cases={
        "gradcheck": lambda: [_case(1, 3, 5, 2), _case(2, 4, 2, 1, bias=False), _case(1, 2, 3, 1)],
        "test": lambda: [_case(1, 9, 13, 5), _case(2, 11, 10, 33), _case(3, 2, 3, 4),
                         _case(1, 1, 17, 7, bias=False), _case(2, 16, 9, 64), _case(2, 5, 6, 1)],
    },
    # Warp first on CUDA: faster than cuDNN forward and backward, alone and in the compiled model (D-53)
    auto_priority={"cuda": ("warp", "torch")},
    tune_rank=6,
    bench_cases=BENCH_CASES,
))
