"""The correctness matrix: every op x backend x dtype against the torch reference.

Shared by the test suite (``tests/test_ops.py``) and ``twins-rt check``. A :class:`Case`
builds fresh random inputs (never zeros) on a device in a dtype and calls one op through
any backend; :func:`compare` runs the backend and the reference on the same inputs and
reports the largest absolute and relative error of the output and of every gradient.

The reference runs in float32 for float16/bfloat16 inputs (upcast from the same rounded
values), so half-precision backends are judged against what their inputs allow.
Relative error is ``max|got - ref| / max(max|ref|, 1e-12)`` over the whole tensor.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import torch

from twins_rt import ops
from twins_rt._numerics import strict_fp32

# rtol on the max-normalised error, per dtype; float16 accumulates in float32 inside kernels.
TOLERANCE = {
    torch.float64: 1e-9,
    torch.float32: 2e-5,
    torch.float16: 5e-3,
    torch.bfloat16: 3e-2,
}


@dataclass
class Case:
    """One op call on one shape: ``build(gen, device, dtype)`` -> inputs, ``call(inputs, backend)``."""

    op: str
    id: str
    build: Callable[[torch.Generator, torch.device, torch.dtype], dict[str, torch.Tensor]]
    call: Callable[[dict[str, torch.Tensor], str | None], torch.Tensor]
    differentiable: tuple[str, ...]
    reference: Callable[[dict[str, torch.Tensor]], torch.Tensor]


@dataclass
class Result:
    op: str
    case: str
    backend: str
    device: str
    dtype: str
    errors: dict[str, tuple[float, float]] = field(default_factory=dict)  # name -> (abs, rel)
    passed: bool = True
    message: str = ""

    @property
    def worst_rel(self) -> float:
        return max((r for _, r in self.errors.values()), default=float("nan"))


def _rand(gen: torch.Generator, shape: tuple[int, ...], device: torch.device, dtype: torch.dtype,
          scale: float = 1.0) -> torch.Tensor:
    return (torch.randn(shape, generator=gen, dtype=torch.float64) * scale).to(device=device, dtype=dtype)


def make_coords(gen: torch.Generator, b: int, h: int, w: int, *, mode: str, radius: int,
                device: torch.device, dtype: torch.dtype) -> torch.Tensor:
    """Positions inside, outside and exactly on the borders of the level-0 image.

    Uniform over ``[-r-3, size+r+2]``; every third position is an exact integer drawn from
    ``{-1, 0, size-1, size, random}`` so zero fractions and border taps are exercised.
    """
    sizes = (w,) if mode == "stereo" else (w, h)
    chans = []
    for size in sizes:
        x = torch.rand((b, h, w), generator=gen, dtype=torch.float64) * (size + 2 * radius + 5) - radius - 3
        specials = torch.tensor([-1.0, 0.0, size - 1.0, float(size)], dtype=torch.float64)
        pick = torch.randint(0, 5, (b, h, w), generator=gen)
        exact = torch.where(pick < 4, specials[pick.clamp(max=3)],
                            torch.randint(0, size, (b, h, w), generator=gen).double())
        mask = (torch.arange(b * h * w).reshape(b, h, w) % 3) == 0
        chans.append(torch.where(mask, exact, x))
    return torch.stack(chans, dim=1).to(device=device, dtype=dtype)


# ---------------------------------------------------------------------------- shape tables
def _volume_case(mode: str, b: int, c: int, h: int, w: int) -> Case:
    def build(gen, device, dtype):
        return {"f1": _rand(gen, (b, c, h, w), device, dtype), "f2": _rand(gen, (b, c, h, w), device, dtype)}

    return Case("corr_volume", f"{mode}-B{b}-C{c}-H{h}-W{w}", build,
                lambda x, be: ops.corr_volume(x["f1"], x["f2"], mode=mode, backend=be), ("f1", "f2"),
                lambda x: ops.REFERENCES["corr_volume"](x["f1"], x["f2"], mode=mode))


def _level_shapes(mode: str, h: int, w: int, levels: int) -> list[tuple[int, ...]]:
    out, hh, ww = [], h, w
    for _ in range(levels):
        out.append((ww,) if mode == "stereo" else (hh, ww))
        hh, ww = hh // 2, ww // 2
    return out


def _lookup_case(mode: str, b: int, h: int, w: int, levels: int, radius: int) -> Case:
    def build(gen, device, dtype):
        inputs = {f"level{i}": _rand(gen, (b, h, w, *s), device, dtype)
                  for i, s in enumerate(_level_shapes(mode, h, w, levels))}
        inputs["coords"] = make_coords(gen, b, h, w, mode=mode, radius=radius, device=device, dtype=dtype)
        return inputs

    def call(x, be, fn=ops.corr_lookup):
        pyramid = [x[f"level{i}"] for i in range(levels)]
        return fn(pyramid, x["coords"], radius, mode=mode, backend=be)

    return Case("corr_lookup", f"{mode}-B{b}-H{h}-W{w}-L{levels}-r{radius}", build, call,
                tuple(f"level{i}" for i in range(levels)),
                lambda x: call(x, None, ops.REFERENCES["corr_lookup"]))


def _fused_case(mode: str, b: int, c: int, h: int, w: int, levels: int, radius: int) -> Case:
    def build(gen, device, dtype):
        return {"f1": _rand(gen, (b, c, h, w), device, dtype), "f2": _rand(gen, (b, c, h, w), device, dtype),
                "coords": make_coords(gen, b, h, w, mode=mode, radius=radius, device=device, dtype=dtype)}

    return Case("corr_lookup_fused", f"{mode}-B{b}-C{c}-H{h}-W{w}-L{levels}-r{radius}", build,
                lambda x, be: ops.corr_lookup_fused(x["f1"], x["f2"], x["coords"], levels, radius,
                                                    mode=mode, backend=be), ("f1", "f2"),
                lambda x: ops.REFERENCES["corr_lookup_fused"](x["f1"], x["f2"], x["coords"], levels, radius,
                                                              mode=mode))


def _attention_case(lead: tuple[int, ...], n: int, m: int, d: int, e: int) -> Case:
    def build(gen, device, dtype):
        return {"q": _rand(gen, (*lead, n, d), device, dtype), "k": _rand(gen, (*lead, m, d), device, dtype),
                "v": _rand(gen, (*lead, m, e), device, dtype)}

    name = "-".join(f"{a}{s}" for a, s in zip(("B", "H"), lead))
    return Case("linear_attention", f"{name}-N{n}-M{m}-D{d}-E{e}", build,
                lambda x, be: ops.linear_attention(x["q"], x["k"], x["v"], backend=be), ("q", "k", "v"),
                lambda x: ops.REFERENCES["linear_attention"](x["q"], x["k"], x["v"]))


def _sqdiff_case(k: int, b: int, d: int, h: int, w: int) -> Case:
    def build(gen, device, dtype):
        return {"preds": _rand(gen, (k, b, d, h, w), device, dtype, scale=3.0)}

    return Case("pairwise_sqdiff", f"K{k}-B{b}-D{d}-H{h}-W{w}", build,
                lambda x, be: ops.pairwise_sqdiff(x["preds"], backend=be), ("preds",),
                lambda x: ops.REFERENCES["pairwise_sqdiff"](x["preds"]))


def _sqdiff_linear_case(k: int, b: int, d: int, h: int, w: int, o: int, bias: bool) -> Case:
    p = k * (k - 1) // 2

    def build(gen, device, dtype):
        x = {"preds": _rand(gen, (k, b, d, h, w), device, dtype, scale=3.0),
             "weight": _rand(gen, (o, p * d), device, dtype, scale=1.0 / math.sqrt(p * d))}
        if bias:
            x["bias"] = _rand(gen, (o,), device, dtype)
        return x

    return Case("pairwise_sqdiff_linear", f"K{k}-B{b}-D{d}-H{h}-W{w}-O{o}-{'bias' if bias else 'nobias'}",
                build, lambda x, be: ops.pairwise_sqdiff_linear(x["preds"], x["weight"], x.get("bias"), backend=be),
                ("preds", "weight", "bias") if bias else ("preds", "weight"),
                lambda x: ops.REFERENCES["pairwise_sqdiff_linear"](x["preds"], x["weight"], x.get("bias")))


def cases(size: str = "test") -> list[Case]:
    """The shape tables. ``size="test"`` is the suite's; ``"gradcheck"`` the tiny float64 ones."""
    if size == "gradcheck":
        return [
            _volume_case("stereo", 2, 3, 2, 5), _volume_case("flow", 1, 3, 3, 4),
            _lookup_case("stereo", 2, 2, 7, 2, 1), _lookup_case("flow", 1, 3, 5, 2, 1),
            _fused_case("stereo", 1, 3, 2, 7, 2, 1), _fused_case("flow", 1, 2, 4, 5, 2, 1),
            _attention_case((2,), 5, 4, 3, 2), _attention_case((1, 2), 3, 4, 2, 3),
            _sqdiff_case(3, 2, 2, 2, 3), _sqdiff_linear_case(4, 1, 2, 2, 3, 3, True),
        ]
    if size != "test":
        raise ValueError(f"size must be 'test' or 'gradcheck', got {size!r}")
    return [
        _volume_case("stereo", 1, 4, 3, 5), _volume_case("stereo", 2, 16, 5, 7),
        _volume_case("stereo", 2, 33, 4, 70), _volume_case("flow", 2, 8, 5, 7),
        _volume_case("flow", 1, 33, 4, 9),
        _lookup_case("stereo", 2, 3, 13, 3, 4), _lookup_case("stereo", 1, 4, 7, 1, 0),
        _lookup_case("stereo", 2, 5, 16, 3, 1), _lookup_case("flow", 2, 5, 7, 1, 0),
        _lookup_case("flow", 1, 6, 9, 3, 4), _lookup_case("flow", 2, 8, 8, 2, 2),
        _fused_case("stereo", 2, 8, 3, 13, 3, 4), _fused_case("stereo", 1, 5, 4, 7, 1, 0),
        _fused_case("stereo", 2, 33, 5, 17, 3, 1), _fused_case("stereo", 1, 4, 2, 37, 5, 2),
        _fused_case("stereo", 1, 3, 2, 203, 3, 4), _fused_case("stereo", 1, 2, 1, 1100, 2, 1),
        _fused_case("flow", 2, 4, 5, 7, 1, 0),
        _fused_case("flow", 1, 8, 6, 9, 3, 4), _fused_case("flow", 2, 5, 8, 8, 2, 2),
        _attention_case((1,), 7, 5, 3, 4), _attention_case((2,), 33, 17, 8, 8),
        _attention_case((2, 3), 11, 9, 4, 6), _attention_case((1,), 40, 37, 64, 48),
        _sqdiff_case(2, 1, 1, 3, 5), _sqdiff_case(3, 2, 2, 5, 7), _sqdiff_case(22, 1, 1, 4, 6),
        _sqdiff_linear_case(2, 1, 1, 3, 5, 1, False), _sqdiff_linear_case(3, 2, 2, 5, 7, 7, True),
        _sqdiff_linear_case(22, 1, 1, 4, 6, 64, True), _sqdiff_linear_case(5, 2, 2, 9, 9, 16, False),
    ]


