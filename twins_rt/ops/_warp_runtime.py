"""Warp runtime helpers: quiet initialisation, availability, torch interop, launches.

Only this module and the ``twins_rt/ops/*/warp.py`` launchers touch ``wp.from_torch`` and
``wp.launch``; the kernel modules under ``kernels/warp`` are plain Warp.

- Tensors reach :func:`arr` detached (``wp.from_torch`` on a tensor that requires grad
  forces a device-wide sync); strided torch views are passed as strided Warp arrays.
  :func:`arr` returns a :class:`TensorArg`; the launch turns it into a kernel parameter.
- A launch replays a recorded ``wp.Launch`` of the same kernel and argument signature
  (see "recorded launches" below): ``wp.launch``'s host work runs once per signature.
- :func:`launch` / :func:`launch_tiled` run on torch's CURRENT CUDA stream
  (``wp.stream_from_torch``) so CUDA-graph capture stays valid; nothing synchronises.
- :func:`acc` gives the accumulator scalar of a dtype: float32 for float16/float32,
  float64 for float64 (see ``kernels/warp/common.py``).
- ``tile_matmul`` on CUDA uses Warp's own shared-memory tile GEMM by default, not
  libmathdx (cuBLASDx): the libmathdx LTO build took minutes per module on a fresh H100
  machine (the whole first `twins-rt check` ran past 9 minutes there), which a kernel
  cache that starts empty on every GPU lease cannot afford. ``TWINS_RT_WARP_MATHDX=1``
  (the ``warp_mathdx`` switch of :mod:`twins_rt.kernel_config`) turns cuBLASDx back on
  (its builds are cached in ``~/.cache/warp`` like any other).
- Kernel modules come from :func:`kernels` with their ``block_dim`` fixed, one CUDA
  variant per module (:mod:`twins_rt.ops._warp_modules`); on the first CUDA launch into
  a module the launch path loads it from a matching kernel bundle when there is one
  (:mod:`twins_rt.ops._aot`), else Warp compiles it as before. Imports run one way:
  this module -> ``_aot`` -> ``_warp_modules``.
"""

from __future__ import annotations

import contextlib
import os
import threading
from collections.abc import Iterator
from functools import cache
from typing import Any, Sequence

import torch
import warp as wp  # ImportError here marks the backend unavailable (see _registry._probe_warp)

from twins_rt import kernel_config
from twins_rt.ops import _aot, _warp_modules


# Kernel modules and Warp's initialisation live one layer down (_warp_modules, which the
# bundle code _aot imports too); re-exported here for the launchers (``rt.kernels(...)``).
kernels = _warp_modules.kernels
unavailable_reason = _warp_modules.unavailable_reason
module_block_dim = _warp_modules.module_block_dim
tile_block_dim = _warp_modules.tile_block_dim

_WP_DTYPES = {torch.float16: wp.float16, torch.float32: wp.float32, torch.float64: wp.float64}


# (Warp module name, CUDA ordinal) pairs whose kernel-bundle lookup has been done.
_BUNDLE_CHECKED: set[tuple[str, int]] = set()
_BUNDLE_LOCK = threading.Lock()


def _bundle_load(kernel: wp.Kernel, device: Any) -> None:
    """Once per module and CUDA device: load the module from a matching kernel bundle.
    Marked done only after the load, under a lock: a second thread (autograd's backward
    thread) arriving meanwhile waits instead of launching, which would JIT-compile the
    module beside the bundle load."""
    key = (kernel.module.name, device.ordinal)
    if key in _BUNDLE_CHECKED:
        return
    with _BUNDLE_LOCK:
        if key in _BUNDLE_CHECKED:
            return
        try:
            _aot.load_from_bundle(kernel.module, device)
        finally:  # a failed lookup is not retried at every launch (load_from_bundle logs why)
            _BUNDLE_CHECKED.add(key)


