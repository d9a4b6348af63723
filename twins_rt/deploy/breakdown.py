"""Where the time of an engine's forward goes: ``torch.profiler`` over a few calls, grouped.

On CUDA the rows are the kernels the device ran (their own device time); on the CPU they are
the aten and ``twins_rt`` operators (their self CPU time, so nested operators are not counted
twice). Each row is put in a family (:data:`FAMILIES`: convolutions, GEMMs, layout transposes,
casts and copies, upsampling, ``grid_sample``, the ``twins_rt`` kernels, Triton kernels of
inductor, ...) by its name, so two setups (a profile and its torch-only compiled twin) can be
read side by side even where their kernels are named differently.

Decision D-44: the breakdown is taken with the engine's CUDA graph off
(:meth:`InferenceEngine.forward_uncaptured`): the same kernels run, compiled or not, only their
launches differ, and a profiler's view of a graph replay depends on the CUPTI release. The
timed rows of ``twins-rt profile`` replay the graph; the breakdown says where the device time
goes, not what the host adds.
"""

from __future__ import annotations

import dataclasses
import re
from collections.abc import Callable, Iterable
from dataclasses import dataclass

import torch

#: (family, pattern) in match order: the first pattern found in a row's lower-cased name wins
FAMILIES: tuple[tuple[str, str], ...] = (
    ("twins_rt kernels", r"twins_rt|_cuda_kernel_(forward|backward)|corr_lookup|corr_volume|linear_attention|"
                         r"pairwise_sqdiff"),
    ("triton (inductor)", r"triton"),
    # cuDNN's layout kernels before the convolutions: their names hold "cudnn" too
    ("layout transposes", r"nchwtonhwc|nhwctonchw|transpose|permute"),
    ("convolutions", r"conv|fprop|dgrad|wgrad|implicit_gemm|winograd|cudnn|mkldnn"),
    ("matmul / GEMM", r"gemm|cutlass|cublas|nvjet|matmul|addmm|\bmm\b|bmm|aten::linear|scaled_dot_product|flash"),
    ("upsampling", r"upsample|interpolate"),
    ("grid_sample", r"grid_sampler|grid_sample"),
    ("normalisation", r"norm"),
    ("softmax", r"softmax"),
    ("concatenation", r"catarray|aten::cat\b|\bcat_"),
    ("casts / copies", r"copy|aten::to\b|cast|clone|contiguous|memcpy|memset"),
    # elementwise before the reductions: an elementwise kernel's functor may be named max or min
    ("elementwise", r"elementwise|aten::(add|mul|sub|div|sigmoid|tanh|relu|gelu|exp|where|clamp|neg|pow|sqrt|rsub)"),
    ("reductions", r"reduce|aten::(sum|mean|max|min|amax|amin|argmax|topk|sort|norm)"),
)
_COMPILED = tuple((name, re.compile(pat)) for name, pat in FAMILIES)
OTHER = "other"


def family_of(name: str) -> str:
    """The family a kernel's or operator's name belongs to (:data:`FAMILIES`; else ``"other"``)."""
    low = name.lower()
    for fam, pat in _COMPILED:
        if pat.search(low):
            return fam
    return OTHER


@dataclass(frozen=True)
class Row:
    """One kernel or operator of a breakdown: its name, time per forward (ms) and calls per forward."""
    name: str
    family: str
    ms: float
    count: float


@dataclass(frozen=True)
class Breakdown:
    """Device (CUDA kernels) or CPU (operators' self time) time per forward, by family and by name."""
    what: str  # "CUDA kernels, device time" | "CPU operators, self time"
    calls: int
    total_ms: float  # per forward
    families: tuple[tuple[str, float], ...]  # (family, ms per forward), largest first
    top: tuple[Row, ...]  # the largest rows

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def summarise(rows: Iterable[tuple[str, float, int]], *, calls: int, what: str, top: int = 12) -> Breakdown:
    """``rows`` of (name, total microseconds, count) over ``calls`` forwards -> a :class:`Breakdown`."""
    if calls < 1:
        raise ValueError(f"calls must be >= 1, got {calls}")
    merged: dict[str, list[float]] = {}
    for name, us, count in rows:
        if us > 0:
            acc = merged.setdefault(name, [0.0, 0.0])
            acc[0] += us
            acc[1] += count
    items = sorted((Row(name=n, family=family_of(n), ms=us / 1000.0 / calls, count=c / calls)
                    for n, (us, c) in merged.items()), key=lambda r: -r.ms)
    fams: dict[str, float] = {}
    for r in items:
        fams[r.family] = fams.get(r.family, 0.0) + r.ms
    return Breakdown(what=what, calls=calls, total_ms=sum(r.ms for r in items),
                     families=tuple(sorted(fams.items(), key=lambda kv: -kv[1])), top=tuple(items[:top]))


def profile_calls(fn: Callable[[], object], *, device: torch.device, calls: int = 3, top: int = 12) -> Breakdown:
    """Run ``fn`` ``calls`` times under ``torch.profiler`` and group what ran (see the module doc)."""
    from torch.autograd import DeviceType
    from torch.profiler import ProfilerActivity, profile

    cuda = device.type == "cuda"
    acts = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if cuda else [])
    if cuda:
        torch.cuda.synchronize(device)
    with profile(activities=acts) as prof:
        for _ in range(calls):
            fn()
        if cuda:
            torch.cuda.synchronize(device)
    events = prof.key_averages()
    if cuda:
        rows = ((e.key, float(e.self_device_time_total), int(e.count)) for e in events
                if e.device_type == DeviceType.CUDA)
        what = "CUDA kernels, device time"
    else:
        rows = ((e.key, float(e.self_cpu_time_total), int(e.count)) for e in events
                if e.device_type == DeviceType.CPU and not e.key.startswith("ProfilerStep"))
        what = "CPU operators, self time"
    return summarise(rows, calls=calls, what=what, top=top)


def side_by_side(named: dict[str, dict]) -> str:
    """A markdown table of families (ms per forward) for several breakdowns (``Breakdown.to_dict``)."""
    names = list(named)
    fams: list[str] = []
    for b in named.values():
        fams += [f for f, _ in b["families"] if f not in fams]
    lines = ["| family | " + " | ".join(names) + " |", "|---|" + "---|" * len(names)]
    for fam in fams:
        cells = []
        for b in named.values():
            ms = dict((f, v) for f, v in b["families"]).get(fam)
            cells.append("-" if ms is None else f"{ms:.3f}")
        lines.append(f"| {fam} | " + " | ".join(cells) + " |")
    lines.append("| **total** | " + " | ".join(f"**{b['total_ms']:.3f}**" for b in named.values()) + " |")
    return "\n".join(lines) + "\n"


def top_table(b: dict, *, width: int = 90, rows: int | None = None) -> str:
    """A markdown table of one breakdown's largest rows (the first ``rows`` of them; ``None``: all)."""
    lines = ["| kernel / operator | family | ms per forward | calls per forward |", "|---|---|---|---|"]
    for r in b["top"][:rows]:
        name = r["name"] if len(r["name"]) <= width else r["name"][:width - 3] + "..."
        lines.append(f"| `{name.replace('|', '/')}` | {r['family']} | {r['ms']:.3f} | {r['count']:g} |")
    return "\n".join(lines) + "\n"