# ---------------------------------------------------------------------------- comparison
def run_case(case: Case, inputs: dict[str, torch.Tensor], backend: str | None,
             grad_out: torch.Tensor | None, reference: bool = False) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """Output and gradients (of ``sum(out * grad_out)``) for one backend or the reference."""
    leaves = {n: t.detach().clone().requires_grad_(n in case.differentiable) for n, t in inputs.items()}
    out = case.reference(leaves) if reference else case.call(leaves, backend)
    if grad_out is None:
        return out.detach(), {}
    names = list(case.differentiable)
    grads = torch.autograd.grad(out, [leaves[n] for n in names], grad_out.to(out.dtype), allow_unused=True)
    missing = [n for n, g in zip(names, grads) if g is None]
    if missing:
        raise RuntimeError(f"{case.op}[{case.id}] via {backend}: no gradient reached {missing}")
    return out.detach(), dict(zip(names, grads))


def error(got: torch.Tensor, ref: torch.Tensor) -> tuple[float, float]:
    got, ref = got.double(), ref.double()
    if got.shape != ref.shape:
        return math.inf, math.inf
    if not torch.isfinite(got).all():
        return math.nan, math.nan
    abs_err = (got - ref).abs().max().item() if got.numel() else 0.0
    scale = ref.abs().max().item() if ref.numel() else 0.0
    return abs_err, abs_err / max(scale, 1e-12)


