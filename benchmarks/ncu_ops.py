"""Drive the Warp kernels of the kernel targets' cases once each, between profiler start / stop, for Nsight Compute:

    ncu --clock-control none --profile-from-start off --section SpeedOfLight \\
        --section MemoryWorkloadAnalysis --csv --log-file ncu.csv python3 benchmarks/ncu_ops.py
    python3 benchmarks/ncu_ops.py --summarise ncu.csv --out ncu.md

Cases (bench_ops.py's shapes): the fused stereo lookup at 640x320 (C96, 3 levels, r 4), the
flow lookup at stride 4, ``corr_volume`` stereo 640x320 C96, ``linear_attention`` N12800 C96
and ``pairwise_sqdiff_linear`` K22 O64 at 640x320, forward and backward, float32. Each case
runs twice first (module load, recorded launches, allocator), then once between
``torch.cuda.profiler.start()`` and ``stop()`` (cudaProfilerStart / Stop, which ncu honours
with ``--profile-from-start off``) inside an NVTX range named after the case, so ncu
profiles exactly one call's kernels.
``--summarise`` turns ncu's CSV into a markdown table: per kernel, its duration and its
compute and memory throughput as a share of the GPU's peak (SpeedOfLight), which says
what bounds it.
"""

from __future__ import annotations

import argparse
import csv
import sys
from collections.abc import Callable
from pathlib import Path

import torch

from twins_rt import ops
from twins_rt.ops._cases import lookup_centres


def _leaf(*shape: int, device: torch.device, scale: float = 1.0) -> torch.Tensor:
    return (torch.randn(*shape, device=device) * scale).requires_grad_(True)


def cases(device: torch.device) -> dict[str, Callable[[], None]]:
    """Name -> one forward + backward call of the Warp backend (the leaves' gradients are reset
    first, so no gradient-accumulation kernels join the profiled ones)."""
    def step(out: Callable[[], torch.Tensor], *leaves: torch.Tensor) -> Callable[[], None]:
        def run() -> None:
            for t in leaves:
                t.grad = None
            out().sum().backward()
        return run

    def lookup(mode: str, h: int, w: int) -> Callable[[], None]:
        f1, f2 = _leaf(1, 96, h, w, device=device), _leaf(1, 96, h, w, device=device)
        coords = lookup_centres(1 if mode == "stereo" else 2, h, w, device=device)
        return step(lambda: ops.corr_lookup_fused(f1, f2, coords, 3, 4, mode=mode, backend="warp"), f1, f2)

    f1, f2 = _leaf(1, 96, 80, 160, device=device), _leaf(1, 96, 80, 160, device=device)
    q, k, v = (_leaf(1, 12800, 96, device=device, scale=0.5) for _ in range(3))
    preds = _leaf(22, 1, 1, 320, 640, device=device, scale=3.0)
    weight, bias = _leaf(64, 231, device=device, scale=231 ** -0.5), _leaf(64, device=device)
    return {
        "fused-stereo-640x320-C96": lookup("stereo", 80, 160),
        "fused-flow-s4-C96": lookup("flow", 80, 160),
        "corr_volume-stereo-640x320-C96": step(lambda: ops.corr_volume(f1, f2, mode="stereo", backend="warp"), f1, f2),
        "linear_attention-N12800-C96": step(lambda: ops.linear_attention(q, k, v, backend="warp"), q, k, v),
        "pairwise_sqdiff_linear-K22-O64":
            step(lambda: ops.pairwise_sqdiff_linear(preds, weight, bias, backend="warp"), preds, weight, bias),
    }


def drive(only: list[str] | None) -> None:
    if not torch.cuda.is_available():
        raise SystemExit("ncu_ops.py drives CUDA kernels: it needs a CUDA device")
    device = torch.device("cuda")
    table = cases(device)
    unknown = sorted(set(only or []) - set(table))
    if unknown:
        raise SystemExit(f"--cases: unknown {unknown}; expected names from {sorted(table)}")
    for name, fn in table.items():
        if only and name not in only:
            continue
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


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--cases", help="comma-separated case names (default: all)")
    p.add_argument("--summarise", type=Path, help="ncu --csv output to turn into a markdown table (no GPU needed)")
    p.add_argument("--out", type=Path, help="with --summarise: write the table here (default: print)")
    a = p.parse_args(argv)
    if a.summarise:
        md = summarise(a.summarise)
        if a.out:
            a.out.write_text(md)
        print(md)
        return 0
    drive(a.cases.split(",") if a.cases else None)
    return 0


if __name__ == "__main__":
    sys.exit(main())
