"""Linear attention: ``linear_attention(q, k, v, *, eps=1e-6, backend=None)``.

See ``../shared/spec/ops.md`` section 5. Kernel backends see 3-D ``(B', N, D)`` inputs:
a heads dimension is folded into the batch before the launch and unfolded after (the torch
backend gets the same 3-D call: the reference's einsums batch over the leading dimensions
either way).

This file never names the library ``torch``: the package's ``torch`` attribute is its torch
backend module once that is imported (see ``corr_volume``).
"""

from __future__ import annotations

from torch import Tensor

from twins_rt.ops import _cases, _checks
from twins_rt.ops._spec import BenchCase, BenchInputs, Case, OpSpec, register
from twins_rt.ops._wiring import KernelCall, dispatch
from twins_rt.ops.linear_attention import reference


def linear_attention(q: Tensor, k: Tensor, v: Tensor, *, eps: float = 1e-6,
                     backend: str | None = None) -> Tensor:
    """Non-causal linear attention with ``phi(x) = elu(x) + 1``.

    Args:
        q: ``(B, N, D)`` or ``(B, H, N, D)`` queries.
        k: ``(B, M, D)`` / ``(B, H, M, D)`` keys; ``v``: ``(B, M, E)`` / ``(B, H, M, E)``.
        eps: added to the normaliser, ``> 0``.

    Returns ``(B, N, E)`` (or ``(B, H, N, E)``); gradients flow to ``q``, ``k`` and ``v``.
    The Warp backend saves the output for its backward (as ``torch.sigmoid`` or ``torch.exp``
    do): modifying it in place before ``backward`` raises autograd's in-place error there.
    """
    _checks.tensor("q", q, ndim=(3, 4))
    _checks.tensor("k", k, ndim=q.dim())
    _checks.tensor("v", v, ndim=q.dim())
    _checks.same(("q", "k", "v"), (q, k, v), shape=False)
    batch = q.shape[:-2]
    if k.shape[:-2] != batch or v.shape[:-2] != batch:
        raise ValueError(f"q, k and v must share the leading (batch[, heads]) dimensions {tuple(batch)}, "
                         f"got k {tuple(k.shape)} and v {tuple(v.shape)}")
    if k.shape[-1] != q.shape[-1]:
        raise ValueError(f"k must have the feature size D = {q.shape[-1]} of q, got shape {tuple(k.shape)}")
    if v.shape[-2] != k.shape[-2]:
        raise ValueError(f"v must have the length M = {k.shape[-2]} of k, got shape {tuple(v.shape)}")
    if not isinstance(eps, (int, float)) or isinstance(eps, bool) or not eps > 0:
        raise ValueError(f"eps must be a positive float, got {eps!r}")
    n, d, m, e = q.shape[-2], q.shape[-1], k.shape[-2], v.shape[-1]
    bh = batch.numel()

    def call(_backend: str) -> KernelCall | Tensor:
        if bh == 0 or n == 0 or m == 0:  # nothing to launch: the reference handles empty inputs exactly
            return reference.linear_attention(q, k, v, eps=eps)
        return KernelCall((q.reshape(bh, n, d), k.reshape(bh, m, d), v.reshape(bh, m, e)), dict(eps=float(eps)),
                          post=lambda out: out.reshape(*batch, n, e))

    return dispatch("linear_attention", backend, device=q.device, dtype=q.dtype, features=dict(n=n, m=m, d=d, e=e),
                    call=call)


def _fake(q: Tensor, k: Tensor, v: Tensor, *, eps: float) -> Tensor:
    return q.new_empty((q.shape[0], q.shape[1], v.shape[2]))


def _case(lead: tuple[int, ...], n: int, m: int, d: int, e: int) -> Case:
    def build(gen, device, dtype):
        return {"q": _cases.rand(gen, (*lead, n, d), device, dtype),
                "k": _cases.rand(gen, (*lead, m, d), device, dtype),
                "v": _cases.rand(gen, (*lead, m, e), device, dtype)}

    name = "-".join(f"{a}{s}" for a, s in zip(("B", "H"), lead))
    return Case("linear_attention", f"{name}-N{n}-M{m}-D{d}-E{e}", build,
                lambda x, be: linear_attention(x["q"], x["k"], x["v"], backend=be), ("q", "k", "v"),
                lambda x: reference.linear_attention(x["q"], x["k"], x["v"]))


def _bench_inputs(*, device, dtype, generator, n: int, c: int) -> BenchInputs:
    q, k = (_cases.rand(generator, (1, n, c), device, dtype, scale=0.5).requires_grad_(True) for _ in range(2))
    v = _cases.rand(generator, (1, n, c), device, dtype).requires_grad_(True)
    return BenchInputs((q, k, v))


def _bench(n: int, c: int, **more) -> BenchCase:
    return BenchCase("linear_attention", f"N{n}-C{c}", dict(n=n, c=c), _bench_inputs,
                     bytes_min=4 * n * c * 4,  # q, k, v read once, out written once
                     flops=4 * n * c * c, **more)


# The backbone's attention stages at 640x320: tokens and channels per stage. Quick: ConvNeXt-T's
# four (the adapter's calls in the Tiny model: strides 4 to 32, C = 96 to 768), where the few
# tokens of the late stages leave a kernel few threads
BENCH_CASES = (
    _bench(12800, 96, quick=True, benchmarks=frozenset({"ops", "ncu"})), _bench(12800, 192, benchmarks=frozenset({"ops"})),
    _bench(3200, 192, quick=True, benchmarks=frozenset({"ops"})), _bench(3200, 384, benchmarks=frozenset({"ops"})),
    _bench(800, 384, quick=True, benchmarks=frozenset({"ops"})), _bench(800, 768, benchmarks=frozenset({"ops"})),
    _bench(200, 768, quick=True, benchmarks=frozenset({"ops"})),
)

SPEC = register(OpSpec(
    name="linear_attention", package=__name__, function=linear_attention, reference=reference.linear_attention,
    fake=_fake,
    cases={
        "gradcheck": lambda: [_case((2,), 5, 4, 3, 2), _case((1, 2), 3, 4, 2, 3)],
        "test": lambda: [_case((1,), 7, 5, 3, 4), _case((2,), 33, 17, 8, 8), _case((2, 3), 11, 9, 4, 6),
                         _case((1,), 40, 37, 64, 48)],
    },
    # H100 forward at the model's shapes: torch 0.22-0.28 ms vs warp 0.47-0.60 ms
    # (benchmarks/results/h100-2026-12-13-run1/ops.md); confirmed 0.199 vs 0.523 ms
    # (benchmarks/results/h100-2026-12-16-session2/part2/ops/ops.md)
    auto_priority={"cuda": ("torch",)},
    tune_rank=3,
    bench_cases=BENCH_CASES,
))
