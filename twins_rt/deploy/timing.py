"""Latency measurement shared by ``twins-rt profile`` and ``twins-rt tune``.

On CUDA each call is bracketed by CUDA events (the clock is read only after the end
event completed, so the number is device time including launch gaps); on the CPU by
``time.perf_counter``. Warm-up calls come first (kernel builds, allocator pools, graph
capture), then ``runs`` timed calls; median, p10, p90 and p99 are reported.

Two guards for loaded or slow machines (``tune`` uses both):

- :func:`measure_stable` repeats rounds of timed runs until their spread (p90 - p10) is
  small against the median, or a round cap or a time budget is reached, and reports the
  spread either way: on a loaded 2-core machine the same profile measured 11 s once and
  0.8 s later, so one round decides nothing.
- :func:`call_with_deadline` runs a function in a fresh (spawned) process and kills it
  when the deadline passes. Decision: a process, not a check between timed runs nor a
  thread, because one CPU forward can take minutes (a bf16 convolution on a CPU without
  bf16 units ran 165x slower than fp32 and one forward did not return in 300 s) and
  neither a Python thread nor a signal can stop a C++ kernel half-way; ``fork`` is not
  used because a child forked after torch's OpenMP pool started hangs in its first
  parallel region (tried on this project's 2-core CI machine).
"""

from __future__ import annotations

import math
import multiprocessing
import statistics
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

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

    @property
    def spread_ms(self) -> float:
        """p90 - p10: how far apart the middle 80 % of the runs are."""
        return self.p90_ms - self.p10_ms

    @property
    def relative_spread(self) -> float:
        """(p90 - p10) / median."""
        return self.spread_ms / self.median_ms if self.median_ms > 0 else float("inf")


def _quantile(sorted_ms: list[float], q: float) -> float:
    idx = min(len(sorted_ms) - 1, max(0, math.ceil(q * len(sorted_ms)) - 1))
    return sorted_ms[idx]


def _summary(times: list[float]) -> Latency:
    s = sorted(times)
    return Latency(statistics.median(s), _quantile(s, 0.1), _quantile(s, 0.9), _quantile(s, 0.99),
                   statistics.fmean(s), len(s))


def measure_latency(fn: Callable[[], object], *, device: torch.device, warmup: int = 5, runs: int = 30,
                    max_seconds: float = 60.0, min_runs: int = 5) -> Latency:
    """Time ``fn()``; stops early (after at least ``min_runs``) once another run would end past
    ``max_seconds`` (estimated from the last run)."""
    return _summary(_timed_runs(fn, device=device, warmup=warmup, runs=runs, max_seconds=max_seconds,
                                min_runs=min_runs))


def _timed_runs(fn: Callable[[], object], *, device: torch.device, warmup: int, runs: int, max_seconds: float,
                min_runs: int) -> list[float]:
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
        # stop once the next run would likely end past max_seconds (the last run's time as its estimate)
        if len(times) >= min_runs and time.perf_counter() - t_start + times[-1] / 1000.0 > max_seconds:
            break
    return times


def measure_stable(fn: Callable[[], object], *, device: torch.device, warmup: int = 3, runs: int = 10,
                   max_rounds: int = 3, target_spread: float = 0.1, max_seconds: float = 60.0,
                   min_runs: int = 3) -> Latency:
    """Rounds of ``runs`` timed calls (``warmup`` untimed ones first), pooled, until the pooled
    ``(p90 - p10) / median`` is at most ``target_spread``, ``max_rounds`` rounds ran or
    ``max_seconds`` passed (at least ``min_runs`` calls are timed). The returned
    :class:`Latency` carries the spread, so a caller can refuse to decide inside it."""
    if max_rounds < 1:
        raise ValueError(f"max_rounds must be >= 1, got {max_rounds}")
    t_end = time.perf_counter() + max_seconds
    times: list[float] = []
    for round_ in range(max_rounds):
        left = t_end - time.perf_counter()
        if round_ and left <= 0:
            break
        times += _timed_runs(fn, device=device, warmup=warmup if round_ == 0 else 0, runs=runs,
                             max_seconds=max(left, 0.0), min_runs=max(0, min_runs - len(times)) or 1)
        if _summary(times).relative_spread <= target_spread:
            break
    return _summary(times)


class DeadlineExceeded(RuntimeError):
    """:func:`call_with_deadline`'s function did not return within its limit (its process was killed)."""


def _child(conn, fn: Callable[..., Any], kwargs: dict) -> None:
    try:
        conn.send(("ok", fn(**kwargs)))
    except Exception as exc:  # the parent reports it; the child's traceback is of no use to it
        conn.send(("error", f"{type(exc).__name__}: {str(exc).splitlines()[0][:300] if str(exc) else ''}"))
    finally:
        conn.close()


def call_with_deadline(fn: Callable[..., Any], *, limit_s: float, kwargs: dict | None = None) -> Any:
    """``fn(**kwargs)`` in a spawned process; its result (pickled back), or
    :class:`DeadlineExceeded` when it has not returned after ``limit_s`` seconds (the process
    is killed), or ``RuntimeError`` with the child's exception (type and first line) or exit code.
    ``fn`` must be importable by name (a module-level function) and its arguments picklable."""
    if limit_s <= 0:
        raise ValueError(f"limit_s must be > 0, got {limit_s}")
    ctx = multiprocessing.get_context("spawn")
    recv, send = ctx.Pipe(duplex=False)
    proc = ctx.Process(target=_child, args=(send, fn, kwargs or {}), daemon=True)
    proc.start()
    send.close()
    try:
        if not recv.poll(limit_s):
            raise DeadlineExceeded(f"did not finish in {limit_s:.0f} s (stopped)")
        try:
            status, value = recv.recv()
        except EOFError:
            proc.join(5)
            raise RuntimeError(f"the trial process ended without a result (exit code {proc.exitcode})") from None
    finally:
        if proc.is_alive():
            proc.kill()
        proc.join(5)
        recv.close()
    if status == "error":
        raise RuntimeError(value)
    return value


def reset_peak(device: torch.device) -> None:
    """Start a peak-memory window (CUDA; nothing on the CPU): see :func:`read_peak_mb`."""
    if device.type == "cuda":
        torch.cuda.synchronize(device)
        torch.cuda.reset_peak_memory_stats(device)


def release_spare(device: torch.device) -> None:
    """Hand torch's unused cached CUDA blocks back to the driver (nothing on the CPU): what a
    first call left behind (cuDNN's algorithm-search workspaces, compile temporaries), so that
    :func:`read_footprint_mb` afterwards sees what the runs hold. A live CUDA graph's private
    pool is not released."""
    if device.type == "cuda":
        torch.cuda.synchronize(device)
        torch.cuda.empty_cache()


def read_footprint_mb(device: torch.device) -> float | None:
    """CUDA memory torch holds now (reserved, MB): weights, inputs, a CUDA graph's pool and the
    blocks the runs since :func:`release_spare` used; ``None`` on the CPU."""
    if device.type != "cuda":
        return None
    torch.cuda.synchronize(device)
    return torch.cuda.memory_reserved(device) / 2**20


def read_peak_mb(device: torch.device) -> float | None:
    """Peak CUDA memory allocated through torch since :func:`reset_peak` (MB); ``None`` on the CPU."""
    if device.type != "cuda":
        return None
    torch.cuda.synchronize(device)
    return torch.cuda.max_memory_allocated(device) / 2**20
