"""Drive the Warp kernels of the kernel targets' cases once each, between profiler start / stop, for Nsight Compute:

    ncu --clock-control none --profile-from-start off --section SpeedOfLight \\
        --section MemoryWorkloadAnalysis --csv --log-file ncu.csv python3 benchmarks/ncu_ops.py
    python3 benchmarks/ncu_ops.py --summarise ncu.csv --out ncu.md

Cases: the specs' bench cases marked for ncu (``twins_rt.ops._spec.bench_cases(benchmark="ncu")``,
bench_ops.py's shapes): the fused stereo lookup at 640x320 (C96, 3 levels, r 4), the
flow lookup at stride 4, ``corr_volume`` stereo 640x320 C96, ``linear_attention`` N12800 C96
and ``pairwise_sqdiff_linear`` K22 O64 at 640x320, forward and backward, float32. Each case
runs twice first (module load, recorded launches, allocator), then once between
``torch.cuda.profiler.start()`` and ``stop()`` (cudaProfilerStart / Stop, which ncu honours
with ``--profile-from-start off``) inside an NVTX range named after the case, so ncu
profiles exactly one call's kernels.
``--summarise`` turns ncu's CSV into a markdown table: per kernel, its duration and its
compute and memory throughput as a share of the GPU's peak (SpeedOfLight), which says
what bounds it.

``--breakdown OUT.md`` needs no ncu: each case's forward + backward runs 5 times under
``torch.profiler`` (after the same two warm-up calls) and OUT.md lists, per case, every kernel
with its time and calls per forward + backward (``twins_rt.deploy.breakdown``), so the
backward's kernels (the interpolation gradient, the row gradient, the dtype casts) are timed
one by one. On a machine without CUDA it runs on the CPU (operators, not kernels).
"""

from __future__ import annotations

import argparse
import csv
import sys
from collections.abc import Callable
from pathlib import Path

import torch

from twins_rt._files import write_text_atomic
from twins_rt.ops._spec import BenchCase, bench_cases
from twins_rt.ops._spec import get as op_spec


#: Decision: the lookups are driven first, then the volume, as bench_ops' corr group lists them
#: (ncu numbers the launches in this order); any other op follows in registration order.
_OP_ORDER = ("corr_lookup_fused", "corr_volume", "linear_attention", "pairwise_sqdiff_linear")


def _ncu_cases() -> list[BenchCase]:
    """The bench cases this script drives (``benchmark="ncu"``), in :data:`_OP_ORDER`."""
    rank = {op: i for i, op in enumerate(_OP_ORDER)}
    return sorted(bench_cases(benchmark="ncu"), key=lambda c: rank.get(c.op, len(rank)))


def case_names() -> list[str]:
    """The names :func:`cases` drives, in order (the bench cases' ``ncu`` labels)."""
    return [c.label("ncu") for c in _ncu_cases()]


def _step(case: BenchCase, device: torch.device) -> Callable[[], None]:
    x = case.build(device, generator=torch.Generator().manual_seed(0))
    fn = op_spec(case.op).function

    def run() -> None:
        for t in x.leaves:
            t.grad = None
        fn(*x.args, **x.kwargs, backend="warp").sum().backward()
    return run


def cases(device: torch.device) -> dict[str, Callable[[], None]]:
    """Name -> one forward + backward call of the Warp backend (the leaves' gradients are reset
    first, so no gradient-accumulation kernels join the profiled ones)."""
    return {c.label("ncu"): _step(c, device) for c in _ncu_cases()}


def _selected(device: torch.device, only: list[str] | None) -> dict[str, Callable[[], None]]:
    """:func:`cases` on ``device``, cut to ``only`` (refusing an unknown name), in their order."""
    table = cases(device)
    unknown = sorted(set(only or []) - set(table))
    if unknown:
        raise SystemExit(f"--cases: unknown {unknown}; expected names from {sorted(table)}")
    return {name: fn for name, fn in table.items() if not only or name in only}


