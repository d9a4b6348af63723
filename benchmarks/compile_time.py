"""Cold compile time of a compiled deployment profile: the whole forward against compiled regions.

For each scope a fresh Python process builds the profile's engine with ``compile = true``
and ``compile_regions`` false (``model``: ``torch.compile`` of the whole forward, the
``iters`` iterations unrolled into one graph) or true (``regions``: encoders, one
refinement iteration and the heads, see ``TwinsModel.with_compiled_regions``). Each process
gets an EMPTY inductor cache (``TORCHINDUCTOR_CACHE_DIR`` = a new temporary folder), as a
fresh GPU lease has, and reports:

- ``first_call_s``: the first forward, which traces and compiles (and, with
  ``cuda_graph``, captures);
- ``steady_ms``: the median of ``--runs`` later forwards;
- ``graphs``: dynamo's count of compiled graphs;
- ``max_abs_diff``: the largest difference of the last prediction against the engine's
  eager forward.

    python benchmarks/compile_time.py profiles/tiny-640x320-compile.toml --out DIR
    python benchmarks/compile_time.py profiles/cpu-tiny.toml --device cpu --size 128x64 --iters 12 --out DIR

The run time of the two scopes differs on a GPU (fusion across a region's edge is lost,
launches are replayed from the CUDA graph either way); that comparison is the profile
command's job. This script is for the compile time. The CPU machine's numbers only show
the trend: inductor's CPU code generation is not Triton's.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from twins_rt._files import write_text_atomic
from twins_rt.commands._args import wxh

ROOT = Path(__file__).resolve().parents[1]

RESULT = "COMPILE_TIME_RESULT "
SCOPES = ("model", "regions")


def child(profile_path: str, scope: str, overrides: dict, runs: int) -> int:
    """Runs inside the measured process."""
    import torch
    import torch._dynamo

    from twins_rt.deploy import InferenceEngine, load_profile
    from twins_rt.deploy.timing import measure_latency

    prof = load_profile(profile_path).replace(compile=True, compile_regions=scope == "regions", **overrides)
    engine = InferenceEngine(prof)
    t, s = engine.example_inputs()
    sync = torch.cuda.synchronize if engine.device.type == "cuda" else (lambda: None)
    t0 = time.perf_counter()
    out = engine(t, s, clone=True)
    sync()
    first = time.perf_counter() - t0
    steady = measure_latency(lambda: engine(t, s), device=engine.device, warmup=0, runs=runs,
                             max_seconds=float("inf"))
    ref = engine.eager(t, s)
    diff = (out["geometry"][-1].float() - ref["geometry"][-1].float()).abs().max().item()
    result = dict(scope=scope, profile=prof.name, device=str(engine.device), size=list(prof.size), batch=prof.batch,
                  iters=prof.iters, precision=prof.precision, cuda_graph=prof.cuda_graph, first_call_s=first,
                  steady_ms=steady.median_ms, graphs=torch._dynamo.utils.counters["stats"]["unique_graphs"],
                  max_abs_diff=diff)
    print(RESULT + json.dumps(result), flush=True)
    return 0


def measure(profile_path: str, scope: str, overrides: dict, runs: int, timeout_s: float) -> dict:
    with tempfile.TemporaryDirectory(prefix="twins-inductor-cold-") as cache:
        env = dict(os.environ, TORCHINDUCTOR_CACHE_DIR=cache,
                   PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
        cmd = [sys.executable, __file__, "--child", profile_path, "--scope", scope, "--runs", str(runs),
               "--overrides", json.dumps(overrides)]
        t0 = time.perf_counter()
        try:
            proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=timeout_s)
        except subprocess.TimeoutExpired:
            return dict(scope=scope, error=f"timed out after {timeout_s:.0f} s")
        wall = time.perf_counter() - t0
    line = next((ln for ln in proc.stdout.splitlines() if ln.startswith(RESULT)), None)
    if proc.returncode != 0 or line is None:
        return dict(scope=scope, error=f"rc {proc.returncode}: {proc.stderr.strip().splitlines()[-1:]}")
    return dict(json.loads(line[len(RESULT):]), process_s=wall)


def to_markdown(rows: list[dict]) -> str:
    ok = [r for r in rows if "error" not in r]
    head = ok[0] if ok else {}
    lines = [f"# Cold compile time: whole forward against compiled regions ({head.get('profile', '-')}, "
             f"{head.get('device', '-')})", "",
             f"Size {head.get('size')}, batch {head.get('batch')}, {head.get('iters')} iterations, "
             f"{head.get('precision')}, CUDA graph {head.get('cuda_graph')}; an empty inductor cache per process.", "",
             "| scope | first call s | process s | steady ms | graphs | max diff vs eager | note |",
             "|---|---|---|---|---|---|---|"]
    for r in rows:
        if "error" in r:
            lines.append(f"| {r['scope']} | - | - | - | - | - | {r['error']} |")
            continue
        lines.append(f"| {r['scope']} | {r['first_call_s']:.1f} | {r['process_s']:.1f} | {r['steady_ms']:.2f} | "
                     f"{r['graphs']} | {r['max_abs_diff']:.2e} | |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("profile", help="a deployment profile TOML")
    p.add_argument("--out", type=Path, help="folder for compile_time.json / .md")
    p.add_argument("--scopes", default=",".join(SCOPES), help=f"comma-separated, from {SCOPES}")
    p.add_argument("--device", choices=("cuda", "cpu"), help="override the profile's device")
    p.add_argument("--size", type=wxh("--size", multiple_of=32), help="override the profile's size, WIDTHxHEIGHT")
    p.add_argument("--iters", type=int, help="override the profile's iterations")
    p.add_argument("--batch", type=int, help="override the profile's batch")
    p.add_argument("--runs", type=int, default=10, help="timed forwards after the first")
    p.add_argument("--timeout", type=float, default=1200.0, help="seconds per scope's process")
    p.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--scope", choices=SCOPES, help=argparse.SUPPRESS)
    p.add_argument("--overrides", default="{}", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.child:
        return child(args.profile, args.scope, json.loads(args.overrides), args.runs)
    scopes = [s for s in args.scopes.split(",") if s]
    if not scopes or any(s not in SCOPES for s in scopes):
        p.error(f"--scopes: expected names from {SCOPES}, got {args.scopes!r}")
    overrides: dict = {}
    if args.device:
        overrides["device"] = args.device
        if args.device == "cpu":
            overrides.update(cuda_graph=False, precision="fp32")
    if args.size:
        overrides["size"] = list(args.size)
    for key in ("iters", "batch"):
        if getattr(args, key) is not None:
            overrides[key] = getattr(args, key)
    rows: list[dict] = []
    for scope in scopes:  # the tables after every scope: a run cut by its time limit keeps the first
        rows.append(measure(args.profile, scope, overrides, args.runs, args.timeout))
        if args.out:
            args.out.mkdir(parents=True, exist_ok=True)
            write_text_atomic(args.out / "compile_time.json", json.dumps(rows, indent=1))
            write_text_atomic(args.out / "compile_time.md", to_markdown(rows))
    print(to_markdown(rows))
    return 0 if all("error" not in r for r in rows) else 1


if __name__ == "__main__":
    raise SystemExit(main())
