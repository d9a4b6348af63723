"""OpenCL runtime of the ``opencl`` backend: device selection, programs, buffers, launches.

Device selection (decided here; the spec leaves it open):

- CPU tensors: by default the first platform named ``"Portable Computing Language"``
  (PoCL) that has a CPU device, and its first CPU device. With both Debian's and PyPI's
  PoCL installed there are two such platforms; the first one listed whose compiler builds a
  one-line probe kernel is taken (a device that cannot compile is not usable: the reason
  names the compiler's error).
- CUDA tensors: the first platform with a GPU device (NVIDIA lists its platform twice: the
  first is taken) and its first GPU device. There is no zero-copy between torch CUDA
  memory and OpenCL buffers, so data are staged through host memory.
- ``TWINS_RT_OPENCL_PLATFORM``: a case-insensitive substring of the platform name; the
  first matching platform (that compiles) is used for every tensor device (it must have a device of the
  wanted type unless ``TWINS_RT_OPENCL_DEVICE`` picks one).
- ``TWINS_RT_OPENCL_DEVICE``: an index into ALL devices of the selected platform, in the
  order ``clinfo`` lists them (any device type).

Buffers: when the tensor is on the CPU and the OpenCL device is a CPU device, buffers are
``USE_HOST_PTR`` over the tensor's memory (zero-copy on PoCL); outputs are mapped before
the tensor is read, as the OpenCL spec requires. Otherwise inputs are copied into device
buffers and outputs copied back (timed as transfers by :func:`profiling`).

Programs are built once per (device, dtype, source) and their ``cl.Kernel`` objects kept
(``prg.name`` on every call would create a new kernel each time). Each program is
``common.cl`` followed by one op group's source, with ``-D REAL=float|double``.

Kernel argument convention: Python ints become ``long`` (int64), Python floats become
``REAL`` of the launch's dtype, ``None`` becomes a NULL buffer.
"""

from __future__ import annotations

import os
import threading
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from functools import cache

import numpy as np
import pyopencl as cl  # ImportError here marks the backend unavailable (see _registry)
import torch

from twins_rt import kernel_config
from twins_rt._kernel_loader import opencl_source

PLATFORM_ENV = kernel_config.SWITCHES["opencl_platform"].env
DEVICE_ENV = kernel_config.SWITCHES["opencl_device"].env
POCL_PLATFORM = "Portable Computing Language"

#: Work-group size of every 1-D kernel (global sizes are rounded up to a multiple).
WORK_GROUP_1D = 64


@cache
def _pocl_defaults() -> None:
    """Before the first OpenCL call: PoCL compiles a kernel per launch "specialization" (local
    size, zero global offset, small grid or not), so the first launch of a kernel at a larger
    grid than before runs LLVM again mid-run (seconds, and ~20 MB of peak memory). Every
    kernel here declares reqd_work_group_size, so the generic build already knows its local
    size: build that one only. A value the user set is kept. PoCL reads the variable when it
    compiles a kernel, so setting it here (not at import) is early enough."""
    os.environ.setdefault("POCL_WORK_GROUP_SPECIALIZATION", "0")


def _stage_cpu_tensors() -> bool:
    """The ``opencl_stage_cpu_tensors`` switch: tests run CPU tensors through the host-staging
    path that CUDA tensors take (copies instead of ``USE_HOST_PTR``), without a GPU."""
    return kernel_config.get("opencl_stage_cpu_tensors")

_NP_DTYPE = {torch.float32: np.float32, torch.float64: np.float64}
_CL_REAL = {torch.float32: "float", torch.float64: "double"}


class OpenCLSelectionError(RuntimeError):
    """No OpenCL platform / device matches the defaults or the environment overrides."""


# ---------------------------------------------------------------------------------------
# platform / device selection


def _device_types(dev: cl.Device) -> str:
    names = [n for n in ("CPU", "GPU", "ACCELERATOR", "CUSTOM") if dev.type & getattr(cl.device_type, n, 0)]
    return "|".join(names) or str(dev.type)


def _is_cpu(dev: cl.Device) -> bool:
    return bool(dev.type & cl.device_type.CPU)


def _is_gpu(dev: cl.Device) -> bool:
    return bool(dev.type & cl.device_type.GPU)


