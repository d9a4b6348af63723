"""Profile deployment profiles on this device: latency, FPS, peak memory; JSON, markdown, PNG.

Every profile is measured next to the fp32 eager reference model of the same backbone,
input size and batch (``precision="fp32"``, no CUDA graph, no compile, automatic
backends, volume or fused lookup as the model picks), in the same process, so speed-ups
compare numbers from the same run on the same device.

Report decisions: the paper's FPS is one RTX 4090's, so a CPU row shows "-" in that column
(a number beside it would read as this device's target); a row shows its profile's
``[kernels]`` switches, so two profiles that differ only there (an A/B run) are told apart;
:func:`noisy_rows` flags rows whose runs disagree widely (p90 / median above
:data:`NOISY_P90_OVER_MEDIAN`), which ``twins-rt profile`` prints as a loaded-machine warning.
"""

from __future__ import annotations

import dataclasses
import json
import platform
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import torch

from twins_rt._files import write_atomic, write_text_atomic
from twins_rt.deploy.engine import InferenceEngine, reset_compiled
from twins_rt.deploy.profile import DeployProfile
from twins_rt.deploy.timing import measure_latency, read_peak_mb, reset_peak


@dataclass
class ProfileResult:
    profile: str
    role: str  # "profile" | "reference" | "sweep"
    backbone: str
    geometry: str
    parsing: str
    size: tuple[int, int]
    batch: int
    iters: int
    precision: str
    cuda_graph: bool
    compile: bool
    compile_freezing: bool
    compile_regions: bool
    fused_lookup: bool
    channels_last: bool
    cudnn_benchmark: bool
    backends: dict
    device: str
    params_m: float
    median_ms: float
    p90_ms: float
    p99_ms: float
    fps: float
    #: peak CUDA memory allocated through torch over the first call (warm-up passes, compile,
    #: CUDA-graph capture) and the timed runs, MB (None on the CPU). Decision D-40: the first
    #: call is inside the window because a CUDA graph allocates its buffers at capture, in a
    #: private pool that stays reserved, so replays alone allocate nothing (a window over one
    #: replay showed little more than the weights)
    peak_memory_mb: float | None
    runs: int
    paper_params_m: float | None = None
    paper_fps: float | None = None  # the paper's FPS at 640x320 on one RTX 4090 (its anchor)
    #: the first call, synchronised, in seconds: what a deployment pays once per shape before
    #: the timed runs (torch.compile's trace and compile, cuDNN's search, the CUDA-graph capture).
    #: Not a cold compile when inductor's cache already holds parts of it (an earlier row or run
    #: of the same process or TORCHINDUCTOR_CACHE_DIR); benchmarks/compile_time.py times cold ones
    first_call_s: float | None = None
    error: str = ""
    #: the profile's ``[kernels]`` switches (empty: the process's own values)
    kernels: dict = dataclasses.field(default_factory=dict)
    #: p10 latency, ms (with p90: the spread of the runs)
    p10_ms: float = float("nan")


#: p90 / median above which a row's runs are called too far apart to trust (a loaded machine)
NOISY_P90_OVER_MEDIAN = 1.5


def noisy_rows(results: list["ProfileResult"], *, threshold: float = NOISY_P90_OVER_MEDIAN) -> list["ProfileResult"]:
    """Rows whose p90 / median is above ``threshold`` (measured rows only)."""
    return [r for r in results if not r.error and r.median_ms > 0 and r.p90_ms / r.median_ms > threshold]


def noise_warning(results: list["ProfileResult"], *, threshold: float = NOISY_P90_OVER_MEDIAN) -> str:
    """One line naming the rows whose runs disagree widely, or ``""``."""
    rows = noisy_rows(results, threshold=threshold)
    if not rows:
        return ""
    worst = ", ".join(f"{r.profile} p90/median {r.p90_ms / r.median_ms:.1f}" for r in rows)
    return (f"warning: runs disagree widely ({worst}; threshold {threshold}): the machine looks loaded, "
            f"these numbers are not reliable; rerun on an idle machine or with more --runs")


def reference_of(profile: DeployProfile) -> DeployProfile:
    """The fp32 eager model of the same backbone, size and batch."""
    return profile.replace(name=f"{profile.name}@fp32-eager", precision="fp32", cuda_graph=False, compile=False,
                           compile_freezing=False, compile_regions=False, channels_last=False, backends={},
                           fused_lookup=profile.geometry == "flow")


def device_name(device: torch.device) -> str:
    if device.type == "cuda":
        return torch.cuda.get_device_name(device)
    return f"cpu ({platform.processor() or platform.machine()}, {torch.get_num_threads()} threads)"


