"""Samples/s of one data-loading worker (one thread) for FlyingShapes and SyntheticScenes.

Run: OMP_NUM_THREADS=1 PYTHONPATH=. python3 benchmarks/results/cpu-2026-12-19-scenes3d/measure_speed.py
Writes speed.json beside this file. Wall time and the process's CPU time are both recorded:
the machine is shared, so wall time depends on the load (recorded as os.getloadavg()).
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

from twins_rt.data.scenes3d import FlyingShapes, noise_bank, photo_bank
from twins_rt.data.synthetic import SyntheticScenes


def measure(ds, n: int) -> dict:
    ds[0]  # warm-up (photo and noise banks are loaded once per worker)
    w0, c0 = time.perf_counter(), time.process_time()
    for i in range(1, n + 1):
        ds[i]
    wall, cpu = time.perf_counter() - w0, time.process_time() - c0
    return {"samples": n, "wall_s": wall, "cpu_s": cpu, "samples_per_s_wall": n / wall, "samples_per_s_cpu": n / cpu}


def main() -> None:
    t = time.perf_counter()
    photo_bank(), noise_bank()
    banks = time.perf_counter() - t
    size = (256, 512)
    out = {"size": list(size), "threads": os.environ.get("OMP_NUM_THREADS"), "load_before": os.getloadavg(),
           "bank_load_s": banks,
           "flyingshapes_stereo": measure(FlyingShapes(100, size=size, task="stereo"), 20),
           "flyingshapes_flow": measure(FlyingShapes(100, size=size, task="flow"), 10),
           "synthetic_stereo": measure(SyntheticScenes(100, size=size, task="stereo"), 20)}
    out["load_after"] = os.getloadavg()
    (Path(__file__).parent / "speed.json").write_text(json.dumps(out, indent=2) + "\n")
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