def _platforms() -> list[cl.Platform]:
    _pocl_defaults()
    try:
        return list(cl.get_platforms())
    except cl.Error as exc:  # e.g. CL_PLATFORM_NOT_FOUND_KHR when no ICD is installed
        raise OpenCLSelectionError(
            f"no OpenCL platform found ({exc}); fix: pip install pocl-binary-distribution "
            "(CPU) or install your GPU vendor's OpenCL ICD") from exc


def _devices(p: cl.Platform) -> list[cl.Device]:
    try:
        return list(p.get_devices())
    except cl.Error:  # a platform without devices raises CL_DEVICE_NOT_FOUND
        return []


def _listing(platforms: Sequence[cl.Platform]) -> str:
    lines = []
    for p in platforms:
        devs = _devices(p)
        lines.append(f"{p.name!r}: " + (", ".join(f"[{i}] {d.name.strip()} ({_device_types(d)})"
                                                  for i, d in enumerate(devs)) or "no devices"))
    return "; ".join(lines) or "none"


def select_device(tensor_device: str) -> cl.Device:
    """The OpenCL device that runs kernels for tensors on ``tensor_device`` (``"cpu"``/``"cuda"``).

    Raises :class:`OpenCLSelectionError` naming the platforms seen and the fix.
    """
    try:  # both read at every call (the ``call`` policy of kernel_config)
        platform, index = kernel_config.get("opencl_platform"), kernel_config.get("opencl_device")
    except kernel_config.KernelConfigError as exc:
        raise OpenCLSelectionError(str(exc)) from None
    return _select_cached(tensor_device, platform, index)


@cache
def _select_cached(tensor_device: str, env_platform: str, index: int | None) -> cl.Device:
    problems = []
    for dev in _candidates(tensor_device, env_platform, index):
        problem = _compile_problem_cached(dev)
        if problem is None:
            return dev
        problems.append(problem)
    raise OpenCLSelectionError(" | ".join(problems))


_PROBE_SOURCE = "__kernel void twins_rt_probe(__global float *x) { x[get_global_id(0)] *= 2.0f; }"


def _compile_problem_cached(dev: cl.Device) -> str | None:
    """``None`` when the device's compiler builds a one-line kernel, else why, with the
    compiler's first error; one build per device and process. A device can be listed and
    still unable to compile: the PoCL of pocl-binary-distribution 3.0 (LLVM 14) asks for
    ``-target-cpu generic`` on CPUs its LLVM predates (AMD Zen 5, family 26, seen here), which
    x86 rejects, so every build fails; Debian's PoCL 3.1 (LLVM 15) builds there."""
    key = dev.int_ptr
    if key not in _COMPILE_PROBES:
        _COMPILE_PROBES[key] = _compile_problem(dev)
    return _COMPILE_PROBES[key]


_COMPILE_PROBES: dict[int, str | None] = {}


def _compile_problem(dev: cl.Device) -> str | None:
    try:
        cl.Program(cl.Context([dev]), _PROBE_SOURCE).build()
    except (cl.RuntimeError, cl.Error) as exc:
        log = str(exc)
        first = next((ln.strip() for ln in log.splitlines() if "error" in ln.lower() and ":" in ln
                      and "clBuildProgram" not in ln), log.splitlines()[0] if log else type(exc).__name__)
        return (f"OpenCL device {dev.name.strip()!r} ({dev.platform.name.strip()}) cannot compile a kernel "
                f"({first}); fix: a PoCL whose LLVM knows this CPU (set {PLATFORM_ENV} to its platform), "
                f"or another backend (warp, torch)")
    return None