def compare(case: Case, backend: str, *, device: torch.device | str = "cpu", dtype: torch.dtype = torch.float32,
            seed: int = 0, backward: bool = True) -> Result:
    """Run ``case`` through ``backend`` and the reference on the same random inputs.

    The reference runs in float64 on the inputs' own values (upcast exactly) whatever
    ``dtype`` is (decision), so an error is the backend's against the exact result, not
    against the rounding of a float32 reference: at ``W = 1100`` the float32 volume +
    pyramid + lookup reference is off by up to 5.3e-5 relative (its interpolation weights
    come from positions near 1100, where float32 steps 1.2e-4), the float32 kernels by 1e-7,
    so a float32 reference failed correct kernels at some seeds. ``grad_out`` is drawn in
    ``dtype`` (the reference gets the same values)."""
    device = torch.device(device)
    gen = torch.Generator().manual_seed(seed)
    inputs = case.build(gen, device, dtype)
    ref_inputs = {n: t.to(torch.float64) for n, t in inputs.items()}
    res = Result(case.op, case.id, backend, device.type, str(dtype).removeprefix("torch."))
    with strict_fp32():
        ref_out, _ = run_case(case, ref_inputs, None, None, reference=True)
        grad_out = _rand(gen, tuple(ref_out.shape), device, dtype) if backward else None
        ref_out, ref_grads = run_case(case, ref_inputs, None, grad_out, reference=True)
        out, grads = run_case(case, inputs, backend, grad_out)
    if out.dtype != dtype:
        res.passed, res.message = False, f"output dtype {out.dtype}, expected {dtype}"
    res.errors["out"] = error(out, ref_out)
    for name, g in grads.items():
        res.errors[f"d{name}"] = error(g, ref_grads[name])
    tol = TOLERANCE[dtype]
    bad = [n for n, (_, rel) in res.errors.items() if not rel <= tol]
    if bad:
        res.passed = False
        res.message = (res.message + "; " if res.message else "") + f"rel error above {tol:g} in {', '.join(bad)}"
    return res