def wp_dtype(dtype: torch.dtype) -> Any:
    if dtype not in _WP_DTYPES:
        raise TypeError(f"the Warp backend supports float16/float32/float64 tensors, got {dtype}")
    return _WP_DTYPES[dtype]


def acc(dtype: torch.dtype, value: float) -> Any:
    """``value`` as the accumulator scalar of ``dtype`` (float64 for float64, else float32)."""
    return wp.float64(value) if dtype == torch.float64 else wp.float32(value)


def acc_dtype(dtype: torch.dtype) -> torch.dtype:
    return torch.float64 if dtype == torch.float64 else torch.float32


class TensorArg:
    """A detached tensor bound for a Warp launch as an array of ``dtype`` (what :func:`arr`
    returns; :func:`launch` / :func:`launch_tiled` take it in ``inputs``)."""

    __slots__ = ("tensor", "dtype")

    def __init__(self, tensor: torch.Tensor, dtype: Any):
        self.tensor = tensor
        self.dtype = dtype

    def warp(self) -> wp.array:
        """The zero-copy ``wp.array`` view (strides kept), through ``wp.from_torch``."""
        return wp.from_torch(self.tensor, dtype=self.dtype)

    def ctype(self) -> Any:
        """The kernel-parameter descriptor (``array_t``) of the same view, built from the
        tensor's pointer, shape and byte strides without a ``wp.array``: equal to
        ``self.warp().__ctype__()`` (tested), at a fraction of the cost."""
        t = self.tensor
        size = t.element_size()
        # a vector dtype (arr_vec4) takes the last dimension as its elements
        lead = t.dim() - (1 if wp.types.type_is_vector(self.dtype) else 0)
        return _array_t()(data=t.data_ptr(), grad=0, ndim=lead, shape=t.shape[:lead],
                          strides=tuple(st * size for st in t.stride()[:lead]))


@cache
def _array_t() -> type:
    """Warp's array descriptor struct (not exported by name): the ctype of an empty array."""
    return type(wp.from_torch(torch.empty(0)).__ctype__())


#: Warp's array descriptor holds 32-bit shapes and byte strides, and its kernels form each
#: index term ``i * stride`` in 32-bit ``int`` arithmetic (``native/array.h``: ``byte_offset``)
INT32_LIMIT = 2**31


def int32_offset_problem(t: torch.Tensor) -> str | None:
    """Why a Warp kernel cannot index ``t`` (a dimension whose last index times its byte
    stride reaches 2**31: the offset would wrap and read or write elsewhere), else ``None``.
    Dimensions of size 1 are never indexed past 0 and do not count. A launch runs this for
    every argument, so the common case (contiguous and under 2 GiB in all: no dimension can
    span more) is answered first, without the loop."""
    size = t.element_size()
    if t.numel() * size < INT32_LIMIT and t.is_contiguous():
        return None
    for d, (n, st) in enumerate(zip(t.shape, t.stride())):
        if n > 1 and (n - 1) * st * size >= INT32_LIMIT:
            return (f"dimension {d} of a {tuple(t.shape)} {str(t.dtype).removeprefix('torch.')} tensor spans "
                    f"{(n - 1) * st * size / 2**30:.1f} GiB; Warp indexes arrays with 32-bit byte offsets "
                    f"(< 2 GiB per dimension)")
    return None


def arr(t: torch.Tensor) -> TensorArg:
    """Launch argument: a zero-copy Warp view of the tensor, detached (strides kept).
    Raises ``ValueError`` for a tensor Warp's 32-bit offsets cannot index
    (:func:`int32_offset_problem`) instead of letting a kernel wrap around."""
    problem = int32_offset_problem(t)
    if problem is not None:
        raise ValueError(f"{problem}; use backend='torch' at this size")
    # int32: index tables the launchers build themselves (never an op's input)
    return TensorArg(t.detach(), wp.int32 if t.dtype == torch.int32 else wp_dtype(t.dtype))


