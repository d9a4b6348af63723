"""Latency measurement shared by ``twins-rt profile`` and ``twins-rt tune``.

On CUDA each call is bracketed by CUDA events (the clock is read only after the end
event completed, so the number is device time including launch gaps); on the CPU by
``time.perf_counter``. Warm-up calls come first (kernel builds, allocator pools, graph
capture), then ``runs`` timed calls; median, p90 and p99 are reported.
"""

from __future__ import annotations

import math
import statistics
import time
from collections.abc import Callable
from dataclasses import dataclass

import torch


@dataclass(frozen=True)
class Latency:
    median_ms: float
    p10_ms: float
    p90_ms: float
    p99_ms: float
    mean_ms: float
    runs: int

    def fps(self, batch: int) -> float:
        return batch * 1000.0 / self.median_ms


def _quantile(sorted_ms: list[float], q: float) -> float:
    idx = min(len(sorted_ms) - 1, max(0, math.ceil(q * len(sorted_ms)) - 1))
    return sorted_ms[idx]


def measure_latency(fn: Callable[[], object], *, device: torch.device, warmup: int = 5, runs: int = 30,
                    max_seconds: float = 60.0, min_runs: int = 5) -> Latency:
    """Time ``fn()``; stops early (after at least ``min_runs``) once ``max_seconds`` have passed."""
    if warmup < 0 or runs < 1:
        raise ValueError(f"warmup must be >= 0 and runs >= 1, got warmup={warmup}, runs={runs}")
    for _ in range(warmup):
        fn()
    cuda = device.type == "cuda"
    if cuda:
        torch.cuda.synchronize(device)
    times: list[float] = []
    t_start = time.perf_counter()
    for _ in range(runs):
        if cuda:
            start, end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
            start.record()
            fn()
            end.record()
            end.synchronize()
            times.append(start.elapsed_time(end))
        else:
            t0 = time.perf_counter()
            fn()
            times.append((time.perf_counter() - t0) * 1000.0)
        if len(times) >= min_runs and time.perf_counter() - t_start > max_seconds:
            break
    s = sorted(times)
    return Latency(statistics.median(s), _quantile(s, 0.1), _quantile(s, 0.9), _quantile(s, 0.99),
                   statistics.fmean(s), len(s))


def reset_peak(device: torch.device) -> None:
    """Start a peak-memory window (CUDA; nothing on the CPU): see :func:`read_peak_mb`."""
    if device.type == "cuda":
        torch.cuda.synchronize(device)
        torch.cuda.reset_peak_memory_stats(device)


def read_peak_mb(device: torch.device) -> float | None:
    """Peak CUDA memory allocated through torch since :func:`reset_peak` (MB); ``None`` on the CPU."""
    if device.type != "cuda":
        return None
    torch.cuda.synchronize(device)
    return torch.cuda.max_memory_allocated(device) / 2**20