def _candidates(tensor_device: str, env_platform: str, index: int | None) -> list[cl.Device]:
    if tensor_device == "cpu":
        wanted, want_name = _is_cpu, "CPU"
    elif tensor_device == "cuda":
        wanted, want_name = _is_gpu, "GPU"
    else:
        raise OpenCLSelectionError(f"the OpenCL backend runs tensors on 'cpu' or 'cuda', got {tensor_device!r}")
    platforms = _platforms()
    if env_platform:
        matches = [p for p in platforms if env_platform.lower() in p.name.lower()]
        if not matches:
            raise OpenCLSelectionError(f"{PLATFORM_ENV}={env_platform!r} matches no OpenCL platform "
                                       f"(platforms: {_listing(platforms)})")
        if index is None:
            matches = [p for p in matches if any(wanted(d) for d in _devices(p))] or matches
    elif tensor_device == "cpu":
        matches = [p for p in platforms if p.name.strip() == POCL_PLATFORM
                   and (index is not None or any(_is_cpu(d) for d in _devices(p)))]
        if not matches:
            raise OpenCLSelectionError(
                f"no PoCL platform ({POCL_PLATFORM!r}) with a CPU device for CPU tensors "
                f"(platforms: {_listing(platforms)}); fix: pip install pocl-binary-distribution, "
                f"or set {PLATFORM_ENV} to another platform's name")
    else:
        matches = [p for p in platforms if any(_is_gpu(d) for d in _devices(p))]
        if not matches:
            raise OpenCLSelectionError(
                f"no OpenCL platform with a GPU device for CUDA tensors (platforms: "
                f"{_listing(platforms)}); fix: install the GPU vendor's OpenCL ICD, or set "
                f"{PLATFORM_ENV} to a platform to stage through")
    if index is not None:  # the user's one device
        platform = matches[0]
        devices = _devices(platform)
        if index >= len(devices):
            raise OpenCLSelectionError(f"{DEVICE_ENV}={index} is out of range: platform "
                                       f"{platform.name!r} has {len(devices)} device(s) ({_listing([platform])})")
        return [devices[index]]
    # in listing order, the first device of the wanted type of each matching platform: the
    # first that compiles is used (two PoCL installs list two platforms of one name)
    found = [d for d in (next((d for d in _devices(p) if wanted(d)), None) for p in matches) if d is not None]
    if not found:
        platform = matches[0]
        raise OpenCLSelectionError(f"platform {platform.name!r} has no {want_name} device for {tensor_device} "
                                   f"tensors ({_listing([platform])}); set {DEVICE_ENV} to pick one")
    return found


def has_fp64(dev: cl.Device) -> bool:
    return "cl_khr_fp64" in dev.extensions.split() or bool(getattr(dev, "double_fp_config", 0))


def unavailable_reason() -> str | None:
    """``None`` when at least one tensor device type has a usable OpenCL device, else why + fix."""
    reasons = []
    for kind in ("cpu", "cuda"):
        try:
            select_device(kind)
            return None
        except OpenCLSelectionError as exc:
            reasons.append(f"{kind}: {exc}")
    return "no usable OpenCL device: " + " | ".join(reasons)


def device_reasons(device: torch.device, dtype: torch.dtype, *, work_group: int = WORK_GROUP_1D,
                   local_mem_bytes: int = 0, alloc_bytes: int = 0) -> list[str]:
    """Reasons the selected OpenCL device cannot run a launch (empty when it can).

    ``work_group``: the largest work-group size the op launches; ``local_mem_bytes``: its
    largest ``__local`` footprint; ``alloc_bytes``: its largest single buffer.
    """
    try:
        dev = select_device(device.type)
    except OpenCLSelectionError as exc:
        return [str(exc)]
    name = dev.name.strip()
    reasons = []
    if dtype not in _NP_DTYPE:
        reasons.append(f"dtype {dtype} is not supported by the OpenCL kernels (float32, float64)")
    elif dtype == torch.float64 and not has_fp64(dev):
        reasons.append(f"OpenCL device {name!r} has no cl_khr_fp64 (float64); use float32")
    if dev.max_work_group_size < work_group:
        reasons.append(f"OpenCL device {name!r} allows work-groups of {dev.max_work_group_size}, "
                       f"the kernels need {work_group}")
    if local_mem_bytes > dev.local_mem_size:
        reasons.append(f"OpenCL device {name!r} has {dev.local_mem_size} B of local memory, "
                       f"the kernels need {local_mem_bytes} B")
    if alloc_bytes > dev.max_mem_alloc_size:
        reasons.append(f"a buffer of {alloc_bytes / 2**20:.1f} MiB exceeds the largest allocation "
                       f"of OpenCL device {name!r} ({dev.max_mem_alloc_size / 2**20:.1f} MiB)")
    return reasons