def arr_vec4(t: torch.Tensor) -> TensorArg:
    """Launch argument: a zero-copy Warp view of ``(..., 4)`` ``t`` as an array of ``vec4`` of
    its float dtype (:func:`arr_vec`)."""
    return arr_vec(t, 4)


def arr_vec(t: torch.Tensor, length: int) -> TensorArg:
    """Launch argument: a zero-copy Warp view of ``(..., length)`` ``t`` as an array of vectors of
    ``length`` of its dtype. A kernel reads such an element as ``length`` loads at constant
    offsets from one address (Warp copies a vector element by element: sm_90 SASS shows scalar
    loads, no 128-bit ones), so the index arithmetic is paid once for ``length`` values. The
    last dimension must be contiguous and the tensor 16-byte aligned."""
    if t.dim() < 2 or t.shape[-1] != length or t.stride(-1) != 1 or t.data_ptr() % 16:
        raise ValueError(f"arr_vec needs a 16-byte aligned (..., {length}) tensor with a contiguous last "
                         f"dimension, got shape {tuple(t.shape)}, strides {t.stride()}")
    problem = int32_offset_problem(t)
    if problem is not None:
        raise ValueError(f"{problem}; use backend='torch' at this size")
    return TensorArg(t.detach(), wp.types.vector(length=length, dtype=wp_dtype(t.dtype)))


def aligned16(t: torch.Tensor) -> torch.Tensor:
    """``t``, or a contiguous copy where its first element is not 16-byte aligned (a view into a
    larger tensor): an operand :func:`arr_vec` takes."""
    return t if t.data_ptr() % 16 == 0 else t.clone(memory_format=torch.contiguous_format)


# (CUDA ordinal, raw stream handle) -> Warp stream. The ordinal is part of the key: every
# device's default stream has the handle 0, and a Warp stream belongs to one device.
_STREAMS: dict[tuple[int, int], wp.Stream] = {}
_STREAMS_LOCK = threading.Lock()


def warp_stream(ts: torch.cuda.Stream) -> wp.Stream:
    """The Warp view of the torch stream ``ts``, made once per (device, stream).

    Cached because ``wp.stream_from_torch`` registers a new Warp stream object each call
    and unregisters it when collected: per-launch churn that has no business inside a
    CUDA-graph capture. Made under a lock: two wrappers of one stream (two threads' first
    launches) would leave Warp's registration to whichever is collected first.
    """
    key = (ts.device.index, ts.cuda_stream)
    ws = _STREAMS.get(key)
    if ws is None:
        with _STREAMS_LOCK:
            ws = _STREAMS.get(key)
            if ws is None:
                ws = _STREAMS[key] = wp.stream_from_torch(ts)
    return ws


def _stream(device: torch.device) -> wp.Stream | None:
    """The Warp view of torch's current stream on ``device`` (``None`` on the CPU)."""
    if device.type != "cuda":
        return None
    return warp_stream(torch.cuda.current_stream(device))


def prepare_capture(torch_stream: torch.cuda.Stream) -> wp.Stream:
    """What :func:`external_capture` needs made before ``torch.cuda.graph`` starts capturing:
    Warp initialised (``wp.init`` creates streams and memory pools, which a capture forbids)
    and the Warp view of ``torch_stream``, which it returns. Raises ``RuntimeError`` when
    Warp does not initialise."""
    reason = unavailable_reason()
    if reason is not None:
        raise RuntimeError(reason)
    return warp_stream(torch_stream)


_CAPTURE_MODES = {"global": 0, "thread_local": 1, "relaxed": 2}  # cudaStreamCaptureMode


