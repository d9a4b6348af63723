"""The correctness matrix: every op x backend x dtype against the torch reference.

Shared by the test suite (``tests/test_ops.py``) and ``twins-rt check``. The cases are the
registered ops' own (``OpSpec.cases``, in each op's folder). A :class:`Case` builds fresh
random inputs (never zeros) on a device in a dtype and calls one op through any backend;
:func:`compare` runs the backend and the reference on the same inputs and reports the
largest absolute and relative error of the output and of every gradient.

The reference runs in float32 for float16/bfloat16 inputs (upcast from the same rounded
values), so half-precision backends are judged against what their inputs allow.
Relative error is ``max|got - ref| / max(max|ref|, 1e-12)`` over the whole tensor.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch

from twins_rt import ops
from twins_rt._numerics import strict_fp32
from twins_rt.ops import _spec
from twins_rt.ops._cases import rand
from twins_rt.ops._spec import CASE_SIZES, Case  # Case is part of this module's API (benchmarks type with it)

# rtol on the max-normalised error, per dtype; float16 accumulates in float32 inside kernels.
TOLERANCE = {
    torch.float64: 1e-9,
    torch.float32: 2e-5,
    torch.float16: 5e-3,
    torch.bfloat16: 3e-2,
}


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


# ---------------------------------------------------------------------------- shape tables
def cases(size: str = "test") -> list[Case]:
    """The shape tables: every registered op's cases (``OpSpec.cases``), op by op in
    registration order. ``size="test"`` is the suite's; ``"gradcheck"`` the tiny float64 ones."""
    if size not in CASE_SIZES:
        raise ValueError(f"size must be {' or '.join(repr(s) for s in CASE_SIZES)}, got {size!r}")
    return [case for spec in _spec.specs() if size in spec.cases for case in spec.cases[size]()]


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
        grad_out = rand(gen, tuple(ref_out.shape), device, dtype) if backward else None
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
    """Backends that implement ``op`` with a path distinct from the reference: the kernel
    backends, and ``torch`` where the op's spec says its torch module is not the reference
    (``OpSpec.verify_torch``)."""
    spec = _spec.get(op)
    return [n for n, b in ops.BACKENDS.items()
            if b.implements(op) and (not b.torch_autograd or spec.verify_torch)]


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
