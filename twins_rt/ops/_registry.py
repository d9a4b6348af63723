"""Backend registry and dispatch for the twins_rt ops.

Every backend declares what it supports (devices, dtypes per device, whether its runtime
is present) and, per op, may add input-specific limits. Dispatch asks each backend for the
reasons it cannot take an input; an explicit backend with reasons raises one
:class:`BackendError` listing them, auto selection walks a priority list and falls back
with one logged warning per (op, reason) pair.

Decisions where the spec is silent:

- Per-op choices (:func:`op_backends`, used by deployment profiles) come first and are
  strict: a profile that names a backend for an op gets that backend or an error.
- ``TWINS_RT_BACKEND`` is a preference, not an order: if the named backend cannot run an
  input, auto selection warns once and falls back (an unknown name raises ``ValueError``).
- Auto priority is per op and device, from measurements (each op's ``OpSpec.auto_priority``,
  viewed as ``_AUTO_PRIORITY`` below): on CUDA ``warp`` for the lookups, ``torch`` (cuBLAS /
  cuDNN) where it measured faster; on the CPU ``torch`` everywhere (Warp's CPU backend is
  single-threaded and PoCL pays a buffer set-up per call: there the kernels are the
  correctness path, not the fast one).
- Every backend, ``torch`` included, runs an op through its module ``<op folder>.<backend>``
  and is asked the same questions (``unsupported``, ``auto_skip``); ``torch`` is special only
  as the contract's last resort of auto selection (:data:`FALLBACK`).
"""

from __future__ import annotations

import contextlib
import contextvars
import importlib
import importlib.util
import logging
import os
import sys
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from functools import cache
from types import ModuleType
from typing import Callable

import torch

from twins_rt import kernel_config

from twins_rt.ops import _spec

log = logging.getLogger("twins_rt.ops")

# The registered ops' names in registration order (a live view of the specs).
OPS = _spec.name_view()

ENV_VAR = "TWINS_RT_BACKEND"
# The contract's "else torch": auto selection tries it after the op's priority list.
FALLBACK = "torch"


class BackendError(RuntimeError):
    """An explicitly requested backend cannot run the given input."""


@dataclass(frozen=True)
class Backend:
    """What a backend supports.

    ``probe`` returns ``None`` when the runtime is usable, else a reason with a fix.
    ``dtypes`` maps a device type (``"cpu"``, ``"cuda"``) to the dtypes accepted there.
    ``ops`` are the ops this backend may implement (default: every registered op); it
    implements those whose folder has its module ``<op folder>/<name>.py``. An op it does not
    implement is a reason, not an import error.
    ``torch_autograd``: its modules' ``forward`` is differentiable torch code, called directly
    (autograd and ``torch.compile`` see torch ops); otherwise ``forward`` / ``backward`` are
    wired through ``torch.ops.twins_rt.<op>`` (:mod:`twins_rt.ops._wiring`).
    ``graph_capturable``: its CUDA work can be recorded in a CUDA graph (no host round trip).
    ``host_staged``: CUDA tensors are copied through host memory around each kernel.
    ``pooled_fused_modes``: modes in which its ``corr_lookup_fused`` kernels pool the level-0
    ``f2`` themselves (they get ``(f1, coords, f2)`` and ``num_levels``, not the pooled levels).
    ``prepared_fused_modes``: of those, the modes in which its ``corr_lookup_fused`` module's
    ``target_levels`` builds that pooling once for many calls (``corr_lookup_fused_levels``).
    """

    name: str
    dtypes: dict[str, tuple[torch.dtype, ...]]
    probe: Callable[[], str | None]
    description: str = ""
    tolerance: dict[torch.dtype, tuple[float, float]] = field(default_factory=dict)
    ops: Sequence[str] = OPS
    torch_autograd: bool = False
    graph_capturable: bool = True
    host_staged: bool = False
    pooled_fused_modes: tuple[str, ...] = ()
    prepared_fused_modes: tuple[str, ...] = ()

    @property
    def devices(self) -> tuple[str, ...]:
        return tuple(self.dtypes)

    def unavailable_reason(self) -> str | None:
        return _cached_probe(self.name, self.probe)

    def implements(self, op: str) -> bool:
        return op in self.ops and _has_module(op, self.name)

    def module(self, op: str) -> ModuleType:
        """This backend's module for ``op`` (``<op folder>.<name>``, imported once)."""
        if op not in OPS:
            raise ValueError(f"op must be one of {OPS}, got {op!r}")
        if not self.implements(op):
            have = [o for o in OPS if self.implements(o)]
            raise BackendError(f"backend {self.name!r} does not implement {op} (it implements {have})")
        return backend_module(op, self.name)

    def not_supported_reasons(self, op: str, device: torch.device, dtype: torch.dtype,
                              **inputs: object) -> list[str]:
        if not self.implements(op):  # a fact of the source tree: said first, on any machine
            return [f"backend {self.name!r} does not implement {op}"]
        reason = self.unavailable_reason()
        if reason is not None:
            return [reason]
        reasons = []
        if device.type not in self.dtypes:
            reasons.append(f"device {device.type!r} not supported (supports {list(self.dtypes)})")
        elif dtype not in self.dtypes[device.type]:
            names = [str(d).removeprefix("torch.") for d in self.dtypes[device.type]]
            reasons.append(f"dtype {str(dtype).removeprefix('torch.')} not supported on "
                           f"{device.type} (supports {names})")
        if (not self.graph_capturable and device.type == "cuda" and torch.cuda.is_available()
                and torch.cuda.is_current_stream_capturing()):
            staged = " stages CUDA tensors through host memory, which" if self.host_staged else ""
            reasons.append(f"backend {self.name!r}{staged} cannot be recorded by a CUDA-graph capture; "
                           f"use {' or '.join(b for b, v in BACKENDS.items() if v.graph_capturable)} inside graphs")
        if reasons:
            return reasons
        limits = getattr(self.module(op), "unsupported", None)
        if limits is not None:
            reasons.extend(limits(device=device, dtype=dtype, **inputs))
        return reasons