def backends_for(op: str) -> list[str]:
    """Backends that have a kernel path for ``op`` distinct from the reference."""
    names = [n for n in ops.BACKENDS if n != "torch"]
    return (["torch"] + names) if op == "corr_lookup_fused" else names


# ---------------------------------------------------------------------------- the matrix
DEFAULT_DTYPES = {"cpu": (torch.float32, torch.float64), "cuda": (torch.float32, torch.float16)}


@dataclass(frozen=True)
class Row:
    """One line of the ``twins-rt check`` table: an op x backend x device x dtype, worst case."""

    op: str
    backend: str
    device: str
    dtype: str
    cases: int
    out_abs: float
    out_rel: float
    grad_abs: float
    grad_rel: float
    passed: bool
    message: str

    def as_dict(self) -> dict[str, object]:
        return dict(self.__dict__)


def _aggregate(results: list[Result]) -> Row:
    r0 = results[0]
    out = [r.errors.get("out", (math.nan, math.nan)) for r in results]
    grads = [v for r in results for k, v in r.errors.items() if k != "out"]
    failed = [r for r in results if not r.passed]
    msg = "; ".join(f"{r.case}: {r.message}" for r in failed[:3])
    return Row(r0.op, r0.backend, r0.device, r0.dtype, len(results), _worst(out, 0), _worst(out, 1),
               _worst(grads, 0), _worst(grads, 1), not failed, msg)


def _worst(errors: list[tuple[float, float]], index: int) -> float:
    """Largest error, NaN (a non-finite output) counting as the worst of all."""
    values = [e[index] for e in errors]
    if any(v != v for v in values):
        return math.nan
    return max(values, default=0.0)


def run_matrix(*, devices: list[str], backends: list[str] | None = None,
               dtypes: dict[str, tuple[torch.dtype, ...]] | None = None, ops_filter: list[str] | None = None,
               progress: bool = True) -> list[Row]:
    """Run every case for every (backend, device, dtype) the backend declares; one row each.

    A backend that cannot run on a device (not installed, dtype not declared) is reported
    as a failed row with its reason, unless it does not declare the device or dtype at all.
    """
    from tqdm import tqdm

    dtypes = dtypes or DEFAULT_DTYPES
    jobs = []
    for device in devices:
        for case in cases():
            if ops_filter and case.op not in ops_filter:
                continue
            for backend in backends_for(case.op):
                if backends and backend not in backends:
                    continue
                declared = ops.BACKENDS[backend].dtypes.get(device, ())
                for dtype in dtypes.get(device, ()):
                    if dtype in declared:
                        jobs.append((case, backend, device, dtype))
    groups: dict[tuple[str, str, str, str], list[Result]] = {}
    for case, backend, device, dtype in tqdm(jobs, desc="check", disable=not progress, unit="case"):
        try:
            res = compare(case, backend, device=device, dtype=dtype)
        except (ops.BackendError, RuntimeError, ValueError, TypeError) as exc:
            res = Result(case.op, case.id, backend, device, str(dtype).removeprefix("torch."), passed=False,
                         message=f"{type(exc).__name__}: {str(exc).splitlines()[0]}")
        groups.setdefault((case.op, backend, device, res.dtype), []).append(res)
    return [_aggregate(v) for v in groups.values()]


def format_table(rows: list[Row]) -> str:
    """Markdown table of the matrix."""
    head = "| op | backend | device | dtype | cases | out abs | out rel | grad abs | grad rel | result |"
    lines = [head, "|" + "---|" * 10]
    for r in rows:
        lines.append(f"| {r.op} | {r.backend} | {r.device} | {r.dtype} | {r.cases} | {r.out_abs:.2e} | "
                     f"{r.out_rel:.2e} | {r.grad_abs:.2e} | {r.grad_rel:.2e} | "
                     f"{'pass' if r.passed else 'FAIL: ' + r.message} |")
    return "\n".join(lines)
