"""CUDA-graph capture of a callable, the one way the engine and the benchmarks capture.

:func:`capture_graph` warms ``fn`` up on a side stream, then captures one call of it into a
``torch.cuda.CUDAGraph`` on that stream with Warp's external-capture scope open (Warp
launches on torch's current stream, so its kernels land in the same graph). Used by
:class:`~twins_rt.deploy.InferenceEngine` (whole forwards), ``benchmarks/bench_ops.py``
(graph replay of ten op forwards) and ``benchmarks/capture_probe.py`` (each op alone);
before this module each had its own copy of the warm-up / capture sequence.

Decisions:

- the warm-up runs on the capture stream itself (``warmup`` passes): Warp module loads,
  recorded launches, cuDNN / cuBLAS plans and the allocator's pools are made there, not
  during capture; the caller's stream waits for the side stream before and after.
- ``sync_check=True`` runs one more warm-up pass under
  ``torch.cuda.set_sync_debug_mode("error")``: an op that would wait for the GPU
  (``.item()``, ``nonzero()``, a pageable host copy) raises there with its own traceback,
  reported as ``"<what>: the call synchronises with the host ..."``, instead of later
  invalidating the capture with CUDA's "operation failed due to a previous error during
  capture".
- capture uses ``capture_error_mode="thread_local"`` (:data:`CAPTURE_MODE`; torch's default
  ``"global"`` also refuses unsafe CUDA calls from other threads, such as a data loader's),
  and Warp is told the same mode.
- autograd / inference mode are the caller's: enter ``torch.no_grad()`` or
  ``torch.inference_mode()`` around the call.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import torch

from twins_rt import ops

#: ``torch.cuda.graph``'s ``capture_error_mode`` and Warp's capture mode
CAPTURE_MODE = "thread_local"


def warp_capture(stream: torch.cuda.Stream):
    """Warp's external-capture scope on ``stream`` when the Warp backend is usable, else nothing.

    Call it BEFORE ``torch.cuda.graph`` begins (then enter the returned scope inside it):
    the call initialises Warp and makes its view of ``stream``, and Warp's first
    initialisation creates streams and memory pools, which a capture does not allow (a
    captured call that never used Warp, a torch-only profile, would otherwise initialise
    it there)."""
    if ops.BACKENDS["warp"].unavailable_reason() is not None:
        return contextlib.nullcontext()
    from twins_rt.ops import _warp_runtime

    _warp_runtime.prepare_capture(stream)
    return _warp_runtime.external_capture(stream, mode=CAPTURE_MODE)


@dataclass
class CapturedGraph:
    """A captured call: ``graph.replay()`` re-runs it and rewrites ``output`` in place."""

    graph: torch.cuda.CUDAGraph
    output: Any
    stream: torch.cuda.Stream

    def replay(self) -> Any:
        self.graph.replay()
        return self.output


def capture_graph(fn: Callable[[], Any], *, device: torch.device | str | None = None, warmup: int = 1,
                  sync_check: bool = False, stream: torch.cuda.Stream | None = None,
                  what: str = "the call", remedy: str = "") -> CapturedGraph:
    """Warm ``fn`` up ``warmup`` times on a side stream (plus one checked pass with
    ``sync_check``), then capture one call of it; ``what`` names it in errors and ``remedy``
    (e.g. ``"set cuda_graph = false"``) is added to the synchronisation error.

    ``warmup >= 1`` (decision): the first call loads Warp modules and records launches, which
    must not happen inside a capture. ``stream``: the side stream to use (a new one on
    ``device`` when None; the engine keeps one for all its captures). Raises ``ValueError``
    for ``warmup < 1`` and ``RuntimeError`` naming ``what`` when the call synchronises
    (``sync_check``) or the capture fails.
    """
    if not isinstance(warmup, int) or isinstance(warmup, bool) or warmup < 1:
        raise ValueError(f"warmup must be an int >= 1 (the first call may not run inside a capture), got {warmup!r}")
    device = torch.device("cuda") if device is None else torch.device(device)
    stream = torch.cuda.Stream(device=device) if stream is None else stream
    caller = torch.cuda.current_stream(device)
    stream.wait_stream(caller)
    with torch.cuda.stream(stream):
        for _ in range(warmup):
            fn()
        if sync_check:
            previous = torch.cuda.get_sync_debug_mode()
            torch.cuda.set_sync_debug_mode("error")
            try:
                fn()
            except RuntimeError as exc:
                if "synchroniz" not in str(exc):  # torch: "called a synchronizing CUDA operation"
                    raise
                hint = f" ({remedy})" if remedy else ""
                raise RuntimeError(f"{what}: the call synchronises with the host, so it cannot be captured "
                                   f"as a CUDA graph{hint}: {exc}") from exc
            finally:
                torch.cuda.set_sync_debug_mode(previous)
    caller.wait_stream(stream)
    graph = torch.cuda.CUDAGraph()
    warp_scope = warp_capture(stream)  # before the capture begins (see warp_capture)
    try:
        with torch.cuda.graph(graph, stream=stream, capture_error_mode=CAPTURE_MODE), warp_scope:
            output = fn()
    except RuntimeError as exc:
        raise RuntimeError(f"{what}: CUDA-graph capture failed ({type(exc).__name__}: {exc}); "
                           f"Warp or CUDA may have printed the first error above") from exc
    return CapturedGraph(graph=graph, output=output, stream=stream)
