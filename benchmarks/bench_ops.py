"""Op benchmarks at the model's real shapes: every backend against the torch reference.

Forward and forward+backward time (CUDA events, warm-up, median / p10 / p90 of >= 20
runs), peak memory (torch's allocator: every backend allocates its outputs and
temporaries through torch), achieved GB/s or TFLOP/s, and the fraction of this device's
own limits measured in the same run (device-to-device copy bandwidth, matmul rate).

    python benchmarks/bench_ops.py --out benchmarks/results/<device>   # JSON + markdown + PNG

Runs on CUDA. The OpenCL backend on a CUDA tensor stages data through host memory (there
is no zero-copy between torch CUDA tensors and OpenCL buffers): its rows include those
transfers and are labelled so. Each OpenCL row is also timed from OpenCL's own profiling
events (:func:`opencl_split`): the kernels' device time beside the staging copies' time, so
the same op's Warp and OpenCL kernels compare on one GPU (the second table of ``ops.md``).
Every CUDA row (reference, torch, Warp) is also timed as a forward replayed from a CUDA graph
(:func:`graph_time`): the GPU time of its kernels without the host's launch work, which is
how a deployment profile with ``cuda_graph = true`` runs them (the third table). An op row
whose eager time is far above its graph time is bound by launch overhead, not its kernels.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import torch

from twins_rt import ops
from twins_rt.ops._spec import BenchCase, BenchInputs, bench_cases
from twins_rt.ops._spec import get as op_spec
from twins_rt._files import write_text_atomic
from twins_rt.deploy.timing import Latency as Timing
from twins_rt.deploy.timing import measure_latency


@dataclass
class Row:
    group: str
    case: str
    variant: str
    fwd: Timing | None = None
    fwd_bwd: Timing | None = None
    peak_fwd_mb: float | None = None
    peak_fwd_bwd_mb: float | None = None
    bytes_min: float | None = None
    flops: float | None = None
    achieved: str = ""
    fraction_of_limit: float | None = None
    error: str = ""
    extra: dict = field(default_factory=dict)


def cuda_time(fn: Callable[[], object], *, warmup: int = 5, runs: int = 30, max_seconds: float = 8.0) -> Timing:
    """Median / p10 / p90 of CUDA-event-timed calls (``twins_rt.deploy.timing``), >= 20 runs
    unless ``max_seconds`` runs out first."""
    return measure_latency(fn, device=torch.device("cuda"), warmup=warmup, runs=runs, max_seconds=max_seconds,
                           min_runs=20)


def graph_time(fwd: Callable[[], object], *, runs: int, calls: int = 10) -> Timing:
    """Forward time per call replayed from a CUDA graph of ``calls`` back-to-back forwards
    (no grad), captured as the engine captures (``twins_rt.deploy.capture.capture_graph``: a side
    stream, Warp's external capture): the kernels' GPU time without the host's per-launch work. The
    graph's own launch is spread over ``calls``; the Latency fields are per call."""
    with torch.no_grad():  # warm-up on the capture stream: modules loaded, launches recorded
        return _replay_time(fwd, runs=runs, calls=calls, what=f"{calls} forwards")


def graph_step_time(fwd: Callable[[], object], leaves: tuple[torch.Tensor, ...], grad: torch.Tensor, *,
                    runs: int, calls: int = 10) -> Timing:
    """Forward + backward time per call replayed from a CUDA graph of ``calls`` back-to-back
    steps (``torch.autograd.grad`` of the forward against ``grad``, so no ``.grad`` is
    accumulated): the backward's kernels without the host's launch work."""
    return _replay_time(lambda: torch.autograd.grad(fwd(), leaves, grad), runs=runs, calls=calls,
                        what=f"{calls} forward + backward steps")


def _replay_time(call: Callable[[], object], *, runs: int, calls: int, what: str) -> Timing:
    """Per-call time of ``call`` run ``calls`` times in a row inside one captured CUDA graph."""
    from twins_rt.deploy.capture import capture_graph

    def calls_in_a_row():
        for _ in range(calls):
            call()

    graph = capture_graph(calls_in_a_row, warmup=1, what=what).graph
    t = cuda_time(graph.replay, runs=runs)
    del graph
    return Timing(median_ms=t.median_ms / calls, p10_ms=t.p10_ms / calls, p90_ms=t.p90_ms / calls,
                  p99_ms=t.p99_ms / calls, mean_ms=t.mean_ms / calls, runs=t.runs)


def peak_mb(fn: Callable[[], object]) -> float:
    """Peak bytes allocated by torch during ``fn`` above what was allocated before, in MB."""
    torch.cuda.synchronize()
    base = torch.cuda.memory_allocated()
    torch.cuda.reset_peak_memory_stats()
    out = fn()
    torch.cuda.synchronize()
    peak = torch.cuda.max_memory_allocated() - base
    del out
    return peak / 2**20


def device_limits() -> dict[str, float]:
    """Copy bandwidth (read + write bytes over time) and fp32 / fp16 / tf32 matmul rates."""
    n = 1 << 28  # 1 GiB of float32
    x = torch.randn(n, device="cuda")
    y = torch.empty_like(x)
    t = cuda_time(lambda: y.copy_(x), warmup=3, runs=20)
    copy_gbs = 2 * n * 4 / (t.median_ms * 1e-3) / 1e9
    del x, y
    limits = {"copy_GBps": copy_gbs}
    m = 8192
    for name, dtype, tf32 in (("matmul_fp32_TFLOPs", torch.float32, False), ("matmul_tf32_TFLOPs", torch.float32, True),
                              ("matmul_fp16_TFLOPs", torch.float16, False)):
        torch.backends.cuda.matmul.allow_tf32 = tf32
        a = torch.randn(m, m, device="cuda", dtype=dtype)
        b = torch.randn(m, m, device="cuda", dtype=dtype)
        t = cuda_time(lambda: a @ b, warmup=3, runs=20)
        limits[name] = 2 * m**3 / (t.median_ms * 1e-3) / 1e12
    torch.backends.cuda.matmul.allow_tf32 = False
    return limits


def measure(row: Row, make: Callable[[], tuple[Callable, tuple[torch.Tensor, ...]]], *, backward: bool,
            runs: int) -> Row:
    """``make()`` -> (forward closure, leaf tensors that take gradients)."""
    try:
        fwd, leaves = make()
        with torch.no_grad():
            row.fwd = cuda_time(fwd, runs=runs)
            row.peak_fwd_mb = peak_mb(fwd)
        if backward and leaves:
            out = fwd()
            grad = torch.randn_like(out)
            del out

            def step():
                o = fwd()
                torch.autograd.backward(o, grad)
                for t in leaves:
                    t.grad = None

            row.fwd_bwd = cuda_time(step, runs=runs)
            row.peak_fwd_bwd_mb = peak_mb(step)
        if row.variant == "opencl":
            try:
                row.extra.update(opencl_split(fwd, step if backward and leaves else None))
            except Exception as exc:  # noqa: BLE001 (pyopencl's errors are not RuntimeErrors): keep the row
                row.extra["opencl_split_error"] = _short(exc)
        else:  # host-staged OpenCL calls synchronise: they cannot be captured
            try:
                row.extra["fwd_graph"] = asdict(graph_time(fwd, runs=runs))
            except (RuntimeError, ValueError, ops.BackendError) as exc:  # keep the row; say why
                row.extra["fwd_graph_error"] = _short(exc)
            if backward and leaves:
                try:
                    row.extra["fwd_bwd_graph"] = asdict(graph_step_time(fwd, leaves, grad, runs=runs))
                except (RuntimeError, ValueError, ops.BackendError) as exc:
                    row.extra["fwd_bwd_graph_error"] = _short(exc)
    except (torch.cuda.OutOfMemoryError, RuntimeError, ValueError, ops.BackendError) as exc:
        row.error = _short(exc)
        torch.cuda.empty_cache()
    return row


def _short(exc: BaseException) -> str:
    """An error for a table cell: its type and the first line of its message."""
    return f"{type(exc).__name__}: {str(exc).splitlines()[0][:200]}"


def opencl_split(fwd: Callable[[], object], step: Callable[[], object] | None = None, *,
                 repeat: int = 10) -> dict[str, float]:
    """Device time of an OpenCL op call's kernels beside its host<->device staging copies, in ms.

    From ``CL_PROFILING_COMMAND_START/END`` of every launch and copy
    (``_opencl_runtime.time_launches``, median over ``repeat``): ``fwd_kernel_ms``,
    ``fwd_transfer_ms``, ``fwd_wall_ms`` and, with ``step`` (forward + backward), the same
    with ``fwd_bwd_``. The kernel time is what the kernels would take on buffers already
    resident on the device; on a zero-copy device (PoCL on the CPU) the transfers are 0.
    """
    from twins_rt.ops import _opencl_runtime as clrt

    out: dict[str, float] = {}
    for prefix, fn in (("fwd", fwd), ("fwd_bwd", step)):
        if fn is None:
            continue
        with torch.no_grad() if prefix == "fwd" else contextlib.nullcontext():
            t = clrt.time_launches(fn, repeat=repeat, warmup=2)
        out.update({f"{prefix}_kernel_ms": 1e3 * t["kernel_s"], f"{prefix}_transfer_ms": 1e3 * t["transfer_s"],
                    f"{prefix}_wall_ms": 1e3 * t["wall_s"]})
    return out


class RowSink(list):
    """The run's rows; every row added rewrites the tables (``write_tables``), so a run cut
    short inside a group (the device scripts' time limits) keeps every row it finished."""

    def __init__(self, meta: dict, out: Path):
        super().__init__()
        self.meta, self.out = meta, out

    def append(self, row: Row) -> None:
        super().append(row)
        write_tables(self, self.meta, self.out)

    def extend(self, rows) -> None:
        super().extend(rows)
        write_tables(self, self.meta, self.out)

    def __iadd__(self, rows):
        self.extend(rows)
        return self


# ----------------------------------------------------------------------------- groups
#: ``--groups`` names -> the ops each one benchmarks. Decision: the shapes are the specs' bench
#: cases (``twins_rt.ops._spec.bench_cases``), not a table here; an op with bench cases outside
#: these groups is a group of its own, named after the op.
GROUPS = {"corr": ("corr_lookup_fused", "corr_volume"), "attention": ("linear_attention",),
          "pairwise": ("pairwise_sqdiff_linear",)}


def groups() -> dict[str, tuple[str, ...]]:
    """Every group: :data:`GROUPS`, then one per other op that has bench cases."""
    out = dict(GROUPS)
    grouped = {op for members in GROUPS.values() for op in members}
    for case in bench_cases(benchmark="ops"):
        if case.op not in grouped:
            out.setdefault(case.op, (case.op,))
    return out


def cases(group: str | None = None, *, quick: bool = False) -> list[BenchCase]:
    """The cases of ``group`` (``None``: every group, in order) in the order of their rows: the
    group's ops in turn, each op's cases in its spec's order, and a case with ``beside`` right
    after the case it names (a volume after the lookup of its shape)."""
    table = groups()
    if group is not None and group not in table:
        raise ValueError(f"group must be one of {sorted(table)}, got {group!r}")
    out: list[BenchCase] = []
    for g in [group] if group is not None else list(table):
        members = [c for op in table[g] for c in bench_cases(op, quick=quick, benchmark="ops")]
        names = {c.name for c in members}
        anchored = [c for c in members if c.beside in names]
        for c in members:
            if c not in anchored:
                out.append(c)
                out += [b for b in anchored if b.beside == c.name]
    return out


def _inputs(case: BenchCase, device: torch.device) -> BenchInputs:
    # every variant of a case gets the same inputs
    return case.build(device, generator=torch.Generator().manual_seed(0))


def _op_variant(case: BenchCase, variant: str, device: torch.device) -> Callable[[], tuple[Callable, tuple]]:
    """``make`` for :func:`measure`: the op's reference or its public function on ``variant``."""
    spec = op_spec(case.op)

    def make():
        x = _inputs(case, device)
        if variant == "reference":
            return (lambda: spec.reference(*x.args, **x.kwargs)), x.leaves
        return (lambda: spec.function(*x.args, **x.kwargs, backend=variant)), x.leaves
    return make


def _matmul_baseline(case: BenchCase, device: torch.device) -> Callable[[], tuple[Callable, tuple]]:
    """corr_volume's bar: a bare batched ``torch.matmul`` of the same shape (cuBLAS)."""
    def make():
        f1, f2 = _inputs(case, device).args[:2]
        _, c, h, w = f1.shape
        a = f1.detach().permute(0, 2, 3, 1).reshape(h, w, c).contiguous()
        b = f2.detach().permute(0, 2, 1, 3).reshape(h, c, w).contiguous()
        return (lambda: torch.matmul(a, b)), ()
    return make


#: op -> baseline variant -> its ``make``: rows timed beside the op's variants, without backward
BASELINES: dict[str, dict[str, Callable[[BenchCase, torch.device], Callable]]] = {
    "corr_volume": {"torch.matmul": _matmul_baseline},
}


def _matmul_limit(limits: dict, dtype: torch.dtype) -> float:
    """This device's matmul rate (TFLOP/s, measured in the run) for ``dtype`` inputs."""
    return limits["matmul_fp16_TFLOPs" if dtype == torch.float16 else "matmul_fp32_TFLOPs"]


def _achieved(row: Row, case: BenchCase, limits: dict) -> None:
    """``row.achieved`` and ``row.fraction_of_limit`` from its forward time: the lookups and
    attention are bound by memory (GB/s of the least bytes, against the copy bandwidth), the
    volume and the pairwise layer by arithmetic (TFLOP/s, against the matmul rate)."""
    s = row.fwd.median_ms * 1e-3
    gbs = None if case.bytes_min is None else case.bytes_min / s / 1e9
    tf = None if case.flops is None else case.flops / s / 1e12
    if case.op == "corr_lookup_fused":
        row.achieved, row.fraction_of_limit = f"{gbs:.0f} GB/s (min bytes)", gbs / limits["copy_GBps"]
    elif case.op == "corr_volume":
        row.achieved, row.fraction_of_limit = f"{tf:.1f} TFLOP/s", tf / _matmul_limit(limits, case.dtype)
    elif case.op == "pairwise_sqdiff_linear":
        row.achieved, row.fraction_of_limit = f"{tf:.2f} TFLOP/s", tf / _matmul_limit(limits, case.dtype)
    elif gbs is not None:  # linear_attention, and any op that gives its bytes
        row.achieved = f"{gbs:.0f} GB/s" + ("" if tf is None else f", {tf:.1f} TFLOP/s")
        row.fraction_of_limit = gbs / limits["copy_GBps"]
    elif tf is not None:
        row.achieved, row.fraction_of_limit = f"{tf:.1f} TFLOP/s", tf / _matmul_limit(limits, case.dtype)


def bench_case(case: BenchCase, limits: dict, *, runs: int, backends: list[str], rows: list[Row] | None = None,
               device: torch.device = torch.device("cuda")) -> list[Row]:
    """One row per variant of ``case``: its baselines, the reference, torch when it computes
    something other than the reference (``OpSpec.verify_torch``), then ``backends``."""
    rows = [] if rows is None else rows
    variants = {v: mk(case, device) for v, mk in BASELINES.get(case.op, {}).items()}
    extra_torch = ["torch"] if op_spec(case.op).verify_torch else []
    for v in ["reference"] + extra_torch + backends:
        variants[v] = _op_variant(case, v, device)
    for v, make in variants.items():
        row = measure(Row(case.op, case.name, v, bytes_min=case.bytes_min, flops=case.flops, extra=dict(case.notes)),
                      make, backward=v not in BASELINES.get(case.op, {}), runs=runs)
        if row.fwd:
            _achieved(row, case, limits)
        floor = floor_ms(case, limits)
        if floor is not None:
            row.extra["floor_ms"] = floor
        rows.append(row)
    return rows


def floor_ms(case: BenchCase, limits: dict) -> float | None:
    """The forward's roofline on this device: its least bytes at the measured copy bandwidth or
    its FLOPs at the measured matmul rate of its dtype, whichever takes longer (``None`` when
    the case gives neither)."""
    parts = []
    if case.bytes_min is not None and limits.get("copy_GBps"):
        parts.append(case.bytes_min / (limits["copy_GBps"] * 1e9) * 1e3)
    if case.flops is not None:
        parts.append(case.flops / (_matmul_limit(limits, case.dtype) * 1e12) * 1e3)
    return max(parts) if parts else None


def select_cases(found: list[BenchCase], prefixes: tuple[str, ...] | None) -> list[BenchCase]:
    """The cases whose name starts with one of ``prefixes`` (all of them for ``None``)."""
    if prefixes is None:
        return found
    return [c for c in found if c.name.startswith(prefixes)]


def bench_group(group: str, limits: dict, *, runs: int, backends: list[str], quick: bool,
                rows: list[Row] | None = None, device: torch.device = torch.device("cuda"),
                only: tuple[str, ...] | None = None) -> list[Row]:
    """``only``: case-name prefixes (``--cases``); the group's other cases are not run."""
    rows = [] if rows is None else rows  # main's RowSink: the tables are rewritten after every row
    for case in select_cases(cases(group, quick=quick), only):
        bench_case(case, limits, runs=runs, backends=backends, rows=rows, device=device)
    return rows


def bench_corr(limits, *, runs, backends, quick, rows=None, device=torch.device("cuda")) -> list[Row]:
    return bench_group("corr", limits, runs=runs, backends=backends, quick=quick, rows=rows, device=device)


def bench_attention(limits, *, runs, backends, quick, rows=None, device=torch.device("cuda")) -> list[Row]:
    return bench_group("attention", limits, runs=runs, backends=backends, quick=quick, rows=rows, device=device)


def bench_pairwise(limits, *, runs, backends, quick, rows=None, device=torch.device("cuda")) -> list[Row]:
    return bench_group("pairwise", limits, runs=runs, backends=backends, quick=quick, rows=rows, device=device)


# ----------------------------------------------------------------------------- report
def _ms(t: Timing | None) -> str:
    return "-" if t is None else f"{t.median_ms:.3f} ({t.p10_ms:.3f}-{t.p90_ms:.3f})"


def to_markdown(rows: list[Row], meta: dict) -> str:
    lines = [f"# Op benchmarks on {meta['device']}", "",
             f"torch {meta['torch']}, warp {meta.get('warp', '-')}; limits measured in this run: "
             + ", ".join(f"{k} {v:.1f}" for k, v in meta["limits"].items()), "",
             "Times in ms: median (p10-p90) over >= 20 CUDA-event-timed runs after warm-up. "
             "Peak = torch allocator peak above the inputs. Speed-up and memory ratio against the "
             "`reference` row of the same case.", "",
             "| op | case | variant | fwd ms | fwd+bwd ms | peak fwd MB | peak fwd+bwd MB | fwd speed-up | "
             "fwd memory ratio | achieved | of limit | note |", "|" + "---|" * 12]
    refs = {(r.group, r.case): r for r in rows if r.variant == "reference"}
    for r in rows:
        ref = refs.get((r.group, r.case))
        speed = mem = "-"
        if ref and ref.fwd and r.fwd:
            speed = f"{ref.fwd.median_ms / r.fwd.median_ms:.2f}x"
        if ref and ref.peak_fwd_mb and r.peak_fwd_mb is not None:
            mem = f"{r.peak_fwd_mb / ref.peak_fwd_mb:.3f}"
        frac = "-" if r.fraction_of_limit is None else f"{100 * r.fraction_of_limit:.1f} %"
        pk = lambda v: "-" if v is None else f"{v:.1f}"  # noqa: E731
        note = r.error or ("includes host<->device transfers" if r.variant == "opencl" else "")
        lines.append(f"| {r.group} | {r.case} | {r.variant} | {_ms(r.fwd)} | {_ms(r.fwd_bwd)} | {pk(r.peak_fwd_mb)} | "
                     f"{pk(r.peak_fwd_bwd_mb)} | {speed} | {mem} | {r.achieved} | {frac} | {note} |")
    return "\n".join(lines + opencl_table(rows, meta.get("opencl_device", "?")) + graph_table(rows)
                     + roofline_table(rows)) + "\n"


def opencl_table(rows: list[Row], device: str) -> list[str]:
    """Markdown lines: each OpenCL row's kernel time beside its staging time, and the kernels'
    forward speed-up over the reference and the Warp row of the same case (CUDA-event times).
    The ratios compare kernels on one GPU only when ``device`` (the OpenCL device) is that GPU."""
    cl_rows = [r for r in rows if r.variant == "opencl" and "fwd_kernel_ms" in r.extra]
    if not cl_rows:
        return []
    by = {(r.group, r.case, r.variant): r for r in rows}
    lines = ["", "## OpenCL: kernel time beside the host staging (OpenCL profiling events, median ms)", "",
             f"OpenCL device: {device}. Transfers are OpenCL's host<->device copies; torch's CUDA<->host "
             "copies around them count in the wall time only.", "",
             "| op | case | fwd kernels | fwd transfers | fwd wall | fwd+bwd kernels | fwd+bwd transfers | "
             "kernels vs reference fwd | kernels vs warp fwd |", "|" + "---|" * 9]
    f = lambda v: "-" if v is None else f"{v:.3f}"  # noqa: E731
    for r in cl_rows:
        k = r.extra["fwd_kernel_ms"]
        ratios = []
        for other in ("reference", "warp"):
            o = by.get((r.group, r.case, other))
            ratios.append(f"{o.fwd.median_ms / k:.2f}x" if o and o.fwd and k > 0 else "-")
        lines.append(f"| {r.group} | {r.case} | {f(k)} | {f(r.extra.get('fwd_transfer_ms'))} | "
                     f"{f(r.extra.get('fwd_wall_ms'))} | {f(r.extra.get('fwd_bwd_kernel_ms'))} | "
                     f"{f(r.extra.get('fwd_bwd_transfer_ms'))} | {ratios[0]} | {ratios[1]} |")
    return lines


def graph_table(rows: list[Row]) -> list[str]:
    """Markdown lines: each CUDA row's forward replayed from a CUDA graph beside its eager
    forward; the share of the eager time that is host launch work (1 - graph / eager), and
    the graph-replay speed-up over the reference's graph replay of the same case."""
    g_rows = [r for r in rows if "fwd_graph" in r.extra or "fwd_graph_error" in r.extra]
    if not g_rows:
        return []
    refs = {(r.group, r.case): r for r in g_rows if r.variant == "reference" and "fwd_graph" in r.extra}
    lines = ["", "## CUDA-graph replay: kernel time without the host's launch work (median ms per forward)", "",
             "Each forward captured 10 times back to back in one CUDA graph (no grad), replayed; per-call time. "
             "Host share = 1 - graph / eager: the part of the eager time the GPU spent waiting for launches.", "",
             "Forward + backward: 10 steps (forward, then `torch.autograd.grad` against a fixed output "
             "gradient) captured and replayed the same way.", "",
             "| op | case | variant | fwd graph ms | fwd eager ms | host share | graph speed-up vs reference graph "
             "| fwd+bwd graph ms | fwd+bwd eager ms | fwd+bwd graph speed-up vs reference graph |",
             "|" + "---|" * 10]
    for r in g_rows:
        bwd_cells = _graph_cells(r, refs.get((r.group, r.case)), "fwd_bwd_graph", r.fwd_bwd)
        if "fwd_graph" not in r.extra:
            lines.append(f"| {r.group} | {r.case} | {r.variant} | - | {_ms(r.fwd)} | - | {r.extra['fwd_graph_error']} "
                         f"| {bwd_cells} |")
            continue
        g = r.extra["fwd_graph"]["median_ms"]
        share = f"{100 * max(0.0, 1 - g / r.fwd.median_ms):.0f} %" if r.fwd else "-"
        ref = refs.get((r.group, r.case))
        speed = f"{ref.extra['fwd_graph']['median_ms'] / g:.2f}x" if ref and g > 0 else "-"
        lines.append(f"| {r.group} | {r.case} | {r.variant} | {g:.3f} | {_ms(r.fwd)} | {share} | {speed} | {bwd_cells} |")
    return lines


def roofline_table(rows: list[Row]) -> list[str]:
    """Markdown lines: each graph-replayed forward beside its roofline (:func:`floor_ms`) and how
    many times the floor it takes: the distance a kernel has left, where the speed-up column
    only compares it with the reference."""
    r_rows = [r for r in rows if "fwd_graph" in r.extra and r.extra.get("floor_ms")]
    if not r_rows:
        return []
    lines = ["", "## Against the roofline (graph replay)", "",
             "Floor = the forward's least bytes at this run's copy bandwidth, or its FLOPs at this run's matmul rate "
             "for its dtype (tensor cores for float16), whichever is longer.", "",
             "| op | case | variant | floor ms | fwd graph ms | x floor |", "|---|---|---|---|---|---|"]
    for r in r_rows:
        floor, g = r.extra["floor_ms"], r.extra["fwd_graph"]["median_ms"]
        lines.append(f"| {r.group} | {r.case} | {r.variant} | {floor:.4f} | {g:.3f} | {g / floor:.1f}x |")
    return lines


def _graph_cells(row: Row, ref: Row | None, key: str, eager: Timing | None) -> str:
    """Three table cells for one graph-replayed timing ``key``: graph ms, eager ms, speed-up over
    the reference's graph replay (or the capture's error)."""
    if key not in row.extra:
        err = row.extra.get(f"{key}_error", "-")
        return f"- | {_ms(eager)} | {err}"
    g = row.extra[key]["median_ms"]
    speed = f"{ref.extra[key]['median_ms'] / g:.2f}x" if ref is not None and key in ref.extra and g > 0 else "-"
    return f"{g:.3f} | {_ms(eager)} | {speed}"


def plot(rows: list[Row], path: Path, device: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    groups = sorted({r.group for r in rows})
    fig, axes = plt.subplots(len(groups), 2, figsize=(14, 3.2 * len(groups)), squeeze=False)
    for gi, g in enumerate(groups):
        grows = [r for r in rows if r.group == g]
        cases = list(dict.fromkeys(r.case for r in grows))
        variants = list(dict.fromkeys(r.variant for r in grows))
        width = 0.8 / len(variants)
        for vi, v in enumerate(variants):
            t = [next((r.fwd.median_ms for r in grows if r.case == c and r.variant == v and r.fwd), float("nan"))
                 for c in cases]
            m = [next((r.peak_fwd_mb for r in grows if r.case == c and r.variant == v and r.peak_fwd_mb is not None),
                      float("nan")) for c in cases]
            xs = [i + vi * width for i in range(len(cases))]
            axes[gi][0].bar(xs, t, width, label=v)
            axes[gi][1].bar(xs, m, width, label=v)
        for j, (ax, lab) in enumerate(zip(axes[gi], ("forward time (ms)", "forward peak memory (MB)"))):
            ax.set_yscale("log")
            ax.set_xticks([i + 0.4 - width / 2 for i in range(len(cases))], cases, rotation=15, fontsize=7)
            ax.set_title(f"{g}: {lab}", fontsize=9)
            ax.legend(fontsize=7)
    fig.suptitle(f"twins_rt ops on {device} (lower is better)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def write_tables(rows: list[Row], meta: dict, out: Path) -> None:
    """``ops.json`` and ``ops.md`` of the rows so far (each written whole, then renamed)."""
    out.mkdir(parents=True, exist_ok=True)
    write_text_atomic(out / "ops.json", json.dumps({"meta": meta, "rows": [asdict(r) for r in rows]}, indent=1))
    write_text_atomic(out / "ops.md", to_markdown(rows, meta))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--runs", type=int, default=30)
    p.add_argument("--backends", default="warp,opencl")
    p.add_argument("--groups", default=None,
                   help="comma-separated (default: all: corr, attention, pairwise and any other op's own)")
    p.add_argument("--quick", action="store_true", help="one case per group")
    p.add_argument("--cases", default=None,
                   help="comma-separated case-name prefixes: only the chosen groups' cases they start (default: all)")
    a = p.parse_args(argv)
    table = groups()
    chosen = a.groups.split(",") if a.groups else list(table)
    bad = [g for g in chosen if g not in table]
    if bad:
        raise SystemExit(f"--groups: expected names from {sorted(table)}, got {bad}")
    only = tuple(c for c in a.cases.split(",") if c) if a.cases else None
    if only is not None:
        found = [c for g in chosen for c in cases(g, quick=a.quick)]
        unmatched = [pre for pre in only if not select_cases(found, (pre,))]
        if unmatched:
            raise SystemExit(f"--cases: {unmatched} start no case of {chosen} (cases: {[c.name for c in found]})")
    if not torch.cuda.is_available():
        raise SystemExit("bench_ops.py needs a CUDA device")
    backends = [b for b in a.backends.split(",") if b]
    for b in backends:
        reason = ops.BACKENDS[b].unavailable_reason()
        if reason:
            print(f"skipping backend {b}: {reason}")
    backends = [b for b in backends if ops.BACKENDS[b].unavailable_reason() is None]
    torch.backends.cuda.matmul.allow_tf32 = False
    torch.backends.cudnn.allow_tf32 = False
    limits = device_limits()
    meta = {"device": torch.cuda.get_device_name(), "torch": torch.__version__, "limits": limits,
            "date": time.strftime("%Y-%m-%d %H:%M:%S")}
    try:
        import warp

        meta["warp"] = warp.__version__
    except ImportError as exc:
        meta["warp"] = f"not importable: {exc}"
    if "opencl" in backends:
        from twins_rt.ops import _opencl_runtime as clrt

        dev = clrt.select_device("cuda")
        meta["opencl_device"] = f"{dev.name.strip()} ({dev.platform.name.strip()})"
    print(json.dumps(meta))
    rows = RowSink(meta, a.out)
    for g in chosen:  # tables written per row
        bench_group(g, limits, runs=a.runs, backends=backends, quick=a.quick, rows=rows, only=only)
        print(to_markdown([r for r in rows if r.group in table[g]], meta).split("\n", 6)[-1][:6000])
    plot(rows, a.out / "ops.png", meta["device"])
    print(to_markdown(rows, meta))
    return 0


if __name__ == "__main__":
    sys.exit(main())