def describe_rows() -> list[dict[str, object]]:
    """One row per tensor device type: the OpenCL platform / device it would use."""
    rows: list[dict[str, object]] = []
    for kind in ("cpu", "cuda"):
        try:
            dev = select_device(kind)
        except OpenCLSelectionError as exc:
            rows.append({"tensors": kind, "available": False, "reason": str(exc)})
            continue
        rows.append({
            "tensors": kind, "available": True, "platform": dev.platform.name.strip(),
            "device": dev.name.strip(), "type": _device_types(dev), "version": dev.version.strip(),
            "fp64": has_fp64(dev), "compute_units": dev.max_compute_units,
            "zero_copy": kind == "cpu" and _is_cpu(dev) and not _stage_cpu_tensors(),
        })
    return rows


def describe() -> str:
    """One line for ``twins-rt info``: the OpenCL device serving each tensor device type."""
    parts = []
    for row in describe_rows():
        if row["available"]:
            copy = "zero-copy" if row["zero_copy"] else "staged through host memory"
            parts.append(f"{row['tensors']} tensors -> {row['platform']!r} / {row['device']} "
                         f"({row['type']}, {row['version']}, fp64 {'yes' if row['fp64'] else 'no'}, {copy})")
        else:
            short = str(row["reason"]).split(" (platforms")[0]
            parts.append(f"{row['tensors']} tensors -> none ({short})")
    return "; ".join(parts)


# ---------------------------------------------------------------------------------------
# contexts, queues, programs


@dataclass
class _DeviceState:
    device: cl.Device
    context: cl.Context
    queue: cl.CommandQueue
    programs: dict[tuple[str, torch.dtype], dict[str, cl.Kernel]] = field(default_factory=dict)
    #: a cl.Kernel holds its arguments: set_args + enqueue must not interleave across threads
    lock: threading.Lock = field(default_factory=threading.Lock)


_STATES: dict[int, _DeviceState] = {}


_STATES_LOCK = threading.Lock()


def _state(dev: cl.Device) -> _DeviceState:
    key = dev.int_ptr
    with _STATES_LOCK:
        st = _STATES.get(key)
        if st is None:
            ctx = cl.Context([dev])
            queue = cl.CommandQueue(ctx, properties=cl.command_queue_properties.PROFILING_ENABLE)
            st = _STATES[key] = _DeviceState(dev, ctx, queue)
    return st


def kernels(name: str, device: cl.Device, dtype: torch.dtype) -> dict[str, cl.Kernel]:
    """The kernels of ``kernels/opencl/<name>.cl`` built for ``device`` / ``dtype`` (cached)."""
    st = _state(device)
    key = (name, dtype)
    table = st.programs.get(key)
    if table is None:
        if dtype not in _CL_REAL:
            raise TypeError(f"OpenCL kernels are built for float32 or float64, got {dtype}")
        options = [f"-DREAL={_CL_REAL[dtype]}", f"-DWG1D={WORK_GROUP_1D}"]
        if dtype == torch.float64:
            options.append("-DREAL_IS_DOUBLE=1")
        source = opencl_source("common") + "\n" + opencl_source(name)
        program = cl.Program(st.context, source).build(options=options)
        table = st.programs[key] = {k.function_name: k for k in program.all_kernels()}
    return table


# ---------------------------------------------------------------------------------------
# profiling


@dataclass
class ProfileLog:
    """Device times (seconds) from OpenCL profiling events, collected by :func:`profiling`."""

    kernels: list[tuple[str, float]] = field(default_factory=list)
    transfers: list[tuple[str, int, float]] = field(default_factory=list)  # (direction, bytes, s)
    _pending: list[tuple[str, str, int, cl.Event]] = field(default_factory=list, repr=False)

    def _collect(self) -> None:
        for kind, name, nbytes, ev in self._pending:
            seconds = (ev.profile.end - ev.profile.start) * 1e-9
            if kind == "kernel":
                self.kernels.append((name, seconds))
            else:
                self.transfers.append((name, nbytes, seconds))
        self._pending.clear()

    def kernel_seconds(self) -> float:
        return sum(s for _, s in self.kernels)

    def transfer_seconds(self) -> float:
        return sum(s for _, _, s in self.transfers)


_ACTIVE_LOGS: list[ProfileLog] = []


@contextmanager
def profiling() -> Iterator[ProfileLog]:
    """Record the device time of every kernel and host<->device copy launched inside.

    Kernel times come from ``CL_PROFILING_COMMAND_START/END`` of each launch, so they
    exclude host overhead and transfers; staging copies (non-zero-copy devices) are
    reported separately in ``transfers``. Times are read when each op call finishes.
    """
    log = ProfileLog()
    _ACTIVE_LOGS.append(log)
    try:
        yield log
    finally:
        _ACTIVE_LOGS.remove(log)
        log._collect()


