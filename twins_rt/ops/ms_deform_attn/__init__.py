"""Multi-scale deformable attention sampling:
``ms_deform_attn(value, locations, weights, *, shapes, backend=None)``.

Deformable DETR's sampling core, as Mask2Former's pixel decoder calls it (decision D-51): an
op of this runtime beyond the contract's (``../shared/spec/ops.md`` is silent on it), because
it is the largest part of the forward that the model's own code leaves to torch: on the H100 of
2026-12-24 its two fused Triton kernels took 0.98 of 11.15 ms per compiled Tiny forward at
batch 1 and 9.7 of 55 ms at batch 8. Semantics are ``grid_sample(align_corners=False,
padding_mode="zeros")`` per level, weighted and summed (the reference). The Warp backend has
a forward and a backward kernel; OpenCL does not implement it.

This file never names the library ``torch``: the package's ``torch`` attribute is its torch
backend module once that is imported (see ``corr_volume``).
"""

from __future__ import annotations

import operator

from torch import Tensor, float64, rand

from twins_rt.ops import _cases, _checks
from twins_rt.ops._spec import BenchCase, BenchInputs, Case, OpSpec, register
from twins_rt.ops._wiring import KernelCall, dispatch
from twins_rt.ops.corr_lookup import check_coords_dtype
from twins_rt.ops.ms_deform_attn import reference


def ms_deform_attn(value: Tensor, locations: Tensor, weights: Tensor, *, shapes,
                   backend: str | None = None) -> Tensor:
    """Bilinear samples of every level's value map at the given positions, weighted and summed.

    Args:
        value: ``(N, S, M, D)``: ``M`` heads of ``D`` channels at the ``S = sum H_l*W_l``
            positions of all levels (level ``l`` row-major after the levels before it).
        locations: ``(N, Q, M, L, P, 2)`` sampling positions ``(x, y)`` of each query, head,
            level and point, in ``[0, 1]`` of the level's map (outside: zero padding); the
            dtype of ``value``, or float32 for half-precision ``value`` (the kernels sample in
            float32; the reference rounds them to ``value``'s dtype, as Mask2Former does).
        weights: ``(N, Q, M, L, P)`` attention weights of the samples.
        shapes: the ``L`` levels' ``(H, W)``.

    Returns ``(N, Q, M*D)``; gradients flow to all three tensors.
    """
    _checks.tensor("value", value, ndim=4)
    _checks.tensor("locations", locations, ndim=6)
    _checks.tensor("weights", weights, ndim=5)
    _checks.same(("value", "weights"), (value, weights), shape=False)
    if locations.device != value.device:
        raise ValueError(f"locations must be on the device of value ({value.device}), got {locations.device}")
    check_coords_dtype(locations, value.dtype, "value", name="locations")
    try:  # operator.index: ints only (a float would be truncated; a tensor's int() syncs the device)
        levels = tuple((operator.index(h), operator.index(w)) for h, w in shapes)
    except (TypeError, ValueError):
        raise ValueError(f"shapes must be a sequence of (H, W) pairs of ints, got {shapes!r}") from None
    if not levels or any(h < 1 or w < 1 for h, w in levels):
        raise ValueError(f"shapes must hold at least one (H, W) with H, W >= 1, got {shapes!r}")
    n, s, m, _ = value.shape
    if sum(h * w for h, w in levels) != s:
        raise ValueError(f"value has S = {s} positions, but shapes {list(levels)} hold "
                         f"{sum(h * w for h, w in levels)}")
    q, p = locations.shape[1], locations.shape[4]
    if locations.shape != (n, q, m, len(levels), p, 2):
        raise ValueError(f"locations must be (N, Q, M, L, P, 2) = (N={n}, Q, M={m}, L={len(levels)}, P, 2), "
                         f"got {tuple(locations.shape)}")
    if weights.shape != locations.shape[:5]:
        raise ValueError(f"weights must be (N, Q, M, L, P) = {tuple(locations.shape[:5])}, got {tuple(weights.shape)}")

    def call(_backend: str) -> KernelCall | Tensor:
        if value.numel() == 0 or weights.numel() == 0:  # nothing to launch: the reference handles it
            return reference.ms_deform_attn(value, locations, weights, shapes=levels)
        return KernelCall((value, locations, weights), dict(shapes=[list(hw) for hw in levels]))

    return dispatch("ms_deform_attn", backend, device=value.device, dtype=value.dtype,
                    features=dict(levels=len(levels), queries=q, heads=m), call=call)


