"""Deployment profiles: a TOML file that loads into a validated :class:`DeployProfile`.

A profile is untrusted input: it is parsed with :mod:`tomllib` (data only, nothing is
evaluated), every key is checked against the dataclass, and an unknown key or a bad
value raises :class:`ProfileError` naming the file, the key, what was expected and what
came. Example (``profiles/tiny-640x320.toml``)::

    name = "tiny-640x320"
    backbone = "tiny"           # tiny | small | base | large
    geometry = "stereo"         # stereo | flow
    parsing = "semantic"        # semantic | instance
    num_classes = 19
    size = [640, 320]           # input width, height (multiples of 32)
    batch = 1
    iters = 12
    precision = "fp16"          # fp32 | fp16 | bf16
    fused_lookup = true
    cuda_graph = true
    compile = false
    compile_freezing = false    # with compile: weights become constants of the compiled graph
    compile_regions = false     # with compile: encoders, one iteration and heads compiled apart
    channels_last = false
    cudnn_benchmark = true      # cuDNN times its convolution algorithms once per shape (CUDA)
    device = "cuda"             # cuda | cpu

    [backends]                  # per op: auto | torch | warp | opencl
    corr_lookup_fused = "warp"

    [kernels]                   # optional: kernel switches (twins_rt.kernel_config)
    tile_block_dim = 256        # 128 | 256: CUDA threads per block of the tile modules
    warp_mathdx = false         # tile_matmul through libmathdx (cuBLASDx)
    recorded_launches = true    # Warp launches replay recorded commands
    pairwise_forward = "wide"   # wide | px4 | tile | simt
    stereo_forward = "gather"   # gather | taps | window | rows | pooled: the fused stereo lookup's forward kernel
    stereo_backward = "auto"    # auto | strips | levels | chunks | matrix | gather | rows: its backward
    deform_forward = "split4x2" # split4x2 | split4x4 | split | split4 | lanes | channels: the deformable sampling's forward kernel
    attention_forward = "tile"  # tile | simt | vec: linear attention's forward
    attention_backward = "tile" # tile | simt | vec: its backward
    dwconv_forward = "rows"     # rows | strips | rows4 | rows2: the depthwise convolution's forward kernel

A ``[kernels]`` key overrides its ``TWINS_RT_*`` variable inside the engine's calls.
``tile_block_dim`` and ``warp_mathdx`` are fixed for the process when Warp loads its first
kernel module: a profile that asks for another value than the process already runs with
is refused when the engine is built (run it in its own process, with a kernel bundle built
for that setting: ``TWINS_RT_TILE_BLOCK_DIM=256 twins-rt build-kernels``, ``--mathdx``).

Shipped profiles and names: the top-level ``profiles/*.toml`` ship inside the package as
``twins_rt.profiles`` (pyproject.toml's package-dir, as ``kernels/`` ships as
``twins_rt.kernels``); :func:`resolve_profile` turns a bare name (``tiny-640x320``, with or
without ``.toml``) into the shipped file, so ``twins-rt profile tiny-640x320`` works in an
install as well as in a clone. Decision: a path that exists wins over a shipped name, and
an unknown name is one line listing the shipped names.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from twins_rt import kernel_config
from twins_rt._files import read_toml
from twins_rt._limits import MAX_BATCH, MAX_ITERS, MAX_SIDE, MIN_ITERS
from twins_rt._names import GEOMETRIES, PRECISIONS
from twins_rt.errors import TwinsError
from twins_rt.models.config import ALL_BACKBONES
from twins_rt.ops import BACKENDS, OPS

#: the backbone names a profile accepts: every one create_model builds (the paper's four, then
#: timm's small ConvNeXts for CPU smoke runs and tests), from the one table in models/config.py
BACKBONES = tuple(ALL_BACKBONES)

#: keys that only mean something with ``compile = true`` (setting one without it is an error)
NEEDS_COMPILE = ("compile_freezing", "compile_regions")


class ProfileError(TwinsError):
    """A deployment profile is malformed; the message names the key."""


def _check_needs_compile(source: str, value_of: Callable[[str], Any]) -> None:
    """ProfileError naming the first :data:`NEEDS_COMPILE` key that is on while ``compile`` is off
    (``value_of(key)``: the value in whatever holds them, a profile or the dict being read)."""
    for key in NEEDS_COMPILE:
        if value_of(key) and not value_of("compile"):
            raise ProfileError(f"{source}: key '{key}' = true needs compile = true, got compile = false")


@dataclass(frozen=True)
class DeployProfile:
    """Everything that decides how the model is built and run for deployment."""

    name: str
    backbone: str = "tiny"
    geometry: str = "stereo"
    parsing: str = "semantic"
    num_classes: int = 19
    size: tuple[int, int] = (640, 320)  # (width, height)
    batch: int = 1
    iters: int = 12
    precision: str = "fp32"
    backends: dict[str, str] = field(default_factory=dict)
    fused_lookup: bool = True
    cuda_graph: bool = False
    compile: bool = False
    #: inductor's ``freezing`` (inference only): parameters are folded into the compiled graph
    #: as constants, so convolution weights are laid out once at compile time and constant
    #: subexpressions are folded. Needs ``compile = true`` (decision: an error, not ignored).
    compile_freezing: bool = False
    #: with ``compile``: compile three regions (encoders, ONE refinement iteration, heads; see
    #: ``TwinsModel.with_compiled_regions``) instead of the whole forward with its iterations
    #: unrolled. Compile time falls with the iteration count; whether the run time matches
    #: the whole-forward compile is for the device to tell (``tune`` tries it). Needs
    #: ``compile = true`` (an error, not ignored, like ``compile_freezing``).
    compile_regions: bool = False
    channels_last: bool = False
    #: ``torch.backends.cudnn.benchmark`` inside the engine's calls: on the first call of each
    #: input shape cuDNN times its convolution algorithms and keeps the fastest (a deployment
    #: runs fixed shapes, so that first call is paid once, before any CUDA-graph capture).
    #: Decision: on by default (without it cuDNN's heuristics picked float16 kernels that
    #: transpose NCHW <-> NHWC around every convolution on the H100). No effect on the CPU.
    cudnn_benchmark: bool = True
    device: str = "cuda"
    #: the ``[kernels]`` table: kernel switches (:data:`twins_rt.kernel_config.PROFILE_KEYS`)
    #: the engine applies around its calls; a switch not named keeps the process's value
    kernels: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        # numeric fields of a profile built directly (load_profile / profile_from_dict check every key first)
        src = f"DeployProfile {self.name!r}"
        _int(src, "num_classes", self.num_classes, 1)
        _int(src, "batch", self.batch, 1, MAX_BATCH)
        _int(src, "iters", self.iters, MIN_ITERS, MAX_ITERS)
        _expect(src, "size", self.size, isinstance(self.size, (list, tuple)) and len(self.size) == 2
                and all(isinstance(v, int) and not isinstance(v, bool) and 32 <= v <= MAX_SIDE and v % 32 == 0
                        for v in self.size),
                f"(width, height), multiples of 32 of at most {MAX_SIDE}")
        _check_needs_compile(src, lambda key: getattr(self, key))
        _kernels(src, self.kernels)

    @property
    def width(self) -> int:
        return self.size[0]

    @property
    def height(self) -> int:
        return self.size[1]

    def replace(self, **changes: Any) -> "DeployProfile":
        """A validated copy with ``changes`` applied."""
        data = dataclasses.asdict(self)
        data.update(changes)
        return profile_from_dict(data, source=f"{self.name} (modified)")

    def to_toml(self) -> str:
        """TOML text that :func:`load_profile` reads back into an equal profile."""
        lines = []
        for f in dataclasses.fields(self):
            if f.name in _TABLES:
                continue
            lines.append(f"{f.name} = {_toml_value(getattr(self, f.name))}")
        lines.append("")
        lines.append("[backends]")
        lines += [f"{_toml_key(op)} = {_toml_value(b)}" for op, b in sorted(self.backends.items())]
        if self.kernels:  # optional: profiles without it read (and write) as before
            lines += ["", "[kernels]"]
            lines += [f"{_toml_key(k)} = {_toml_value(v)}" for k, v in sorted(self.kernels.items())]
        return "\n".join(lines) + "\n"


#: the fields written as TOML tables after the plain keys
_TABLES = ("backends", "kernels")


#: TOML basic-string escapes; other control characters are written as \uXXXX
_TOML_ESCAPES = {"\\": "\\\\", '"': '\\"', "\n": "\\n", "\t": "\\t", "\r": "\\r", "\b": "\\b", "\f": "\\f"}


def _toml_key(k: str) -> str:
    """A bare TOML key when it can be one, else a quoted key."""
    return k if k and all(c.isascii() and (c.isalnum() or c in "_-") for c in k) else _toml_value(k)


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float) and not math.isfinite(v):
        return "nan" if v != v else ("inf" if v > 0 else "-inf")
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, str):
        return '"' + "".join(_TOML_ESCAPES.get(c) or (f"\\u{ord(c):04x}" if ord(c) < 0x20 or ord(c) == 0x7F else c)
                             for c in v) + '"'
    if isinstance(v, (tuple, list)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def _expect(source: str, key: str, value: Any, ok: bool, what: str) -> None:
    if not ok:
        raise ProfileError(f"{source}: key {key!r} must be {what}, got {value!r}")


def _int(source: str, key: str, value: Any, minimum: int, maximum: int | None = None) -> int:
    ok = isinstance(value, int) and not isinstance(value, bool) and value >= minimum
    if maximum is None:
        _expect(source, key, value, ok, f"an integer >= {minimum}")
    else:
        _expect(source, key, value, ok and value <= maximum, f"an integer in [{minimum}, {maximum}]")
    return value


def _bool(source: str, key: str, value: Any) -> bool:
    _expect(source, key, value, isinstance(value, bool), "true or false")
    return value


def _choice(source: str, key: str, value: Any, choices: tuple[str, ...]) -> str:
    _expect(source, key, value, value in choices, "one of " + ", ".join(repr(c) for c in choices))
    return value


def _kernels(source: str, table: Any) -> dict[str, Any]:
    """The ``[kernels]`` table, checked key by key (ProfileError naming ``kernels.<key>``)."""
    _expect(source, "kernels", table, isinstance(table, dict), "a table of kernel switch = value")
    for key, value in table.items():
        if key not in kernel_config.PROFILE_KEYS:
            raise ProfileError(f"{source}: key 'kernels.{key}' is not a kernel switch; valid keys are "
                               f"{list(kernel_config.PROFILE_KEYS)}")
        try:
            kernel_config.SWITCHES[key].check(value)
        except kernel_config.KernelConfigError:
            raise ProfileError(f"{source}: key 'kernels.{key}' must be {kernel_config.SWITCHES[key].expected}, "
                               f"got {value!r}") from None
    return dict(table)


def profile_from_dict(data: dict[str, Any], *, source: str = "<profile>") -> DeployProfile:
    """Validate a parsed profile. Raises :class:`ProfileError` naming the offending key."""
    known = {f.name for f in dataclasses.fields(DeployProfile)}
    unknown = sorted(set(data) - known)
    if unknown:
        raise ProfileError(f"{source}: unknown key(s) {unknown}; valid keys are {sorted(known)}")
    if "name" not in data:
        raise ProfileError(f"{source}: key 'name' is required")
    name = data["name"]
    _expect(source, "name", name, isinstance(name, str) and name.strip() != "", "a non-empty string")
    kw: dict[str, Any] = {"name": name}
    if "backbone" in data:
        kw["backbone"] = _choice(source, "backbone", data["backbone"], BACKBONES)
    if "geometry" in data:
        kw["geometry"] = _choice(source, "geometry", data["geometry"], GEOMETRIES)
    if "parsing" in data:
        kw["parsing"] = _choice(source, "parsing", data["parsing"], ("semantic", "instance"))
    if "num_classes" in data:
        kw["num_classes"] = _int(source, "num_classes", data["num_classes"], 1)
    if "size" in data:
        size = data["size"]
        _expect(source, "size", size, isinstance(size, (list, tuple)) and len(size) == 2,
                "[width, height], two integers")
        w, h = (_int(source, "size", v, 32, MAX_SIDE) for v in size)
        _expect(source, "size", size, w % 32 == 0 and h % 32 == 0, "[width, height] with multiples of 32")
        kw["size"] = (w, h)
    for key, minimum, maximum in (("batch", 1, MAX_BATCH), ("iters", MIN_ITERS, MAX_ITERS)):
        if key in data:
            kw[key] = _int(source, key, data[key], minimum, maximum)
    if "precision" in data:
        kw["precision"] = _choice(source, "precision", data["precision"], PRECISIONS)
    if "device" in data:
        kw["device"] = _choice(source, "device", data["device"], ("cuda", "cpu"))
    for key in ("fused_lookup", "cuda_graph", "compile", "compile_freezing", "compile_regions", "channels_last",
                "cudnn_benchmark"):
        if key in data:
            kw[key] = _bool(source, key, data[key])
    if "backends" in data:
        table = data["backends"]
        _expect(source, "backends", table, isinstance(table, dict), "a table of op = backend")
        for op, b in table.items():
            if op not in OPS:
                raise ProfileError(f"{source}: key 'backends.{op}' is not an op; valid ops are {list(OPS)}")
            _choice(source, f"backends.{op}", b, ("auto",) + tuple(BACKENDS))
        kw["backends"] = dict(table)
    if "kernels" in data:
        kw["kernels"] = _kernels(source, data["kernels"])
    _check_needs_compile(source, kw.get)  # here, so that the message names the file
    prof = DeployProfile(**kw)
    if prof.cuda_graph and prof.device != "cuda":
        raise ProfileError(f"{source}: key 'cuda_graph' = true needs device = 'cuda', got {prof.device!r}")
    uncapturable = [(o, b) for o, b in prof.backends.items() if b in BACKENDS and not BACKENDS[b].graph_capturable]
    if prof.cuda_graph and uncapturable:
        op, b = uncapturable[0]
        why = f" ({b} stages CUDA tensors through host memory)" if BACKENDS[b].host_staged else ""
        ok = " or ".join(n for n, v in BACKENDS.items() if v.graph_capturable)
        raise ProfileError(f"{source}: key 'backends.{op}' = '{b}' cannot run inside a CUDA graph{why}; "
                           f"use {ok}, or cuda_graph = false")
    if prof.precision != "fp32" and prof.device == "cpu" and prof.precision == "fp16":
        raise ProfileError(f"{source}: key 'precision' = 'fp16' is not supported on device 'cpu' (use fp32 or bf16)")
    return prof


def shipped_profiles_dir() -> Path:
    """The folder of the shipped profiles: the installed package ``twins_rt.profiles``, or
    the top-level ``profiles/`` of a source tree (the same files)."""
    pkg = Path(__file__).resolve().parents[1]
    installed = pkg / "profiles"
    if installed.is_dir() and any(installed.glob("*.toml")):
        return installed
    return pkg.parent / "profiles"


def shipped_profiles() -> dict[str, Path]:
    """Shipped profile name (file stem) -> its file, sorted by name."""
    folder = shipped_profiles_dir()
    return {p.stem: p for p in sorted(folder.glob("*.toml"))} if folder.is_dir() else {}


def resolve_profile(name_or_path: str | Path) -> Path:
    """The TOML file ``name_or_path`` means: an existing path as it is, else the shipped
    profile of that name (``tiny-640x320`` or ``tiny-640x320.toml``). Raises
    ``FileNotFoundError`` (one line, listing the shipped names) for neither."""
    path = Path(name_or_path)
    if path.is_file():
        return path
    shipped = shipped_profiles()
    stem = path.name[:-5] if path.name.endswith(".toml") else path.name
    # a bare name only: "profiles/x.toml" that does not exist is a missing path, not a name
    if len(path.parts) == 1 and stem in shipped:
        return shipped[stem]
    names = ", ".join(shipped) or "none found"
    raise FileNotFoundError(f"deployment profile {str(name_or_path)!r} does not exist (neither a file nor a "
                            f"shipped profile name); shipped profiles: {names}")


def load_profile(path: str | Path) -> DeployProfile:
    """Read and validate a TOML deployment profile: a path, or a shipped profile's name
    (:func:`resolve_profile`)."""
    path = resolve_profile(path)
    return profile_from_dict(read_toml(path, label=str(path), error=ProfileError), source=str(path))