@contextlib.contextmanager
def external_capture(torch_stream: torch.cuda.Stream, mode: str = "thread_local") -> Iterator[None]:
    """Tell Warp that ``torch.cuda.graph`` is capturing on ``torch_stream`` (enter it INSIDE
    the ``torch.cuda.graph`` block, with the ``capture_error_mode`` torch was given): Warp's
    own recipe for mixed torch / Warp graphs (``wp.capture_begin(external=True)`` on the same
    stream, modules loaded beforehand by a warm-up run).

    No ``wp.ScopedStream`` here: entering one makes the new stream wait on an event of
    Warp's previous stream, a cross-stream dependency on work outside the capture. The
    launches name their stream explicitly (:func:`launch`).
    """
    if mode not in _CAPTURE_MODES:
        raise ValueError(f"mode must be one of {sorted(_CAPTURE_MODES)}, got {mode!r}")
    ws = prepare_capture(torch_stream)  # a lookup when done before the capture began, as it should be
    wp.capture_begin(stream=ws, force_module_load=False, external=True,
                     capture_mode=wp.CaptureMode(_CAPTURE_MODES[mode]))
    try:
        yield
    except BaseException as exc:  # keep the first error in front; a failed end is only a note
        try:
            wp.capture_end(stream=ws)
        except Exception as end_exc:  # noqa: BLE001
            exc.add_note(f"Warp's capture_end failed as well: {end_exc}")
        raise
    wp.capture_end(stream=ws)


def launch(kernel: wp.Kernel, dim: Sequence[int], inputs: Sequence[Any], device: torch.device) -> None:
    """Launch ``kernel`` over ``dim`` on the torch device's current stream; skips empty grids."""
    if any(int(d) == 0 for d in dim):
        return
    wdev = wp.device_from_torch(device)
    block_dim = None
    if wdev.is_cuda:
        _bundle_load(kernel, wdev)
        block_dim = kernel.module.options["block_dim"]
    _launch(kernel, tuple(int(d) for d in dim), inputs, wdev, _stream(device), block_dim)


def tiled_block_dim(device: torch.device) -> int:
    """Threads per block of a tiled launch on ``device``: :func:`tile_block_dim` on CUDA, the
    ``cpu_tile_block_dim`` switch (1 unless a test raises it) on the CPU."""
    return tile_block_dim() if device.type == "cuda" else kernel_config.get("cpu_tile_block_dim")


def launch_tiled(kernel: wp.Kernel, dim: Sequence[int], inputs: Sequence[Any], device: torch.device) -> None:
    """``wp.launch_tiled`` with :func:`tile_block_dim` threads per block on CUDA (the
    ``cpu_tile_block_dim`` switch, 1, on the CPU): the grid ``dim`` plus the trailing thread
    dimension, as ``wp.launch_tiled`` does."""
    if any(int(d) == 0 for d in dim):
        return
    wdev = wp.device_from_torch(device)
    if wdev.is_cuda:
        block = tile_block_dim()
        if kernel.module.options["block_dim"] != block:
            raise RuntimeError(
                f"tile kernel {kernel.key!r} lives in Warp module {kernel.module.name!r}, whose block_dim is "
                f"{kernel.module.options['block_dim']}, not the tile block size {block}; add the module to "
                f"_warp_modules.TILED_MODULES and load it through kernels()")
        _bundle_load(kernel, wdev)
    if len(dim) > 3:
        raise ValueError(f"a tiled launch takes a grid of at most 3 dimensions, got {tuple(dim)}")
    # Lanes per block on the CPU: Warp runs one unless ``wp.config.enable_cpu_blocks`` is on
    # (cooperative fibers); tests raise both to run the CUDA lane logic of tile kernels here.
    block_dim = tiled_block_dim(device)
    _launch(kernel, (*(int(d) for d in dim), block_dim), inputs, wdev, _stream(device), block_dim)


