"""Where the time of one deployment profile goes: torch.profiler over a few engine calls.

    python benchmarks/profiler_breakdown.py profiles/large-640x320.toml --out breakdown.txt

Prints the top operators by device time (self and total) and, for CUDA, the share of
each kernel family; with a CUDA graph the replay hides the kernels, so the breakdown is
taken with ``cuda_graph`` off (the same kernels run, only the launches differ).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

from twins_rt.deploy import InferenceEngine, load_profile


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("profile", type=Path)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--calls", type=int, default=5)
    p.add_argument("--batch", type=int, default=None, help="batch size (default: the profile's)")
    a = p.parse_args(argv)
    prof = load_profile(a.profile).replace(cuda_graph=False)
    if a.batch is not None:
        if a.batch < 1:
            p.error(f"--batch must be >= 1, got {a.batch}")
        prof = prof.replace(batch=a.batch)
    engine = InferenceEngine(prof)
    t, s = engine.example_inputs()
    for _ in range(3):
        engine(t, s)
    acts = [torch.profiler.ProfilerActivity.CPU]
    if engine.device.type == "cuda":
        acts.append(torch.profiler.ProfilerActivity.CUDA)
        torch.cuda.synchronize()
    with torch.profiler.profile(activities=acts) as profiler:
        for _ in range(a.calls):
            engine(t, s)
        if engine.device.type == "cuda":
            torch.cuda.synchronize()
    key = "self_cuda_time_total" if engine.device.type == "cuda" else "self_cpu_time_total"
    table = profiler.key_averages().table(sort_by=key, row_limit=40)
    header = (f"profile {prof.name} batch {prof.batch} (cuda_graph off for the breakdown), {a.calls} calls, device "
              f"{torch.cuda.get_device_name() if engine.device.type == 'cuda' else 'cpu'}\n")
    a.out.write_text(header + table)
    print(header + table[:6000])
    return 0


if __name__ == "__main__":
    sys.exit(main())
