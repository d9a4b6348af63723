"""Peak memory of the fused ops against their references, measured on the CPU.

The kernels' memory targets (fused stereo lookup <= 1/4 of the reference volume + pyramid +
lookup, fused flow lookup <= 1/20, ``pairwise_sqdiff_linear`` <= 1/10) are about what the
ops' forwards allocate. Every backend measured here allocates its outputs and temporaries
through torch, and the forwards allocate the same on the CPU as on CUDA (backward passes
can differ: Warp's pairwise weight gradient allocates split partials on CUDA only); this
script replays them on
the CPU, at the benchmark shapes of ``bench_ops.py``, and takes the peak from torch's
profiler (the raw ``[memory]`` records, +bytes at each allocation and -bytes at each free,
in time order): the peak of the running sum during the call, above what was allocated
before it, which is what ``bench_ops.peak_mb`` reads from the CUDA allocator.

    python benchmarks/op_memory.py --out benchmarks/results/cpu-<date>-op-memory

What it cannot see, so a GPU run stays the measurement of record: the CUDA caching
allocator's rounding (blocks of 512 bytes), cuDNN / cuBLAS workspaces the reference's
convolution or matmul takes on CUDA, and float16 cases (CPU kernels run float32 here).
OpenCL is left out: its scratch buffers are pyopencl allocations, invisible to torch
(``tests/test_ops_memory.py`` bounds its resident memory instead).
"""

from __future__ import annotations

import argparse
import json
import platform
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import torch
from torch.profiler import ProfilerActivity, profile

from twins_rt import ops
from twins_rt._files import write_text_atomic
from twins_rt.ops._spec import BenchCase, bench_cases
from twins_rt.ops._spec import get as op_spec


def targets() -> dict[str, float | None]:
    """The target bound on (op's forward peak) / (reference's forward peak), per row key (the
    bench cases' ``memory`` label); ``None`` where a case has no target."""
    return {c.label("memory"): c.memory_target for c in bench_cases(benchmark="memory")}


#: :func:`targets` of the ops registered when this script was imported
TARGETS = targets()


@dataclass
class Row:
    op: str
    case: str
    variant: str
    peak_fwd_mb: float | None = None
    peak_fwd_bwd_mb: float | None = None
    error: str = ""


def peak_bytes(fn: Callable[[], object]) -> int:
    """Peak of torch's allocations during ``fn()`` above what was allocated before it (CPU)."""
    with profile(activities=[ProfilerActivity.CPU], profile_memory=True) as prof:
        out = fn()
        del out  # freed inside the profiled region: a later call's peak starts from the same base
    records = sorted((e.start_ns(), e.nbytes()) for e in prof.profiler.kineto_results.events()
                     if e.name() == "[memory]" and e.device_type() == torch.autograd.DeviceType.CPU)
    level = peak = 0
    for _, nbytes in records:
        level += nbytes
        peak = max(peak, level)
    return peak


def cases(*, small: bool) -> list[tuple[str, str, Callable[[str], tuple[Callable, tuple]]]]:
    """``(op, case, make)`` of the bench cases this script runs (``benchmark="memory"``):
    ``make(variant)`` -> (forward closure, leaves). ``small`` takes each case's shrunken
    ``small`` case (shapes 4x smaller per side, for tests); the default is bench_ops' cases."""
    out = []
    for case in bench_cases(benchmark="memory"):
        run = case.small if small and case.small is not None else case
        out.append((case.label("memory"), run.name, _maker(run)))
    return out


def _maker(case: BenchCase) -> Callable[[str], tuple[Callable, tuple]]:
    spec = op_spec(case.op)

    def make(variant: str) -> tuple[Callable, tuple]:
        x = case.build("cpu", generator=torch.Generator().manual_seed(0))
        if variant == "reference":
            return (lambda: spec.reference(*x.args, **x.kwargs)), x.leaves
        return (lambda: spec.function(*x.args, **x.kwargs, backend=variant)), x.leaves
    return make