# (op, backend) -> module, imported on first use (the kernel backends' modules import their
# runtimes, so not before).
_MODULES: dict[tuple[str, str], ModuleType] = {}
# (op, backend) -> module of every ``torch_autograd`` backend, imported at registration.
# Decision: ``dispatch`` calls these modules inside torch.compile's trace, where dynamo cannot
# trace an import and reads a global dict as it was when the trace began (guarding on its
# keys): so this table is filled before any trace and changes only when an op (un)registers.
_DIRECT: dict[tuple[str, str], ModuleType] = {}


def backend_module(op: str, backend: str) -> ModuleType:
    """The module of ``backend`` for ``op``, imported on first use."""
    module = _MODULES.get((op, backend))
    if module is None:
        module = _MODULES[(op, backend)] = importlib.import_module(_spec.get(op).backend_module(backend))
    return module


def direct_module(op: str, backend: str) -> ModuleType:
    """The module of the ``torch_autograd`` backend ``backend`` for ``op`` (a traceable lookup;
    a backend added to ``BACKENDS`` after the op registered joins the table on first use)."""
    module = _DIRECT.get((op, backend))
    if module is None:
        module = _DIRECT[(op, backend)] = backend_module(op, backend)
    return module


@cache
def _has_module(op: str, backend: str) -> bool:
    return importlib.util.find_spec(_spec.get(op).backend_module(backend)) is not None


def _on_spec(event: str, spec: _spec.OpSpec) -> None:
    """Check a new spec's backend names; forget an unregistered op's modules."""
    if event == "register":
        for device, order in spec.auto_priority.items():
            unknown = [b for b in order if b not in BACKENDS]
            if unknown:
                raise ValueError(f"OpSpec({spec.name!r}).auto_priority[{device!r}] names unknown backends "
                                 f"{unknown}; backends are {sorted(BACKENDS)}")
        for name, backend in BACKENDS.items():
            if backend.torch_autograd and backend.implements(spec.name):
                _DIRECT[(spec.name, name)] = backend_module(spec.name, name)
        return
    for table in (_MODULES, _DIRECT):
        for key in [k for k in table if k[0] == spec.name]:
            del table[key]
    _has_module.cache_clear()


_PROBES: dict[tuple, str | None] = {}
# Environment variables a probe's answer depends on: part of the cache key, so changing
# one (tests do, users may) re-probes instead of reusing a stale answer.
# a probe's cache key: the raw text of the variables it depends on (decision: not the parsed
# kernel_config values, so that a bad value is the probe's to report as the reason it fails)
_PROBE_ENV = ("TWINS_RT_OPENCL_PLATFORM", "TWINS_RT_OPENCL_DEVICE")


def _cached_probe(name: str, probe: Callable[[], str | None]) -> str | None:
    key = (name,) + tuple(os.environ.get(v) for v in _PROBE_ENV)
    if key not in _PROBES:
        _PROBES[key] = probe()
    return _PROBES[key]