# --- recorded launches -------------------------------------------------------------------
# ``wp.launch`` spends most of a small op's time on the host: it infers the overload of a
# generic kernel, looks the module up, validates and packs every argument, and each argument
# first needs a ``wp.array`` from ``wp.from_torch``. On an H100 every Warp op of bench_ops
# took ~0.5 ms whatever its size (the same work as OpenCL kernels: 0.08-0.2 ms), i.e. it was
# host-bound (benchmarks/results/h100-2026-12-16-session4). So the first launch of a
# (kernel, device, argument signature) goes through ``wp.launch(..., record_cmd=True)``,
# which does all of that once and returns a ``wp.Launch``; later launches of the same
# signature only write the new array descriptors and scalars into its parameter block
# (``set_param_at_index_from_ctype``), change its grid when it differs, and replay it.
# The signature is every argument's kind: (Warp dtype, ndim) of an array, the type of a
# scalar, so the recorded command is the overload and parameter layout that ``wp.launch``
# would pick for these arguments. Not recorded (every call through ``wp.launch``): a
# ``wp.array`` argument, a launch Warp returns no plain ``wp.Launch`` for (its deterministic
# mode), and any launch while Warp's own API capture (APIC) is active, which needs the
# ``wp.array`` objects. Replays skip ``wp.launch``'s per-launch extras: ``print_launches``,
# ``verify_cuda``, the CHECKED / STRICT ``launch_array_access_mode`` checks and ``wp.Tape``
# recording (none of which twins_rt uses); ``TWINS_RT_WARP_RECORDED_LAUNCH=0`` (the
# ``recorded_launches`` switch, also a profile's [kernels] key) turns recording off for them,
# and for A/B timing. Kernel parameters are copied at launch
# (``cuLaunchKernel``), so reusing one parameter block is also valid inside a CUDA-graph
# capture. The recorded commands are per thread (``threading.local``): autograd runs CUDA
# backward functions on its own device threads while other threads may run forwards, and a
# command's parameter block must not be rewritten by one thread while another launches it.
_LOCAL = threading.local()
LAUNCH_STATS = {"recorded": 0, "replayed": 0, "plain": 0}


def _recorded() -> dict[tuple, list]:
    """This thread's recorded commands: key -> [wp.Launch or None (not replayable), its grid]."""
    table = getattr(_LOCAL, "recorded", None)
    if table is None:
        table = _LOCAL.recorded = {}
    return table


def _recording_on() -> bool:
    """The ``recorded_launches`` switch (``TWINS_RT_WARP_RECORDED_LAUNCH``, or an override)."""
    return kernel_config.get("recorded_launches")


def _apic_active() -> bool:
    runtime = getattr(getattr(wp, "_src", None), "context", None)
    runtime = getattr(runtime, "runtime", None)
    return getattr(runtime, "_apic_capture", None) is not None


def _signature(inputs: Sequence[Any]) -> tuple | None:
    sig = []
    for x in inputs:
        if isinstance(x, TensorArg):
            sig.append((x.dtype, x.tensor.dim()))
        elif isinstance(x, wp.array):
            return None
        else:
            sig.append(type(x))
    return tuple(sig)


# Warp's CPU kernels run on the calling thread with the GIL released, and its CPU tile kernels
# keep their emulated shared memory in static storage: two threads running them at once
# corrupted each other's results (measured: 4 threads x 400 tiled ``corr_volume`` calls, half
# of one output wrong, with recorded and with plain launches) or crashed. CPU launches run
# one at a time; CUDA launches only enqueue work and need no lock.
_CPU_LAUNCH_LOCK = threading.Lock()


def _launch(kernel: wp.Kernel, dim: tuple[int, ...], inputs: Sequence[Any], wdev: Any,
            stream: wp.Stream | None, block_dim: int | None) -> None:
    if wdev.is_cpu:
        with _CPU_LAUNCH_LOCK:
            _launch_on(kernel, dim, inputs, wdev, stream, block_dim)
    else:
        _launch_on(kernel, dim, inputs, wdev, stream, block_dim)