def measure(op: str, case: str, variant: str, make: Callable) -> Row:
    row = Row(op, case, variant)
    try:
        fwd, leaves = make(variant)
        with torch.no_grad():
            fwd()  # warm-up: kernel modules loaded, launches recorded
            row.peak_fwd_mb = peak_bytes(fwd) / 2**20
        out = fwd()
        grad = torch.randn_like(out)
        del out

        def step():
            torch.autograd.backward(fwd(), grad)
            for t in leaves:
                t.grad = None

        step()
        row.peak_fwd_bwd_mb = peak_bytes(step) / 2**20
    except (RuntimeError, ValueError, ops.BackendError) as exc:  # keep the row; say why
        row.error = f"{type(exc).__name__}: {str(exc).splitlines()[0][:200]}"
    return row


def to_markdown(rows: list[Row], meta: dict) -> str:
    lines = [f"# Peak memory of the fused ops on the CPU ({meta['machine']})", "",
             f"torch {meta['torch']}; `benchmarks/op_memory.py` (torch profiler allocation records, peak above "
             "the inputs). Ratio = forward peak / the reference's forward peak; the target is the kernels' memory target. "
             "Same allocations as on CUDA except the caching allocator's 512-byte rounding and library "
             "workspaces: a GPU run (`bench_ops.py`) is the measurement of record.", "",
             "| op | case | variant | peak fwd MB | peak fwd+bwd MB | fwd ratio | fwd+bwd ratio | target | result |",
             "|---|---|---|---|---|---|---|---|---|"]
    bounds = targets()
    for r in rows:
        ref = next((x for x in rows if x.op == r.op and x.variant == "reference"), None)
        f = (lambda v: "-" if v is None else f"{v:.2f}")

        def ratio(a, b):
            return None if a is None or not b else a / b

        fr = ratio(r.peak_fwd_mb, ref and ref.peak_fwd_mb)
        br = ratio(r.peak_fwd_bwd_mb, ref and ref.peak_fwd_bwd_mb)
        target = bounds.get(r.op)
        if target is None:
            result = "-"
        else:
            result = "-" if r.variant == "reference" or fr is None else ("met" if fr <= target else "missed")
        lines.append(f"| {r.op} | {r.case} | {r.variant} | {f(r.peak_fwd_mb)} | {f(r.peak_fwd_bwd_mb)} | "
                     f"{'-' if fr is None else f'{fr:.3f}'} | {'-' if br is None else f'{br:.3f}'} | "
                     f"{'-' if target is None else f'<= {target:.3g}'} | {result if not r.error else r.error} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, required=True, help="folder for op_memory.json and op_memory.md")
    p.add_argument("--backends", default="torch,warp", help="comma-separated, besides the reference")
    p.add_argument("--small", action="store_true", help="shapes 4x smaller per side (tests)")
    args = p.parse_args(argv)
    variants = ["reference"] + [b for b in args.backends.split(",") if b]
    unknown = [b for b in variants[1:] if b not in ops.BACKENDS or b == "opencl"]
    if unknown:
        p.error(f"--backends: expected names from {sorted(set(ops.BACKENDS) - {'opencl'})}, got {unknown}")
    rows = [measure(op, case, v, make) for op, case, make in cases(small=args.small) for v in variants]
    meta = {"machine": f"{platform.machine()}, {torch.get_num_threads()} threads", "torch": torch.__version__,
            "device": "cpu"}
    args.out.mkdir(parents=True, exist_ok=True)
    write_text_atomic(args.out / "op_memory.json", json.dumps({"meta": meta, "rows": [asdict(r) for r in rows]},
                                                              indent=1))
    md = to_markdown(rows, meta)
    write_text_atomic(args.out / "op_memory.md", md)
    print(md)
    return 0 if not any(r.error for r in rows) else 1


if __name__ == "__main__":
    raise SystemExit(main())