def _probe_torch() -> str | None:
    return None


def _probe_warp() -> str | None:
    try:
        from twins_rt.ops import _warp_runtime
    except ImportError as exc:  # warp-lang missing or broken
        return f"warp-lang is not importable ({exc}); fix: pip install warp-lang==1.19.0"
    return _warp_runtime.unavailable_reason()


def _probe_opencl() -> str | None:
    try:
        from twins_rt.ops import _opencl_runtime
    except ImportError as exc:
        return f"pyopencl is not importable ({exc}); fix: pip install pyopencl pocl-binary-distribution"
    return _opencl_runtime.unavailable_reason()


_F32_64 = (torch.float32, torch.float64)
_CUDA = (torch.float32, torch.float16, torch.bfloat16)

BACKENDS: dict[str, Backend] = {
    "torch": Backend(
        name="torch",
        dtypes={"cpu": _F32_64 + (torch.bfloat16,), "cuda": _CUDA + (torch.float64,)},
        probe=_probe_torch,
        description="pure-PyTorch reference (the ground truth), autograd by torch",
        torch_autograd=True,
    ),
    "warp": Backend(
        name="warp",
        dtypes={"cpu": _F32_64, "cuda": (torch.float32, torch.float16, torch.float64)},
        probe=_probe_warp,
        description="NVIDIA Warp kernels on the tensor's device, hand-written backward",
        pooled_fused_modes=("stereo",),
        prepared_fused_modes=("stereo",),
    ),
    "opencl": Backend(
        name="opencl",
        dtypes={"cpu": _F32_64, "cuda": (torch.float32,)},
        probe=_probe_opencl,
        description="OpenCL C kernels (PoCL on the CPU; the GPU's OpenCL via host copies)",
        graph_capturable=False,
        host_staged=True,
        pooled_fused_modes=("stereo",),
    ),
}

_spec.subscribe(_on_spec)

# device type -> op -> auto order: a view of each op's ``OpSpec.auto_priority`` (each spec
# cites its measurements). No op lists the CPU: there the torch fallback is first everywhere
# (Warp's CPU backend is single-threaded).
_AUTO_PRIORITY = _spec.TableView(lambda: {
    device: {s.name: s.auto_priority[device] for s in _spec.specs() if device in s.auto_priority}
    for device in dict.fromkeys(d for s in _spec.specs() for d in s.auto_priority)
})


def _auto_skip(op: str, backend: str, **inputs: object) -> str | None:
    """The backend module's ``auto_skip(**features)``: a size choice (not a fallback) that makes
    auto selection take the next backend, with the reason."""
    skip = getattr(BACKENDS[backend].module(op), "auto_skip", None)
    return None if skip is None else skip(**inputs)


@cache
def _warn_once(message: str) -> None:
    log.warning(message)


_OP_CHOICES: contextvars.ContextVar[Mapping[str, str]] = contextvars.ContextVar("twins_rt_op_backends",
                                                                                  default={})


def every_op_on(name: str) -> dict[str, str]:
    """``{op: name}`` for every op the backend ``name`` implements: "this backend everywhere"
    (``TwinsModel.set_backend``, ``profile --backend``). An op it does not implement is left
    out, so it chooses automatically (``ms_deform_attn`` has no OpenCL module)."""
    if name not in BACKENDS:
        raise ValueError(f"backend must be one of {sorted(BACKENDS)}, got {name!r}")
    return {op: name for op in OPS if BACKENDS[name].implements(op)}


def check_op_choices(choices: Mapping[str, str], what: str) -> dict[str, str]:
    """Validate an op -> backend table (``"auto"`` allowed); returns it without the ``auto`` rows.
    Unknown ops or backends raise ``ValueError`` naming ``what[op]``."""
    clean = {}
    for op, name in choices.items():
        if op not in OPS:
            raise ValueError(f"{what}: unknown op {op!r}, expected one of {OPS}")
        if name != "auto" and name not in BACKENDS:
            raise ValueError(f"{what}[{op!r}] must be 'auto' or one of {sorted(BACKENDS)}, got {name!r}")
        if name != "auto":
            clean[op] = name
    return clean


@contextlib.contextmanager
def op_backends(choices: Mapping[str, str]) -> Iterator[None]:
    """Within the block, ops called with ``backend=None`` use ``choices[op]`` (strictly).

    ``choices`` maps op names to backend names; ``"auto"`` (or an absent op) keeps
    automatic selection. Unknown ops or backends raise ``ValueError`` naming the key.
    """
    token = _OP_CHOICES.set(check_op_choices(choices, "op_backends"))
    try:
        yield
    finally:
        _OP_CHOICES.reset(token)