def drive(only: list[str] | None) -> None:
    if not torch.cuda.is_available():
        raise SystemExit("ncu_ops.py drives CUDA kernels: it needs a CUDA device")
    for name, fn in _selected(torch.device("cuda"), only).items():
        for _ in range(2):
            fn()
        torch.cuda.synchronize()
        torch.cuda.profiler.start()
        torch.cuda.nvtx.range_push(name)
        fn()
        torch.cuda.synchronize()
        torch.cuda.nvtx.range_pop()
        torch.cuda.profiler.stop()
        print(f"drove {name}")


_METRICS = {  # ncu --csv "Metric Name" -> column of the summary
    "Duration": "duration",
    "Compute (SM) Throughput": "compute %",
    "Memory Throughput": "memory %",
    "DRAM Throughput": "DRAM %",
}


def summarise(csv_path: Path) -> str:
    """Markdown: one row per profiled kernel launch (ncu's ID, the kernel, its SpeedOfLight
    metrics), from the details page of ``ncu --csv`` (one line per launch and metric, columns
    ``"ID"``, ``"Kernel Name"``, ``"Metric Name"``, ``"Metric Unit"``, ``"Metric Value"``; the
    lines ncu and the program print before the header are skipped)."""
    text = csv_path.read_text(errors="replace")
    start = text.find('"ID"')
    if start < 0:
        raise SystemExit(f"{csv_path}: no ncu CSV header (\"ID\", ...) found; was ncu run with --csv?")
    rows: dict[tuple[str, str], dict[str, str]] = {}
    order: list[tuple[str, str]] = []
    for rec in csv.DictReader(text[start:].splitlines()):
        if not rec.get("Metric Name"):  # a line after the table (e.g. gpu_lib.sh's rc line)
            continue
        key = (rec.get("ID", ""), rec.get("Kernel Name", ""))
        if key not in rows:
            rows[key] = {"kernel": key[1]}
            order.append(key)
        name = rec.get("Metric Name", "")
        if name in _METRICS:
            unit = rec.get("Metric Unit", "")
            rows[key][_METRICS[name]] = f"{rec.get('Metric Value', '')} {unit}".strip()
    lines = ["| # | kernel | " + " | ".join(_METRICS.values()) + " |", "|" + "---|" * (2 + len(_METRICS))]
    for key in order:
        r = rows[key]
        kernel = r["kernel"].split("(")[0]
        lines.append(f"| {key[0]} | `{kernel[:70]}` | " + " | ".join(r.get(c, "-") for c in _METRICS.values()) + " |")
    return "\n".join(lines) + "\n"


def breakdown(only: list[str] | None, *, calls: int = 5) -> str:
    """Markdown: per case, the largest kernels (CUDA) or operators (CPU) of one forward + backward."""
    from twins_rt.deploy.breakdown import profile_calls, top_table

    device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    name_of = torch.cuda.get_device_name() if device.type == "cuda" else "cpu"
    parts = [f"# Kernels of one forward + backward, Warp backend, float32 ({name_of}, {calls} calls)\n"]
    for name, fn in _selected(device, only).items():
        for _ in range(2):
            fn()
        split = profile_calls(fn, device=device, calls=calls, top=20).to_dict()
        parts.append(f"## {name}\n\n{split['what']}, ms per forward + backward\n\n{top_table(split)}")
    return "\n".join(parts)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--cases", help="comma-separated case names (default: all)")
    p.add_argument("--breakdown", type=Path, help="write the torch.profiler kernel table of each case here (no ncu)")
    p.add_argument("--summarise", type=Path, help="ncu --csv output to turn into a markdown table (no GPU needed)")
    p.add_argument("--out", type=Path, help="with --summarise: write the table here (default: print)")
    a = p.parse_args(argv)
    if a.summarise:
        md = summarise(a.summarise)
        if a.out:
            a.out.write_text(md)
        print(md)
        return 0
    if a.breakdown:
        md = breakdown(a.cases.split(",") if a.cases else None)
        write_text_atomic(a.breakdown, md)
        print(md[:6000])
        return 0
    drive(a.cases.split(",") if a.cases else None)
    return 0


if __name__ == "__main__":
    sys.exit(main())