# ---------------------------------------------------------------------------------------
# one op call


class Output:
    """An output of a :class:`Launch`: ``tensor`` holds the result after ``finish()``."""

    def __init__(self, buffer: cl.Buffer, host: torch.Tensor, device: torch.device):
        self.buffer = buffer
        self._host = host
        self._device = device
        self.tensor: torch.Tensor | None = None


class Launch:
    """One op call on the OpenCL device serving ``device`` (the torch tensors' device).

    ``input(t)`` gives a buffer over a contiguous tensor, ``output(shape)`` a buffer whose
    contents become a tensor on ``device`` after :meth:`finish`, ``scratch(n)`` a
    device-only buffer. Launches go to one in-order queue; ``finish`` reads every output
    back (maps zero-copy buffers, copies staged ones) and waits for the queue.
    """

    def __init__(self, device: torch.device, dtype: torch.dtype, program: str):
        if dtype not in _NP_DTYPE:
            raise TypeError(f"the OpenCL backend runs float32 or float64 tensors, got {dtype}")
        self.torch_device = device
        self.dtype = dtype
        self.np_dtype = _NP_DTYPE[dtype]
        self.cl_device = select_device(device.type)
        st = _state(self.cl_device)
        self.context, self.queue = st.context, st.queue
        self.kernels = kernels(program, self.cl_device, dtype)
        self.cpu_device = _is_cpu(self.cl_device)
        self.zero_copy = device.type == "cpu" and self.cpu_device and not _stage_cpu_tensors()
        self._lock = st.lock
        self._keep: list[object] = []  # tensors and buffers that must outlive the launches
        self._outputs: list[Output] = []
        self._logs = list(_ACTIVE_LOGS)

    # -- buffers ---------------------------------------------------------------------
    def _check(self, t: torch.Tensor, what: str) -> None:
        if t.dtype != self.dtype:
            raise TypeError(f"OpenCL {what} must be {self.dtype}, got {t.dtype}")
        if not t.is_contiguous():
            raise ValueError(f"OpenCL {what} must be contiguous (the wiring makes inputs contiguous)")

    def _record(self, kind: str, name: str, nbytes: int, ev: cl.Event) -> None:
        for log in self._logs:
            log._pending.append((kind, name, nbytes, ev))

    def input(self, t: torch.Tensor | None) -> cl.Buffer | None:
        """A read-only buffer with the contents of ``t`` (``None`` stays ``None``)."""
        if t is None:
            return None
        self._check(t, "input")
        mf = cl.mem_flags
        if t.numel() == 0:  # OpenCL has no empty buffers; kernels never read this one
            buf = cl.Buffer(self.context, mf.READ_ONLY, np.dtype(self.np_dtype).itemsize)
        elif self.zero_copy:
            host = t.numpy()
            buf = cl.Buffer(self.context, mf.READ_ONLY | mf.USE_HOST_PTR, hostbuf=host)
            self._keep.append(t)
        else:
            host = np.ascontiguousarray(t.detach().cpu().numpy())
            buf = cl.Buffer(self.context, mf.READ_ONLY, host.nbytes)
            ev = cl.enqueue_copy(self.queue, buf, host, is_blocking=False)
            self._record("transfer", "host_to_device", host.nbytes, ev)
            self._keep.append(host)
        self._keep.append(buf)
        return buf

    def output(self, shape: Sequence[int], *, zero: bool = False) -> Output:
        """A buffer the kernels write; ``zero`` fills it with zeros first (for accumulation)."""
        host = (torch.zeros if zero else torch.empty)(tuple(shape), dtype=self.dtype)
        mf = cl.mem_flags
        if host.numel() == 0:
            buf = cl.Buffer(self.context, mf.READ_WRITE, np.dtype(self.np_dtype).itemsize)
        elif self.zero_copy:
            buf = cl.Buffer(self.context, mf.READ_WRITE | mf.USE_HOST_PTR, hostbuf=host.numpy())
        else:
            buf = cl.Buffer(self.context, mf.READ_WRITE, host.numel() * host.element_size())
            if zero:
                self._fill_zero(buf, host.numel())
        out = Output(buf, host, self.torch_device)
        self._outputs.append(out)
        return out

    def scratch(self, numel: int, *, zero: bool = False) -> cl.Buffer:
        """A device-only buffer of ``numel`` REAL values (never read back)."""
        itemsize = np.dtype(self.np_dtype).itemsize
        buf = cl.Buffer(self.context, cl.mem_flags.READ_WRITE, max(numel, 1) * itemsize)
        if zero and numel > 0:
            self._fill_zero(buf, numel)
        self._keep.append(buf)
        return buf

    def _fill_zero(self, buf: cl.Buffer, numel: int) -> None:
        itemsize = np.dtype(self.np_dtype).itemsize
        cl.enqueue_fill_buffer(self.queue, buf, np.zeros(1, self.np_dtype), 0, numel * itemsize)

    # -- launches --------------------------------------------------------------------
    def _arg(self, a: object) -> object:
        if a is None or isinstance(a, cl.MemoryObjectHolder):
            return a
        if isinstance(a, Output):
            return a.buffer
        if isinstance(a, bool):
            return np.int64(int(a))
        if isinstance(a, (int, np.integer)):
            return np.int64(a)
        if isinstance(a, (float, np.floating)):
            return self.np_dtype(a)
        raise TypeError(f"OpenCL kernel argument must be a buffer, Output, int, float or None, "
                        f"got {type(a).__name__}")

    def run(self, kernel: str, global_size: Sequence[int], local_size: Sequence[int] | None,
            *args: object) -> None:
        """Launch ``kernel``; a zero-sized launch is skipped."""
        if any(g <= 0 for g in global_size):
            return
        knl = self.kernels[kernel]
        values = [self._arg(a) for a in args]
        if len(values) != knl.num_args:
            raise TypeError(f"OpenCL kernel {kernel} takes {knl.num_args} arguments, got {len(values)}")
        gsize = tuple(int(g) for g in global_size)
        lsize = None if local_size is None else tuple(int(x) for x in local_size)
        with self._lock:
            knl.set_args(*values)
            ev = cl.enqueue_nd_range_kernel(self.queue, knl, gsize, lsize)
        self._record("kernel", kernel, 0, ev)

    def run_1d(self, kernel: str, total: int, *args: object) -> None:
        """Launch a 1-D kernel over ``total`` items (rounded up to :data:`WORK_GROUP_1D`)."""
        wg = WORK_GROUP_1D
        self.run(kernel, (-(-total // wg) * wg,), (wg,), *args)

    def finish(self) -> None:
        """Make every output's ``tensor`` valid on the torch device and wait for the queue."""
        for out in self._outputs:
            host = out._host
            if host.numel() == 0:
                pass  # nothing was written
            elif self.zero_copy:
                ary, _ = cl.enqueue_map_buffer(self.queue, out.buffer, cl.map_flags.READ, 0,
                                               (host.numel(),), self.np_dtype, is_blocking=True)
                ary.base.release(self.queue)
            else:
                ev = cl.enqueue_copy(self.queue, host.numpy(), out.buffer, is_blocking=True)
                self._record("transfer", "device_to_host", host.numel() * host.element_size(), ev)
            out.tensor = host if self.torch_device.type == "cpu" else host.to(self.torch_device)
        self.queue.finish()
        for log in self._logs:
            log._collect()
        self._keep.clear()


def time_launches(fn, *, repeat: int = 10, warmup: int = 2) -> dict[str, float]:
    """Median device seconds per call of ``fn()`` (an op call on the OpenCL backend).

    Returns ``kernel_s`` (sum of kernel event times per call, median over ``repeat``),
    ``transfer_s`` (staging copies per call, 0 for zero-copy) and ``wall_s`` (host clock,
    median). For benchmarks; each call's events are read when the call finishes.
    """
    for _ in range(warmup):
        fn()
    kern, xfer, wall = [], [], []
    for _ in range(repeat):
        with profiling() as log:
            t0 = time.perf_counter()
            fn()
            wall.append(time.perf_counter() - t0)
        kern.append(log.kernel_seconds())
        xfer.append(log.transfer_seconds())
    return {"kernel_s": float(np.median(kern)), "transfer_s": float(np.median(xfer)),
            "wall_s": float(np.median(wall))}