def select_backend(op: str, backend: str | None, device: torch.device, dtype: torch.dtype,
                   **inputs: object) -> Backend:
    """Resolve ``backend`` (a name or ``None`` for auto) for one op call.

    Under ``torch.compile`` the choice is made once, at trace time, in plain Python
    (:func:`_select_at_trace_time`, a constant to the compiler): backend selection stays
    outside the graph, the graph holds the chosen ``torch.ops.twins_rt`` call or the
    reference's torch ops. A changed ``TWINS_RT_BACKEND`` or ``op_backends`` block after
    compilation does not re-select (recompile, or call the op with ``backend=`` named).
    """
    if torch.compiler.is_compiling():
        return BACKENDS[_select_at_trace_time(op, backend, device, dtype, tuple(sorted(inputs.items())))]
    return _select(op, backend, device, dtype, **inputs)


def _select_at_trace_time(op: str, backend: str | None, device: torch.device, dtype: torch.dtype,
                          inputs: tuple) -> str:
    return _select(op, backend, device, dtype, **dict(inputs)).name


def assume_constant_result(fn: Callable) -> Callable:
    """``torch.compiler.assume_constant_result(fn)`` without importing dynamo first: that decorator
    imports ``torch._dynamo`` (1.3 s of a 2-core machine's 2.3 s import of this package), which a
    process that never compiles (eager, a loaded AOT package) has no use for. Dynamo's own
    decorator only marks the function, and dynamo reads the mark when it traces a call, so the
    mark is set directly where dynamo is not loaded yet (``tests/test_ops_contract.py`` checks
    that the decorator still sets exactly this mark)."""
    if "torch._dynamo" in sys.modules:
        return torch.compiler.assume_constant_result(fn)
    fn._dynamo_marked_constant = True
    return fn


_select_at_trace_time = assume_constant_result(_select_at_trace_time)


def _select(op: str, backend: str | None, device: torch.device, dtype: torch.dtype, **inputs: object) -> Backend:
    if backend is None:
        backend = _OP_CHOICES.get().get(op)
    if backend is not None:
        if backend not in BACKENDS:
            raise ValueError(f"backend must be one of {sorted(BACKENDS)} or None, got {backend!r}")
        chosen = BACKENDS[backend]
        reasons = chosen.not_supported_reasons(op, device, dtype, **inputs)
        if reasons:
            raise BackendError(
                f"backend {backend!r} cannot run {op} on {device.type}/"
                f"{str(dtype).removeprefix('torch.')}:\n  - " + "\n  - ".join(reasons)
                + "\n(`twins-rt info` lists the backends available here; pass backend=None "
                "to choose automatically)"
            )
        return chosen
    env = kernel_config.get("backend_preference") or ""
    order: tuple[str, ...] = _spec.get(op).auto_priority.get(device.type, (FALLBACK,))
    if env:
        if env not in BACKENDS:
            raise ValueError(f"{ENV_VAR} must be one of {sorted(BACKENDS)}, got {env!r}")
        order = (env,) + tuple(n for n in order if n != env)
    tried: list[str] = []
    for idx, name in enumerate(order + (FALLBACK,)):
        reasons = BACKENDS[name].not_supported_reasons(op, device, dtype, **inputs)
        skip = _auto_skip(op, name, **inputs) if not reasons and idx < len(order) else None
        if skip:
            log.debug("twins_rt: auto skips %s for %s: %s", name, op, skip)
            continue  # a size choice, not a fallback: no warning
        if not reasons:
            if tried:
                _warn_once(f"twins_rt: {op} falls back to backend {name!r}: " + "; ".join(tried))
            return BACKENDS[name]
        tried.append(f"{name}: {', '.join(reasons)}")
    raise BackendError(f"no backend can run {op} on {device.type}/{dtype}:\n  - " + "\n  - ".join(tried))


def backend_report() -> list[dict[str, object]]:
    """One row per backend: name, available, reason, devices, dtypes (for ``twins-rt info``)."""
    rows = []
    for b in BACKENDS.values():
        reason = b.unavailable_reason()
        rows.append({
            "backend": b.name,
            "available": reason is None,
            "reason": reason or "",
            "devices": {d: [str(t).removeprefix("torch.") for t in ts] for d, ts in b.dtypes.items()},
            "description": b.description,
        })
    return rows