def _fake(value: Tensor, locations: Tensor, weights: Tensor, *, shapes) -> Tensor:
    return value.new_empty((value.shape[0], locations.shape[1], value.shape[2] * value.shape[3]))


def _inputs(gen, device, dtype, n: int, q: int, m: int, d: int, shapes: tuple[tuple[int, int], ...], p: int,
            spread: float = 1.0) -> dict:
    """Positions in ``[-spread/2 + 0.5, spread/2 + 0.5]`` of each map (``spread > 1``: some
    outside, where the zero padding reads), positive weights."""
    s = sum(h * w for h, w in shapes)
    loc = (rand((n, q, m, len(shapes), p, 2), generator=gen, dtype=float64) - 0.5) * spread + 0.5
    wgt = rand((n, q, m, len(shapes), p), generator=gen, dtype=float64) + 0.1
    return {"value": _cases.rand(gen, (n, s, m, d), device, dtype), "locations": loc.to(device=device, dtype=dtype),
            "weights": wgt.to(device=device, dtype=dtype)}


def _case(n: int, q: int, m: int, d: int, shapes: tuple[tuple[int, int], ...], p: int, spread: float = 1.2) -> Case:
    name = f"N{n}-Q{q}-M{m}-D{d}-P{p}-" + "_".join(f"{h}x{w}" for h, w in shapes)
    return Case("ms_deform_attn", name, lambda gen, device, dtype: _inputs(gen, device, dtype, n, q, m, d, shapes, p,
                                                                          spread),
                lambda x, be: ms_deform_attn(x["value"], x["locations"], x["weights"], shapes=shapes, backend=be),
                ("value", "locations", "weights"),
                lambda x: reference.ms_deform_attn(x["value"], x["locations"], x["weights"], shapes=shapes))


def _bench_inputs(*, device, dtype, generator, n: int, stride8: tuple[int, int], m: int, d: int, p: int) -> BenchInputs:
    h, w = stride8
    shapes = ((h, w), (h // 2, w // 2), (h // 4, w // 4))
    x = _inputs(generator, device, dtype, n, sum(a * b for a, b in shapes), m, d, shapes, p)
    for t in x.values():
        t.requires_grad_(True)
    return BenchInputs((x["value"], x["locations"], x["weights"]), {"shapes": shapes})


def _bench(label: str, n: int, stride8: tuple[int, int], **more) -> BenchCase:
    """The pixel decoder's call at ``label``: 3 levels at strides 8/16/32, every position a
    query, 8 heads of 32 channels, 4 points a level (Mask2Former's)."""
    h, w = stride8
    q = h * w + (h // 2) * (w // 2) + (h // 4) * (w // 4)
    return BenchCase("ms_deform_attn", f"{label}-N{n}", dict(n=n, stride8=stride8, m=8, d=32, p=4), _bench_inputs,
                     bytes_min=n * q * (2 * 256 + 8 * 3 * 4 * 3) * 4,  # value read + out written, loc + weights
                     **more)


BENCH_CASES = (_bench("640x320", 1, (40, 80), quick=True, benchmarks=frozenset({"ops", "ncu"})),
               _bench("640x320", 8, (40, 80), benchmarks=frozenset({"ops"})))

SPEC = register(OpSpec(
    name="ms_deform_attn", package=__name__, function=ms_deform_attn, reference=reference.ms_deform_attn,
    fake=_fake,
    cases={
        "gradcheck": lambda: [_case(1, 3, 2, 2, ((3, 4), (2, 2)), 2), _case(2, 2, 1, 3, ((2, 3),), 3)],
        "test": lambda: [_case(1, 7, 2, 4, ((5, 7), (3, 4), (2, 2)), 4), _case(2, 11, 3, 8, ((6, 5), (3, 3)), 2),
                         _case(2, 3, 2, 1, ((1, 6),), 1),
                         _case(1, 5, 8, 32, ((4, 9), (2, 5), (1, 3)), 4, spread=2.0),
                         _case(2, 4, 1, 5, ((1, 1), (7, 2), (2, 7), (3, 3)), 3)],
    },
    # Warp first on CUDA: on the H100 it beat the reference 3.6x in graph replay and inductor's
    # fused grid_sample kernels inside the compiled model (D-51)
    auto_priority={"cuda": ("warp", "torch")},
    tune_rank=5,
    bench_cases=BENCH_CASES,
))
