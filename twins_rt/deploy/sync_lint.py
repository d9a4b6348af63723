"""Find the ops of a forward that would make a CUDA device wait for the host (or the reverse).

A CUDA-graph capture fails at the first op that synchronises: reading a value back
(``.item()``, ``bool(t)``, ``int(t)``), ops whose output size depends on the data
(``nonzero``, boolean-mask indexing, ``masked_select``, ``unique``, ``repeat_interleave``
without ``output_size``), or a tensor built from Python data inside the forward
(``torch.tensor(list, device=...)`` is a pageable host-to-device copy). On a CUDA machine
``torch.cuda.set_sync_debug_mode("error")`` finds these at run time (the engine uses it in
its warm-up); this module finds the same ops on the CPU, through a ``TorchDispatchMode``,
so the suite can hold the model to it without a GPU.

It sees aten ops only: a kernel launched outside torch (Warp, OpenCL) is invisible to it,
and so is a sync done by a library directly; those are the GPU probe's job
(``benchmarks/capture_probe.py``).
"""

from __future__ import annotations

import traceback
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import torch
from torch.utils._python_dispatch import TorchDispatchMode

# aten op names (without overload) that synchronise on CUDA, and why
SYNCING_OPS = {
    "_local_scalar_dense": "reads a value back to the host (.item(), bool(), int(), float())",
    "nonzero": "output size depends on the data",
    "masked_select": "output size depends on the data",
    "_unique2": "output size depends on the data",
    "unique_dim": "output size depends on the data",
    "unique_consecutive": "output size depends on the data",
    "repeat_interleave": "output size depends on the data unless output_size is given",
    "lift_fresh": "builds a tensor from Python data (a pageable host-to-device copy on CUDA)",
    "equal": "returns a Python bool",
    "is_nonzero": "returns a Python bool",
}


@dataclass(frozen=True)
class SyncSite:
    """One syncing op: its aten name, why it syncs, and where in the Python source it ran."""

    op: str
    reason: str
    where: str  # the innermost frames of project code that called it

    def __str__(self) -> str:
        return f"{self.op} ({self.reason}) at {self.where}"


def _is_bool_mask_index(func: Any, args: tuple) -> bool:
    if func._schema.name != "aten::index" or len(args) < 2:
        return False
    return any(isinstance(i, torch.Tensor) and i.dtype == torch.bool for i in (args[1] or []))


def _where() -> str:
    frames = [f for f in traceback.extract_stack()[:-3] if "twins_rt" in f.filename and "sync_lint" not in f.filename]
    if not frames:
        return "<outside twins_rt>"
    return " <- ".join(f"{f.filename.rsplit('twins_rt', 1)[-1].lstrip('/')}:{f.lineno}" for f in reversed(frames[-3:]))


class _Recorder(TorchDispatchMode):
    def __init__(self) -> None:
        super().__init__()
        self.sites: list[SyncSite] = []

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        name = func._schema.name.split("::", 1)[-1]
        sized = name == "repeat_interleave" and (kwargs or {}).get("output_size") is not None
        if name in SYNCING_OPS and not sized:
            self.sites.append(SyncSite(name, SYNCING_OPS[name], _where()))
        elif _is_bool_mask_index(func, args):
            self.sites.append(SyncSite("index", "boolean-mask indexing: output size depends on the data", _where()))
        return func(*args, **(kwargs or {}))


def find_host_syncs(fn: Callable[..., Any], *args: Any, **kwargs: Any) -> tuple[Any, list[SyncSite]]:
    """Run ``fn(*args, **kwargs)`` and return its result and every syncing op it ran, in order."""
    recorder = _Recorder()
    with recorder:
        result = fn(*args, **kwargs)
    return result, recorder.sites