def measure_profile(profile: DeployProfile, *, role: str = "profile", device: str | None = None, warmup: int = 5,
                    runs: int = 30, max_seconds: float = 60.0, model_overrides: dict | None = None) -> ProfileResult:
    """Build the profile's engine and time it on random images (random weights: latency does
    not depend on them)."""
    from twins_rt.models import PAPER_FPS, PAPER_PARAMS_M

    dev = torch.device(device or profile.device)
    common = dict(profile=profile.name, role=role, backbone=profile.backbone, geometry=profile.geometry,
                  parsing=profile.parsing, size=profile.size, batch=profile.batch, iters=profile.iters,
                  precision=profile.precision, cuda_graph=profile.cuda_graph, compile=profile.compile,
                  compile_freezing=profile.compile_freezing, compile_regions=profile.compile_regions,
                  fused_lookup=profile.fused_lookup,
                  channels_last=profile.channels_last, cudnn_benchmark=profile.cudnn_benchmark,
                  backends=dict(profile.backends), device=device_name(dev), kernels=dict(profile.kernels),
                  paper_params_m=PAPER_PARAMS_M.get(profile.backbone), paper_fps=PAPER_FPS.get(profile.backbone))
    try:
        engine = InferenceEngine(profile, device=dev, model_overrides=model_overrides)
        params = sum(p.numel() for p in engine.model.parameters()) / 1e6
        t, s = engine.example_inputs()
        reset_peak(dev)  # the window holds the first call: a CUDA graph's buffers are allocated at capture
        t0 = time.perf_counter()
        engine(t, s)
        if dev.type == "cuda":
            torch.cuda.synchronize(dev)
        first = time.perf_counter() - t0
        lat = measure_latency(lambda: engine(t, s), device=dev, warmup=warmup, runs=runs, max_seconds=max_seconds)
        peak = read_peak_mb(dev)
        result = ProfileResult(**common, params_m=params, median_ms=lat.median_ms, p90_ms=lat.p90_ms,
                               p99_ms=lat.p99_ms, fps=lat.fps(profile.batch), peak_memory_mb=peak, runs=lat.runs,
                               first_call_s=first, p10_ms=lat.p10_ms)
    except (RuntimeError, ValueError, torch.cuda.OutOfMemoryError) as exc:
        result = ProfileResult(**common, params_m=float("nan"), median_ms=float("nan"), p90_ms=float("nan"),
                               p99_ms=float("nan"), fps=float("nan"), peak_memory_mb=None, runs=0,
                               error=f"{type(exc).__name__}: {str(exc).splitlines()[0][:300]}")
    finally:
        if profile.compile:  # this row's engine is done (see reset_compiled)
            reset_compiled()
        if dev.type == "cuda":
            torch.cuda.empty_cache()
    return result


def profile_deployments(profiles: list[DeployProfile], *, device: str | None = None, reference: bool = True,
                        batches: tuple[int, ...] = (), sizes: tuple[tuple[int, int], ...] = (), warmup: int = 5,
                        runs: int = 30, max_seconds: float = 60.0, progress: bool = True,
                        model_overrides: dict | None = None,
                        on_result: Callable[[list[ProfileResult]], None] | None = None) -> list[ProfileResult]:
    """Measure each profile (plus its fp32 eager reference, batch and size sweeps).

    ``on_result(results so far)`` runs after each measurement: ``twins-rt profile`` writes its
    report there, so a run stopped part-way (a time limit, a machine taken back) keeps the
    rows it finished (a compiled profile takes minutes per shape)."""
    from tqdm import tqdm

    jobs: list[tuple[DeployProfile, str]] = []
    for p in profiles:
        jobs.append((p, "profile"))
        if reference:
            jobs.append((reference_of(p), "reference"))
        jobs += [(p.replace(name=f"{p.name}@b{b}", batch=b), "sweep") for b in batches if b != p.batch]
        jobs += [(p.replace(name=f"{p.name}@{w}x{h}", size=(w, h)), "sweep") for w, h in sizes if (w, h) != p.size]
    results = []
    for prof, role in tqdm(jobs, desc="profile", unit="run", disable=not progress):
        results.append(measure_profile(prof, role=role, device=device, warmup=warmup, runs=runs,
                                       max_seconds=max_seconds, model_overrides=model_overrides))
        if on_result is not None:
            on_result(list(results))
    return results


def _is_cpu(row: ProfileResult) -> bool:
    return row.device.startswith("cpu")


def _kernels_cell(row: ProfileResult) -> str:
    return ",".join(f"{k}={_cell_value(v)}" for k, v in sorted(row.kernels.items())) or "-"


def _cell_value(v) -> str:
    return str(v).lower() if isinstance(v, bool) else str(v)


