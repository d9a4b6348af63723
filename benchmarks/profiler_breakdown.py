"""Where the time of one deployment profile goes: torch.profiler over a few engine calls.

    python benchmarks/profiler_breakdown.py profiles/large-640x320.toml --out breakdown.txt

Writes (and prints) the time per forward by kernel family and the largest kernels (CUDA) or
operators (CPU), through :mod:`twins_rt.deploy.breakdown` (``twins-rt profile`` writes the same
tables beside each profile's torch-only twin). The CUDA graph is off for the breakdown
(decision D-44: the same kernels run, only the launches differ).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

from twins_rt.deploy import InferenceEngine, load_profile
from twins_rt.deploy.breakdown import profile_calls, side_by_side, top_table


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("profile", type=Path)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--calls", type=int, default=5)
    p.add_argument("--batch", type=int, default=None, help="batch size (default: the profile's)")
    p.add_argument("--top", type=int, default=40, help="largest kernels / operators listed")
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
    split = profile_calls(lambda: engine(t, s), device=engine.device, calls=a.calls, top=a.top).to_dict()
    header = (f"profile {prof.name} batch {prof.batch} (cuda_graph off for the breakdown), {a.calls} calls, device "
              f"{torch.cuda.get_device_name() if engine.device.type == 'cuda' else 'cpu'}; {split['what']}, "
              f"ms per forward\n\n")
    text = header + side_by_side({prof.name: split}) + "\n" + top_table(split)
    a.out.write_text(text)
    print(text[:6000])
    return 0


if __name__ == "__main__":
    sys.exit(main())
