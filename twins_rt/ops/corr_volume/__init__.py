"""All-pairs correlation volume: ``corr_volume(f1, f2, *, mode, backend=None)``.

See ``../shared/spec/ops.md`` section 1. Backends: ``torch`` (einsum / cuBLAS),
``warp`` and ``opencl`` (tiled kernels, hand-written backward).

Non-finite and overflowing features (``tests/test_nonfinite.py``): every backend is finite
exactly where the reference is, non-finite exactly where it is (features at 1e30 overflow to
Inf in float32: that overflow is the policy), with the same sign where both are infinite.
Where one sum holds products that overflow with both signs, NaN (+Inf + -Inf) or +-Inf (a
fused multiply-add rounds an overflowing product into an infinite accumulator) depends on the
GEMM's contraction: the reference itself gives NaN for stereo and Inf for flow on the CPU
(two BLAS paths), and cuBLAS fuses. That one choice is left to the implementation.

Decision (every op folder): this package has a ``torch`` submodule (its torch backend); once
imported it is the package's attribute ``torch``, so this file never names the library
``torch`` (it imports what it needs from it).
"""

from __future__ import annotations

from torch import Tensor, float16, float32

from twins_rt.ops import _cases, _checks
from twins_rt.ops._spec import BenchCase, BenchInputs, Case, OpSpec, register
from twins_rt.ops._wiring import KernelCall, dispatch
from twins_rt.ops.corr_volume import reference


def corr_volume(f1: Tensor, f2: Tensor, *, mode: str, backend: str | None = None) -> Tensor:
    """All-pairs correlation of two feature maps.

    Args:
        f1, f2: ``(B, C, H, W)`` features, same shape, dtype and device.
        mode: ``"stereo"``: ``V[b,h,i,j] = <f1[b,:,h,i], f2[b,:,h,j]> / sqrt(C)``, shape
            ``(B, H, W, W)``; ``"flow"``: ``V[b,h1,w1,h2,w2]``, shape ``(B, H, W, H, W)``.
        backend: ``"torch"``, ``"warp"``, ``"opencl"`` or ``None`` (auto).

    Returns the volume in the dtype of the inputs; gradients flow to ``f1`` and ``f2``.
    """
    _checks.tensor("f1", f1, ndim=4)
    _checks.tensor("f2", f2, ndim=4)
    _checks.same(("f1", "f2"), (f1, f2))
    _checks.mode(mode)
    return dispatch("corr_volume", backend, device=f1.device, dtype=f1.dtype,
                    features=dict(mode=mode, shape=tuple(f1.shape)),
                    call=lambda _backend: KernelCall((f1, f2), dict(mode=mode)))


def _fake(f1: Tensor, f2: Tensor, *, mode: str) -> Tensor:
    b, _, h, w = f1.shape
    return f1.new_empty((b, h, w, w) if mode == "stereo" else (b, h, w, h, w))


def _case(mode: str, b: int, c: int, h: int, w: int) -> Case:
    def build(gen, device, dtype):
        return {"f1": _cases.rand(gen, (b, c, h, w), device, dtype),
                "f2": _cases.rand(gen, (b, c, h, w), device, dtype)}

    return Case("corr_volume", f"{mode}-B{b}-C{c}-H{h}-W{w}", build,
                lambda x, be: corr_volume(x["f1"], x["f2"], mode=mode, backend=be), ("f1", "f2"),
                lambda x: reference.corr_volume(x["f1"], x["f2"], mode=mode))


def _bench_inputs(*, device, dtype, generator, mode: str, h: int, w: int, c: int) -> BenchInputs:
    f1 = _cases.rand(generator, (1, c, h, w), device, dtype).requires_grad_(True)
    f2 = _cases.rand(generator, (1, c, h, w), device, dtype).requires_grad_(True)
    return BenchInputs((f1, f2), {"mode": mode})


def _bench(c: int, *, half: bool = False, quick: bool) -> BenchCase:
    """The stereo volume at 640x320 (features 80 x 160), listed beside the fused lookup of the
    same shape; at C96 also in float16 (its target is a share of cuBLAS float16)."""
    h, w = 80, 160
    return BenchCase("corr_volume", f"stereo-640x320-C{c}" + ("-fp16" if half else ""),
                     dict(mode="stereo", h=h, w=w, c=c), _bench_inputs, dtype=float16 if half else float32,
                     quick=quick, flops=2 * h * w * w * c, beside=f"stereo-640x320-C{c}-L3-r4",
                     benchmarks=frozenset({"ops", "ncu"} if c == 96 and not half else {"ops"}))


BENCH_CASES = (_bench(96, quick=True), _bench(96, half=True, quick=True), _bench(128, quick=False),
               _bench(192, quick=False))

SPEC = register(OpSpec(
    name="corr_volume", package=__name__, function=corr_volume, reference=reference.corr_volume, fake=_fake,
    cases={
        "gradcheck": lambda: [_case("stereo", 2, 3, 2, 5), _case("flow", 1, 3, 3, 4)],
        "test": lambda: [_case("stereo", 1, 4, 3, 5), _case("stereo", 2, 16, 5, 7), _case("stereo", 2, 33, 4, 70),
                         _case("flow", 2, 8, 5, 7), _case("flow", 1, 33, 4, 9)],
    },
    # H100 forward at the model's shapes, torch (cuBLAS) 0.042-0.058 ms vs warp 0.24-0.28 ms
    # (benchmarks/results/h100-2026-12-13-run1/ops.md); confirmed 0.040 vs 0.257 ms
    # (benchmarks/results/h100-2026-12-16-session2/part2/ops/ops.md)
    auto_priority={"cuda": ("torch",)},
    tune_rank=1,
    bench_cases=BENCH_CASES,
))