def to_markdown(results: list[ProfileResult]) -> str:
    """The report table. CPU rows leave the paper's (RTX 4090) FPS out; see the module docstring."""
    head = ("| profile | role | backbone | size | batch | iters | precision | graph | backends | kernels | params M | "
            "median ms | p90 ms | p99 ms | FPS | peak MB | first call s | speed-up vs fp32 eager | "
            "paper params M / FPS (RTX 4090, GPU rows only) |")
    lines = [f"Device: {results[0].device}" if results else "", "", head, "|" + "---|" * 19]
    refs = {(r.backbone, r.size, r.batch): r for r in results if r.role == "reference"}
    for r in results:
        ref = refs.get((r.backbone, r.size, r.batch))
        speed = f"{ref.median_ms / r.median_ms:.2f}x" if ref and not r.error and not ref.error else "-"
        peak = "-" if r.peak_memory_mb is None else f"{r.peak_memory_mb:.0f}"
        first = "-" if r.first_call_s is None else f"{r.first_call_s:.1f}"
        paper = f"{r.paper_params_m} / {r.paper_fps}" if r.paper_params_m and not _is_cpu(r) else "-"
        kern = _kernels_cell(r)
        be = ",".join(f"{k.replace('corr_lookup_fused', 'lookup')}={v}" for k, v in sorted(r.backends.items())) or "auto"
        if r.error:
            lines.append(f"| {r.profile} | {r.role} | {r.backbone} | {r.size[0]}x{r.size[1]} | {r.batch} | {r.iters} | "
                         f"{r.precision} | {r.cuda_graph} | {be} | {kern} | - | - | - | - | - | - | - | ERROR {r.error} | - |")
            continue
        lines.append(f"| {r.profile} | {r.role} | {r.backbone} | {r.size[0]}x{r.size[1]} | {r.batch} | {r.iters} | "
                     f"{r.precision} | {r.cuda_graph} | {be} | {kern} | {r.params_m:.2f} | {r.median_ms:.2f} | {r.p90_ms:.2f} | "
                     f"{r.p99_ms:.2f} | {r.fps:.1f} | {peak} | {first} | {speed} | {paper} |")
    warning = noise_warning(results)
    if warning:
        lines += ["", warning]
    return "\n".join(lines) + "\n"


def plot(results: list[ProfileResult], path: Path) -> None:
    """FPS per profile (with its fp32 eager reference) and FPS against input size."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ok = [r for r in results if not r.error]
    by_backbone: dict[str, list[ProfileResult]] = {}
    for r in ok:
        if r.role in ("profile", "sweep") and r.batch == 1:
            by_backbone.setdefault(f"{r.backbone} {r.precision}{' graph' if r.cuda_graph else ''}", []).append(r)
    curves = {label: sorted({r.size: r for r in rs}.values(), key=lambda r: r.size[0] * r.size[1])
              for label, rs in by_backbone.items()}
    curves = {label: rs for label, rs in curves.items() if len(rs) > 1}
    # decision: the FPS-against-size panel only when some profile was run at two sizes or
    # more (one profile at one size left it empty beside the bars)
    fig, axes = plt.subplots(1, 2 if curves else 1, figsize=(13 if curves else 7, 4.5), squeeze=False)
    axes = axes[0]
    mains = [r for r in ok if r.role == "profile"]
    refs = {(r.backbone, r.size, r.batch): r for r in ok if r.role == "reference"}
    xs = range(len(mains))
    axes[0].bar([x - 0.2 for x in xs], [r.fps for r in mains], 0.4, label="profile")
    axes[0].bar([x + 0.2 for x in xs], [refs[(r.backbone, r.size, r.batch)].fps if (r.backbone, r.size, r.batch) in refs
                                         else 0 for r in mains], 0.4, label="fp32 eager reference")
    axes[0].set_xticks(list(xs), [r.profile for r in mains], rotation=20, fontsize=7)
    axes[0].set_ylabel("FPS (images / s)")
    axes[0].set_title("FPS per profile")
    axes[0].legend(fontsize=8)
    if curves:
        for label, rs in curves.items():
            axes[1].plot([r.size[0] * r.size[1] / 1e6 for r in rs], [r.fps for r in rs], "o-", label=label)
        axes[1].set_xlabel("input megapixels")
        axes[1].set_ylabel("FPS")
        axes[1].set_title("FPS against input size")
        axes[1].legend(fontsize=8)
    fig.suptitle(f"twins_rt deployment profiles on {results[0].device if results else '?'}")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_report(results: list[ProfileResult], out_dir: Path, *, stem: str = "profiles",
                 with_plot: bool = True) -> list[Path]:
    """``<stem>.json``, ``<stem>.md`` and (``with_plot``) ``<stem>.png``; each file is written
    to a temporary name and renamed, so a reader never sees half a report."""
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = [out_dir / f"{stem}.json", out_dir / f"{stem}.md", out_dir / f"{stem}.png"]
    write_text_atomic(paths[0], json.dumps([dataclasses.asdict(r) for r in results], indent=1))
    write_text_atomic(paths[1], to_markdown(results))
    if with_plot:
        write_atomic(paths[2], lambda tmp: plot(results, tmp))
    return paths