def _plain(kernel: wp.Kernel, dim: tuple[int, ...], inputs: Sequence[Any], wdev: Any, stream: wp.Stream | None,
           block_dim: int | None, record_cmd: bool = False) -> Any:
    """``wp.launch`` with every TensorArg as a ``wp.array`` (``record_cmd``: only record)."""
    return wp.launch(kernel, dim=dim, inputs=[x.warp() if isinstance(x, TensorArg) else x for x in inputs],
                     device=wdev, stream=stream, block_dim=block_dim, record_cmd=record_cmd)


def _launch_on(kernel: wp.Kernel, dim: tuple[int, ...], inputs: Sequence[Any], wdev: Any,
               stream: wp.Stream | None, block_dim: int | None) -> None:
    sig = _signature(inputs) if _recording_on() else None
    entry = None
    if sig is not None and not _apic_active():
        key = (kernel, wdev.alias, block_dim, sig)
        recorded = _recorded()
        entry = recorded.get(key)
        if entry is None:
            cmd = _plain(kernel, dim, inputs, wdev, stream, block_dim, record_cmd=True)
            # not a plain wp.Launch (Warp's deterministic mode): launched plainly from now on
            entry = recorded[key] = [cmd if type(cmd) is wp.Launch else None, dim]
            if entry[0] is not None:
                LAUNCH_STATS["recorded"] += 1
        elif entry[0] is not None:
            LAUNCH_STATS["replayed"] += 1
    if entry is None or entry[0] is None:
        LAUNCH_STATS["plain"] += 1
        _plain(kernel, dim, inputs, wdev, stream, block_dim)
        return
    cmd = entry[0]
    # Every argument goes in as a ctype, also on the recording call: the command then holds
    # no wp.array, so it keeps no tensor of the call that recorded it alive.
    for i, x in enumerate(inputs):
        if isinstance(x, TensorArg):
            cmd.set_param_at_index_from_ctype(i, x.ctype())
        else:  # through Warp's own conversion (pack_arg): float16 parameters, numpy scalars, ...
            cmd.set_param_at_index(i, x)
    if entry[1] != dim:
        cmd.set_dim(dim)
        entry[1] = dim
    cmd.launch(stream)


def cdiv(a: int, b: int) -> int:
    return -(-a // b)


SPLIT_TARGET_BLOCKS = 264  # ~2 blocks per H100 SM


def split_reduction(steps_total: int, blocks: int, device: torch.device) -> tuple[int, int]:
    """``(splits, steps)`` of a reduction over ``steps_total`` tiles whose kernel has ``blocks``
    blocks without splitting: on CUDA enough splits to reach ~:data:`SPLIT_TARGET_BLOCKS`
    blocks (each split sums ``steps`` tiles, the last one fewer; the launcher adds the split
    partials in a fixed order), on the CPU none (tile kernels run serially there)."""
    if steps_total <= 0:  # nothing to reduce (e.g. an image of 0 pixels): one split of 0 steps writes zeros
        return 1, 0
    splits = 1 if device.type == "cpu" else max(1, min(steps_total, cdiv(SPLIT_TARGET_BLOCKS, blocks)))
    steps = cdiv(steps_total, splits)
    return cdiv(steps_total, steps), steps


def describe() -> str:
    """One line for ``twins-rt info``: the kernel bundles this process would consider."""
    found = _aot.bundles()
    if not found:
        dirs = kernel_config.get("kernel_bundle")
        where = (f"{_aot.BUNDLE_ENV}=off" if dirs == () else os.pathsep.join(map(str, dirs)) if dirs
                 else f"{_aot.default_bundle_root()}/kernel-bundle*")
        return f"kernel bundles: none ({where}); CUDA modules compile on first use"
    return "kernel bundles: " + "; ".join(
        f"{b.path} (sm_{',sm_'.join(map(str, b.manifest.archs))}, Warp {b.manifest.warp_version}, "
        f"mathdx {'on' if b.manifest.mathdx else 'off'}, {len(b.manifest.modules)} modules)" for b in found)
