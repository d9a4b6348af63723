"""The kernel configuration: the one reader of the ``TWINS_RT_*`` kernel switches.

:class:`KernelConfig` is a frozen snapshot of every switch the kernel runtimes consult;
:func:`current` gives it, :func:`get` one field of it (the launch paths' cheap read).
Values come from, highest first: an active :func:`kernel_config` override (a test, or the
deploy engine applying a profile's ``[kernels]`` table around its calls), then the
environment. The variables keep the meaning README.md's "Warp switches" gives them.

When a value is read (decision; each switch's ``policy`` in :data:`SWITCHES`):

- ``load``: ``tile_block_dim`` (``TWINS_RT_TILE_BLOCK_DIM``) and ``warp_mathdx``
  (``TWINS_RT_WARP_MATHDX``) are fixed for the process when the Warp runtime loads its
  first kernel module (:func:`fix`). The block size is a Warp module option (Warp hashes,
  compiles and bundles one variant per ``block_dim``) and mathdx is Warp's global
  ``enable_mathdx_gemm``, which enters every module hash; changing either later would leave
  loaded modules on the old setting or compile new variants mid-run (seconds to minutes,
  and outside any kernel bundle). Before that point an override decides the value that is
  fixed; after it, an override asking for another value raises :class:`KernelConfigError`
  (run that setting in its own process, with a kernel bundle built for it).
- ``process``: ``recorded_launches`` (``TWINS_RT_WARP_RECORDED_LAUNCH``) and
  ``pairwise_forward`` (``TWINS_RT_PAIRWISE_FORWARD``), ``stereo_forward`` and
  ``stereo_backward`` (``TWINS_RT_STEREO_FORWARD`` / ``_BACKWARD``), ``deform_forward``
  (``TWINS_RT_DEFORM_FORWARD``), ``attention_forward`` / ``_backward`` (``TWINS_RT_ATTENTION_FORWARD`` /
  ``_BACKWARD``) and ``dwconv_forward`` (``TWINS_RT_DWCONV_FORWARD``) pick between launch paths or
  kernels that are all loaded, so an override changes them at run time; the environment
  is read once per process (:func:`reload` reads it again).
- ``call``: ``kernel_bundle`` (``TWINS_RT_KERNEL_BUNDLE``), ``opencl_platform`` and
  ``opencl_device`` (``TWINS_RT_OPENCL_PLATFORM`` / ``_DEVICE``) are read from the
  environment at every lookup, as before (each is looked up once per module load or
  device selection, not per launch).
- ``eager_custom_op`` (``TWINS_RT_EAGER_CUSTOM_OP``) is read once per process (``process``);
  ``backend_preference`` (``TWINS_RT_BACKEND``, auto selection's first choice) at every
  dispatch (``call``), as before.
- ``cpu_tile_block_dim`` (lanes of a tiled launch on the CPU) and
  ``opencl_stage_cpu_tensors`` (CPU tensors through the host-staging path CUDA tensors
  take) have no variable: tests set them with :func:`kernel_config` to run GPU code paths
  on the CPU.

Overrides are process-wide, like the environment they stand in for (autograd runs CUDA
backward launches on its own threads, which a per-thread override would miss); nested
blocks restore in reverse order.

A bad value, from the environment or an override, raises :class:`KernelConfigError`
(a ``ValueError``) naming the variable or field, what it takes and what it got.
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import threading
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

LOAD, PROCESS, CALL = "load", "process", "call"


class KernelConfigError(ValueError):
    """A kernel switch holds a value it does not take, or asks to change a fixed one."""


@dataclass(frozen=True)
class KernelConfig:
    """Every kernel switch, resolved (see the module docstring for when each is read)."""

    #: CUDA threads per block of the tile modules (128 or 256); fixed at the first module load
    tile_block_dim: int = 128
    #: ``tile_matmul`` through libmathdx (cuBLASDx); fixed at the first module load
    warp_mathdx: bool = False
    #: Warp launches replay a recorded command per kernel and argument signature
    recorded_launches: bool = True
    #: the pairwise layer's forward kernel: ``"wide"`` (register-blocked, any size), ``"px4"`` (4
    #: pixels x 16 outputs a thread, each weight read once for 4 pixels; D-65, opt-in), ``"tile"``
    #: (tile GEMMs where K*D <= 32) or ``"simt"`` (8 outputs a thread)
    pairwise_forward: str = "wide"
    #: the fused stereo lookup's forward kernel: ``"gather"`` (a thread per pixel and level,
    #: packed levels; decision D-50, the fastest on the H100), ``"taps"`` (gather's work over
    #: three threads a pixel and level, a third of its outputs each; D-58, opt-in), ``"window"``
    #: (taps over every level pooled and padded once a call, each channel's targets read as one
    #: window; D-66, opt-in), ``"rows"``
    #: (a block per row strip, pooled rows in shared memory) or ``"pooled"`` (a thread per four
    #: outputs)
    stereo_forward: str = "gather"
    #: its backward: ``"auto"`` (``levels``, or ``strips`` while
    #: ``torch.use_deterministic_algorithms`` is on; D-55), ``"strips"`` (a block per row,
    #: coefficients once per pixel, no atomics, deterministic), ``"levels"`` (a thread per
    #: element: ``g_f1`` gathered, ``g_f2`` by coalesced atomics into per-level rows, then the
    #: pooling's adjoint; D-50), ``"chunks"`` (``levels`` with a thread per 8 channels of a
    #: pixel, one after the other: its ``gD`` row from L1 after the first; D-59, opt-in),
    #: ``"matrix"`` (each row's coefficient matrix, then two GEMMs a row; no atomics; D-72,
    #: opt-in), ``"gather"``
    #: (``g_f1`` a thread per element, ``g_f2`` a block per row with the levels in shared
    #: memory; D-50) or ``"rows"`` (a block per channel row, ``grad_rows`` / ``grad_pooled``)
    stereo_backward: str = "auto"
    #: the deformable sampling's forward kernel: ``"split4x2"`` (each sample's arithmetic in a
    #: first pass, then a thread per two channels, four samples a step; the fastest measured,
    #: D-63), ``"split4x4"`` (split4x2 with four channels a thread read as one vector; D-67,
    #: opt-in), ``"split"`` (the first pass, then a thread per channel; D-57), ``"split4"`` (split's
    #: second pass four samples a step; D-60), ``"lanes"`` (a thread per channel, each lane
    #: repeating its head's arithmetic) or ``"channels"`` (a thread per 8 channels: each sample's
    #: arithmetic once for them)
    deform_forward: str = "split4x2"
    #: linear attention's forward: ``"tile"`` (Warp tile GEMMs, the measured one), ``"simt"``
    #: (register-blocked, no tiles; D-61, opt-in) or ``"vec"`` (operands read as vectors of 8,
    #: ``D`` and ``E`` multiples of 8, else ``tile``; D-68, opt-in)
    attention_forward: str = "tile"
    #: its backward: ``"tile"`` (the measured one), ``"simt"`` (``state_simt`` and
    #: ``gemm_simt``; D-61, opt-in) or ``"vec"`` (the vec kernels; D-69, opt-in)
    attention_backward: str = "tile"
    #: the depthwise convolution's forward kernel (also its input gradient's): ``"rows"`` (by the
    #: launch's size: 4 rows of 8 outputs a thread, the taps in registers, where the launch is
    #: large, else ``strips``; the fastest measured, D-62), ``"strips"`` (a thread per 8 outputs of
    #: a row) or ``"rows4"`` / ``"rows2"`` (4 or 2 rows a thread at every size)
    dwconv_forward: str = "rows"
    #: kernel bundle folders: ``None`` searches the default place, ``()`` uses none
    kernel_bundle: tuple[Path, ...] | None = None
    #: case-insensitive substring of the OpenCL platform name ("": the default choice)
    opencl_platform: str = ""
    #: index into every device of the chosen OpenCL platform (``None``: the default choice)
    opencl_device: int | None = None
    #: lanes per block of a tiled launch on the CPU (tests raise it with Warp's CPU blocks)
    cpu_tile_block_dim: int = 1
    #: CPU tensors take the OpenCL host-staging path of CUDA tensors (tests)
    opencl_stage_cpu_tensors: bool = False
    #: eager op calls go through ``torch.ops.twins_rt`` too, not only compiled ones (A/B, tests)
    eager_custom_op: bool = False
    #: the backend auto selection tries first where it can run the input (``None``: none);
    #: the names are checked by the op registry, which this module does not import
    backend_preference: str | None = None


def _choices(*pairs: tuple[str, Any]) -> Callable[[str, str], Any]:
    """Parser of a variable that takes one of a few spellings (``"0"`` / ``"1"``, ...)."""
    table = dict(pairs)
    *first, last = [repr(s) for s in table]
    spelled = f"{', '.join(first)} or {last}" if first else last

    def parse(env: str, raw: str) -> Any:
        if raw not in table:
            raise KernelConfigError(f"{env} must be {spelled}, got {raw!r}")
        return table[raw]
    return parse


def _bundle_dirs(env: str, raw: str) -> tuple[Path, ...]:
    if raw.strip().lower() in ("off", "0", "none"):
        return ()
    return tuple(Path(p).expanduser() for p in raw.split(os.pathsep) if p.strip())


def _device_index(env: str, raw: str) -> int | None:
    raw = raw.strip()
    if not raw:
        return None
    if not raw.isdigit():  # also refuses "-1" and "+1"
        raise KernelConfigError(f"{env} must be a non-negative integer device index, got {raw!r}")
    return int(raw)


def _one_of(*values: Any) -> Callable[[Any], bool]:
    # type-strict: True is not the block size 1, 128.0 is not 128
    return lambda v: any(type(v) is type(c) and v == c for c in values)


def _paths_or_none(v: Any) -> bool:
    return v is None or (isinstance(v, tuple) and all(isinstance(p, Path) for p in v))


def _index_or_none(v: Any) -> bool:
    return v is None or (type(v) is int and v >= 0)


@dataclass(frozen=True)
class Switch:
    """One field of :class:`KernelConfig`: where it comes from and what it takes."""

    field: str
    env: str | None                       # the variable (None: set by overrides only)
    policy: str                           # LOAD, PROCESS or CALL (module docstring)
    parse: Callable[[str, str], Any] | None  # (variable, its text) -> value; raises KernelConfigError
    valid: Callable[[Any], bool]          # is this a value the field takes (overrides, profiles)
    expected: str                         # what ``valid`` accepts, for messages
    profile: bool = False                 # settable in a deployment profile's [kernels] table
    choices: tuple[str, ...] = ()         # a named switch's names (:func:`_named`), in order

    @property
    def default(self) -> Any:
        return KernelConfig.__dataclass_fields__[self.field].default

    def from_env(self, environ: Mapping[str, str]) -> Any:
        raw = environ.get(self.env) if self.env else None
        return self.default if raw is None or self.parse is None else self.parse(self.env, raw)

    def check(self, value: Any, *, what: str | None = None) -> Any:
        """``value`` when the field takes it (a list of folders becomes a tuple of Paths), else
        :class:`KernelConfigError` naming ``what`` (default: the field)."""
        if self.field == "kernel_bundle" and isinstance(value, (list, tuple)) and \
                all(isinstance(p, (str, Path)) for p in value):
            value = tuple(Path(p) for p in value)
        if not self.valid(value):
            raise KernelConfigError(f"{what or self.field} must be {self.expected}, got {value!r}")
        return value


_BOOL_01 = _choices(("0", False), ("1", True))


def _named(field: str, env: str, *names: str) -> Switch:
    """A run-time switch between named kernels (``process``, settable in a profile): its variable,
    overrides and profiles take exactly ``names``, listed in this order in messages and in
    ``Switch.choices``."""
    *first, last = [repr(n) for n in names]
    return Switch(field, env, PROCESS, _choices(*((n, n) for n in names)), _one_of(*names),
                  f"{', '.join(first)} or {last}", profile=True, choices=names)

#: every switch, in :class:`KernelConfig`'s field order
SWITCHES: dict[str, Switch] = {s.field: s for s in (
    Switch("tile_block_dim", "TWINS_RT_TILE_BLOCK_DIM", LOAD, _choices(("128", 128), ("256", 256)),
           _one_of(128, 256), "128 or 256", profile=True),
    Switch("warp_mathdx", "TWINS_RT_WARP_MATHDX", LOAD, _BOOL_01, _one_of(False, True), "true or false",
           profile=True),
    Switch("recorded_launches", "TWINS_RT_WARP_RECORDED_LAUNCH", PROCESS, _BOOL_01, _one_of(False, True),
           "true or false", profile=True),
    _named("pairwise_forward", "TWINS_RT_PAIRWISE_FORWARD", "wide", "px4", "tile", "simt"),
    _named("stereo_forward", "TWINS_RT_STEREO_FORWARD", "gather", "taps", "window", "rows", "pooled"),
    _named("stereo_backward", "TWINS_RT_STEREO_BACKWARD", "auto", "levels", "chunks", "matrix", "strips", "gather",
           "rows"),
    _named("deform_forward", "TWINS_RT_DEFORM_FORWARD", "split4x2", "split4x4", "split", "split4", "lanes", "channels"),
    _named("attention_forward", "TWINS_RT_ATTENTION_FORWARD", "tile", "simt", "vec"),
    _named("attention_backward", "TWINS_RT_ATTENTION_BACKWARD", "tile", "simt", "vec"),
    _named("dwconv_forward", "TWINS_RT_DWCONV_FORWARD", "rows", "strips", "rows4", "rows2"),
    Switch("kernel_bundle", "TWINS_RT_KERNEL_BUNDLE", CALL, _bundle_dirs, _paths_or_none,
           "None or a list of folders"),
    Switch("opencl_platform", "TWINS_RT_OPENCL_PLATFORM", CALL, lambda env, raw: raw.strip(),
           lambda v: isinstance(v, str), "a string"),
    Switch("opencl_device", "TWINS_RT_OPENCL_DEVICE", CALL, _device_index, _index_or_none,
           "None or a non-negative integer"),
    Switch("cpu_tile_block_dim", None, PROCESS, None, lambda v: type(v) is int and v >= 1, "an integer >= 1"),
    Switch("opencl_stage_cpu_tensors", None, PROCESS, None, _one_of(False, True), "true or false"),
    Switch("eager_custom_op", "TWINS_RT_EAGER_CUSTOM_OP", PROCESS, _BOOL_01, _one_of(False, True), "true or false"),
    Switch("backend_preference", "TWINS_RT_BACKEND", CALL, lambda env, raw: raw.strip() or None,
           lambda v: v is None or (isinstance(v, str) and v.strip() != ""), "None or a backend name"),
)}

#: the switches a deployment profile's ``[kernels]`` table may set
PROFILE_KEYS = tuple(n for n, s in SWITCHES.items() if s.profile)

_LOCK = threading.Lock()
_OVERRIDES: list[dict[str, Any]] = []      # innermost last
_PROCESS_VALUES: dict[str, Any] = {}       # environment values of LOAD / PROCESS switches read so far
_FIXED: dict[str, Any] = {}                # LOAD switches fixed by fix()
_UNREAD = object()


def get(name: str) -> Any:
    """The current value of one switch (overrides, then the fixed or environment value)."""
    switch = SWITCHES[name]
    if name in _FIXED:
        return _FIXED[name]
    for layer in reversed(_OVERRIDES):
        if name in layer:
            return layer[name]
    if switch.policy == CALL:
        return switch.from_env(os.environ)
    value = _PROCESS_VALUES.get(name, _UNREAD)
    if value is _UNREAD:  # a bad value raises here and is read again next time
        value = _PROCESS_VALUES[name] = switch.from_env(os.environ)
    return value


def current() -> KernelConfig:
    """Every switch as :func:`get` answers it now."""
    return KernelConfig(**{name: get(name) for name in SWITCHES})


def fix(name: str) -> Any:
    """Fix a ``load`` switch at its current value for the rest of the process and return it
    (the Warp runtime calls this when it loads its first kernel module)."""
    if SWITCHES[name].policy != LOAD:
        raise KernelConfigError(f"{name} is read at run time ({SWITCHES[name].policy} policy); only "
                                f"{', '.join(n for n, s in SWITCHES.items() if s.policy == LOAD)} are fixed")
    with _LOCK:
        if name not in _FIXED:
            _FIXED[name] = get(name)
        return _FIXED[name]


def fixed() -> dict[str, Any]:
    """The ``load`` switches fixed so far, with their values."""
    return dict(_FIXED)


def validate(values: Mapping[str, Any], *, what: Callable[[str], str] = str) -> dict[str, Any]:
    """``values`` checked field by field (a KernelConfigError names ``what(field)``)."""
    out = {}
    for name, value in values.items():
        if name not in SWITCHES:
            raise KernelConfigError(f"{what(name)} is not a kernel switch; valid ones are {list(SWITCHES)}")
        out[name] = SWITCHES[name].check(value, what=what(name))
    return out


@contextlib.contextmanager
def kernel_config(**overrides: Any) -> Iterator[KernelConfig]:
    """Run the block with these switches overridden (``with kernel_config(pairwise_forward="simt")``);
    yields the resulting :class:`KernelConfig`. A ``load`` switch already fixed at another
    value raises :class:`KernelConfigError` on entry (see the module docstring)."""
    layer = validate(overrides)
    with _LOCK:
        for name, value in layer.items():
            if name in _FIXED and _FIXED[name] != value:
                switch = SWITCHES[name]
                raise KernelConfigError(
                    f"{name} is fixed at {_FIXED[name]!r} in this process (Warp loaded its kernel modules "
                    f"with it), got {value!r}; set {switch.env} or the profile's [kernels] {name} in a new "
                    f"process, with a kernel bundle built for it")
        _OVERRIDES.append(layer)
    try:
        yield current()
    finally:
        with _LOCK:  # this block's own layer, by identity: an outer block's may be an equal dict
            for i in range(len(_OVERRIDES) - 1, -1, -1):
                if _OVERRIDES[i] is layer:
                    del _OVERRIDES[i]
                    break


def reload() -> None:
    """Read the ``process`` switches from the environment again at their next use (fixed
    ``load`` switches stay fixed)."""
    with _LOCK:
        _PROCESS_VALUES.clear()


def describe() -> str:
    """One line: every switch's current value (``twins-rt info``)."""
    parts = []
    for name in SWITCHES:
        try:
            value = get(name)
        except KernelConfigError as exc:
            value = f"invalid ({exc})"
        parts.append(f"{name}={value}{' (fixed)' if name in _FIXED else ''}")
    return "kernel config: " + ", ".join(parts)


__all__ = ["KernelConfig", "KernelConfigError", "SWITCHES", "PROFILE_KEYS", "Switch", "current", "get",
           "fix", "fixed", "kernel_config", "reload", "validate", "describe", "LOAD", "PROCESS", "CALL"]

if list(SWITCHES) != [f.name for f in dataclasses.fields(KernelConfig)]:  # a typo would surface only at first use
    raise RuntimeError("kernel_config.SWITCHES must name KernelConfig's fields, in their order")
