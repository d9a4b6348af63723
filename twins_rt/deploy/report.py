"""Profile deployment profiles on this device: latency, FPS, peak memory; JSON, markdown, PNG.

Every profile is measured next to the fp32 eager reference model of the same backbone,
input size and batch (``precision="fp32"``, no CUDA graph, no compile, automatic
backends, volume or fused lookup as the model picks), in the same process, so speed-ups
compare numbers from the same run on the same device.

The torch-only compiled twin (decision D-41): with ``twin`` on, each profile is also timed as
:func:`twin_of` makes it (every op on ``torch``, compiled, CUDA-graphed on CUDA, same precision,
size, batch and lookup), with the same random weights and inputs, so the report gives both
latencies, their ratio (:data:`TWIN_TARGET` is the bar to clear) and the largest difference of
each output; with ``breakdown_calls`` it also says where each one's time goes
(:mod:`twins_rt.deploy.breakdown`).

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
from twins_rt._names import TWIN_MODES
from twins_rt.deploy.engine import InferenceEngine, map_tensors, reset_compiled
from twins_rt.deploy.profile import DeployProfile
from twins_rt.deploy.timing import measure_latency, read_footprint_mb, read_peak_mb, release_spare, reset_peak


@dataclass
class ProfileResult:
    profile: str
    role: str  # "profile" | "reference" | "twin" | "sweep"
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
    #: the footprint, MB (None on the CPU): CUDA memory torch holds after the timed runs, once
    #: the first call's spare cache went back to the driver: weights, inputs, the CUDA graph's
    #: private pool (allocated at capture, it stays reserved: replays allocate nothing) and the
    #: runs' buffers. Decision D-40: not the allocator's peak over the first call, which depends
    #: on what ran before in the process (cuDNN's search and inductor's autotuning are done once
    #: per shape): 19.2 GB for the first compiled Tiny row of an H200 run, 0.64 GB for its twin after it
    peak_memory_mb: float | None
    runs: int
    paper_params_m: float | None = None
    paper_fps: float | None = None  # the paper's FPS at 640x320 on one RTX 4090 (its anchor)
    #: the first call, synchronised, in seconds: what a deployment pays once per shape before
    #: the timed runs (torch.compile's trace and compile, cuDNN's search, the CUDA-graph capture).
    #: Not a cold compile when inductor's cache already holds parts of it (an earlier row or run
    #: of the same process or TORCHINDUCTOR_CACHE_DIR); benchmarks/compile_time.py times cold ones
    first_call_s: float | None = None
    #: peak CUDA memory allocated through torch during the first call, MB (None on the CPU)
    first_call_peak_mb: float | None = None
    error: str = ""
    #: the profile's ``[kernels]`` switches (empty: the process's own values)
    kernels: dict = dataclasses.field(default_factory=dict)
    #: p10 latency, ms (with p90: the spread of the runs)
    p10_ms: float = float("nan")
    #: a "twin" row: the profile it is the torch-only compiled twin of
    twin_of: str = ""
    #: a "sweep" row: the profile it runs at another batch size or input size
    sweep_of: str = ""
    #: a "twin" row: the largest |profile - twin| of each output on the same weights and inputs
    #: (:func:`compare_outputs`; integer outputs: the fraction of elements that differ)
    max_abs_diff: dict = dataclasses.field(default_factory=dict)
    #: where the time goes (:meth:`twins_rt.deploy.breakdown.Breakdown.to_dict`), when asked for
    breakdown: dict | None = None
    #: with a compile cache: whether the first call found this row's artefacts there (a warm
    #: first call) or compiled them (and saved them); None without one
    compile_cache_loaded: bool | None = None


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


#: the bar a profile's kernels must clear against its torch-only compiled twin (twin / profile)
TWIN_TARGET = 1.2

# The breakdown's kernels: profile.json keeps the largest 40 (the Triton kernels past the first
# dozen are where a profile and its twin differ), profile-breakdown.md shows 12
BREAKDOWN_ROWS_KEPT = 40
BREAKDOWN_ROWS_SHOWN = 12


def twin_of(profile: DeployProfile, *, device_type: str, compiled: bool = True) -> DeployProfile:
    """The profile's torch-only twin: every op on ``torch``, ``torch.compile`` (``compiled``) and
    a CUDA graph on CUDA; precision, size, batch, iterations, lookup, memory format, cuDNN
    search and the compile's scope (the whole forward, or ``compile_regions``) as the profile
    has them; no ``[kernels]``, no freezing.

    Decision: the twin compiles what the profile compiles. A user who skips the runtime can
    compile regions as well as the whole forward, and the twin's whole-forward compile (all
    iterations unrolled with the torch lookup, pyramid and pairwise layer in the graph) ran past
    600 s on an H100, so a regions profile gets a regions twin whose compile finishes."""
    from twins_rt.ops import OPS

    return profile.replace(name=f"{profile.name}@torch-{'compiled' if compiled else 'eager'}",
                           backends={op: "torch" for op in OPS}, compile=compiled,
                           compile_regions=compiled and profile.compile_regions,
                           compile_freezing=False, cuda_graph=device_type == "cuda", kernels={}, device=device_type)


def compare_outputs(a: dict, b: dict) -> dict[str, float]:
    """The largest difference of each output of two forwards of one model: ``max |a - b|`` for
    floating tensors (positions non-finite in both count as equal; one side alone non-finite
    gives ``inf``), the fraction of elements that differ for integer ones. Keys are the
    outputs' top-level names (the maximum over a list's entries), plus ``<name>[final]`` for
    a list (the geometry's last iteration)."""
    out: dict[str, float] = {}
    for key in a.keys() & b.keys():
        pairs = list(zip(_tensors(a[key]), _tensors(b[key])))
        if not pairs:
            continue
        diffs = [_difference(x, y, f"{key}") for x, y in pairs]
        out[key] = max(diffs)
        if isinstance(a[key], (list, tuple)) and len(pairs) > 1:
            out[f"{key}[final]"] = diffs[-1]
    return dict(sorted(out.items()))


def _tensors(v) -> list[torch.Tensor]:
    if isinstance(v, torch.Tensor):
        return [v]
    if isinstance(v, (list, tuple)):
        return [t for x in v for t in _tensors(x)]
    if isinstance(v, dict):
        return [t for x in v.values() for t in _tensors(x)]
    return []


def _difference(x: torch.Tensor, y: torch.Tensor, name: str) -> float:
    if x.shape != y.shape:
        raise ValueError(f"output {name!r}: shapes differ, {tuple(x.shape)} and {tuple(y.shape)}")
    if x.numel() == 0:
        return 0.0
    if not (x.is_floating_point() or y.is_floating_point()):
        return float((x != y).double().mean())
    x, y = x.double(), y.double()
    both = ~torch.isfinite(x) & ~torch.isfinite(y) & ((x == y) | (x.isnan() & y.isnan()))
    d = (x - y).abs().masked_fill(both, 0.0)
    return float(torch.where(d.isnan(), float("inf"), d).max())


def device_name(device: torch.device) -> str:
    if device.type == "cuda":
        return torch.cuda.get_device_name(device)
    return f"cpu ({platform.processor() or platform.machine()}, {torch.get_num_threads()} threads)"


def measure_profile(profile: DeployProfile, *, role: str = "profile", device: str | None = None, warmup: int = 5,
                    runs: int = 30, max_seconds: float = 60.0, model_overrides: dict | None = None,
                    breakdown_calls: int = 0, outputs: list | None = None, seed: int = 0,
                    compile_cache: Path | None = None) -> ProfileResult:
    """Build the profile's engine and time it on random images (random weights: latency does
    not depend on them). The weights are drawn from ``seed`` (the process's RNG is left as it
    was), so two profiles of one architecture get the same ones; ``outputs``, a list, receives
    the first call's outputs on the CPU; ``breakdown_calls`` > 0 adds where the time goes;
    ``compile_cache``, a folder, is given to a compiled profile's engine
    (:mod:`twins_rt.deploy.compile_cache`)."""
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
    cache = compile_cache if profile.compile else None  # an eager row has nothing to cache
    try:
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            engine = InferenceEngine(profile, device=dev, model_overrides=model_overrides, compile_cache=cache)
        params = sum(p.numel() for p in engine.model.parameters()) / 1e6
        t, s = engine.example_inputs()
        reset_peak(dev)
        t0 = time.perf_counter()
        first_out = engine(t, s)
        if dev.type == "cuda":
            torch.cuda.synchronize(dev)
        first = time.perf_counter() - t0
        first_peak = read_peak_mb(dev)  # compile, cuDNN's search and the CUDA-graph capture
        if outputs is not None:
            outputs.append(map_tensors(lambda t: t.detach().to("cpu", copy=True), first_out))
        del first_out
        release_spare(dev)  # decision D-40: what the first call only needed goes back
        lat = measure_latency(lambda: engine(t, s), device=dev, warmup=warmup, runs=runs, max_seconds=max_seconds)
        peak = read_footprint_mb(dev)
        split = None
        if breakdown_calls > 0:
            from twins_rt.deploy.breakdown import profile_calls

            split = profile_calls(lambda: engine.forward_uncaptured(t, s), device=dev, calls=breakdown_calls,
                                  top=BREAKDOWN_ROWS_KEPT).to_dict()
        result = ProfileResult(**common, params_m=params, median_ms=lat.median_ms, p90_ms=lat.p90_ms,
                               p99_ms=lat.p99_ms, fps=lat.fps(profile.batch), peak_memory_mb=peak, runs=lat.runs,
                               first_call_s=first, first_call_peak_mb=first_peak, p10_ms=lat.p10_ms, breakdown=split,
                               compile_cache_loaded=engine.cache_restored if cache is not None else None)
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
                        model_overrides: dict | None = None, twin: str = "off", breakdown_calls: int = 0,
                        compile_cache: Path | None = None,
                        on_result: Callable[[list[ProfileResult]], None] | None = None) -> list[ProfileResult]:
    """Measure each profile (plus its fp32 eager reference, its torch-only twin, batch and
    size sweeps).

    ``twin``: ``"compiled"`` (the bar, decision D-41), ``"eager"`` (torch backends without
    compile: quick, for the CPU) or ``"off"``; a profile that is its own twin gets none.
    ``breakdown_calls`` > 0: each profile and twin row says where its time goes.
    ``on_result(results so far)`` runs after each measurement: ``twins-rt profile`` writes its
    report there, so a run stopped part-way (a time limit, a machine taken back) keeps the
    rows it finished (a compiled profile takes minutes per shape)."""
    from tqdm import tqdm

    if twin not in TWIN_MODES:
        raise ValueError(f"twin must be one of {', '.join(TWIN_MODES)}, got {twin!r}")
    jobs: list[tuple[DeployProfile, str, str]] = []  # (profile, role, the profile it varies)
    for p in profiles:
        variants = [(p, "profile")]
        variants += [(p.replace(name=f"{p.name}@b{b}", batch=b), "sweep") for b in batches if b != p.batch]
        variants += [(p.replace(name=f"{p.name}@{w}x{h}", size=(w, h)), "sweep") for w, h in sizes if (w, h) != p.size]
        for v, role in variants:
            jobs.append((v, role, p.name))
            if twin != "off":
                t = twin_of(v, device_type=torch.device(device or v.device).type, compiled=twin == "compiled")
                if t.replace(name=v.name) != v:
                    jobs.append((t, "twin", p.name))
            if role == "profile" and reference:
                jobs.append((reference_of(p), "reference", p.name))
    results: list[ProfileResult] = []
    last: dict | None = None  # the first outputs of the row a twin follows
    timed = ("profile", "sweep", "twin")
    for prof, role, of in tqdm(jobs, desc="profile", unit="run", disable=not progress):
        keep = [] if twin != "off" and role in timed else None
        row = measure_profile(prof, role=role, device=device, warmup=warmup, runs=runs, max_seconds=max_seconds,
                              model_overrides=model_overrides, outputs=keep, compile_cache=compile_cache,
                              breakdown_calls=breakdown_calls if role in timed else 0)
        if role == "sweep":
            row = dataclasses.replace(row, sweep_of=of)
        if role == "twin":
            diff = compare_outputs(last, keep[0]) if last is not None and keep else {}
            row = dataclasses.replace(row, twin_of=results[-1].profile, max_abs_diff=diff)
        elif role in timed:
            last = keep[0] if keep else None
        results.append(row)
        if on_result is not None:
            on_result(list(results))
    return results


def _is_cpu(row: ProfileResult) -> bool:
    return row.device.startswith("cpu")


def _kernels_cell(row: ProfileResult) -> str:
    return ",".join(f"{k}={_cell_value(v)}" for k, v in sorted(row.kernels.items())) or "-"


def _backends_cell(backends: dict) -> str:
    from twins_rt.ops import OPS

    if len(set(backends.values())) == 1 and set(backends) >= set(OPS):
        return f"all={next(iter(backends.values()))}"
    return ",".join(f"{k.replace('corr_lookup_fused', 'lookup')}={v}" for k, v in sorted(backends.items())) or "auto"


def _cell_value(v) -> str:
    return str(v).lower() if isinstance(v, bool) else str(v)


def to_markdown(results: list[ProfileResult]) -> str:
    """The report table. CPU rows leave the paper's (RTX 4090) FPS out; see the module docstring."""
    head = ("| profile | role | backbone | size | batch | iters | precision | graph | backends | kernels | params M | "
            "median ms | p90 ms | p99 ms | FPS | memory MB | first call s (peak MB) | speed-up vs fp32 eager | "
            "paper params M / FPS (RTX 4090, GPU rows only) |")
    lines = [f"Device: {results[0].device}" if results else "", "", head, "|" + "---|" * 19]
    refs = {(r.backbone, r.size, r.batch): r for r in results if r.role == "reference"}
    for r in results:
        ref = refs.get((r.backbone, r.size, r.batch))
        speed = f"{ref.median_ms / r.median_ms:.2f}x" if ref and not r.error and not ref.error else "-"
        peak = "-" if r.peak_memory_mb is None else f"{r.peak_memory_mb:.0f}"
        first = "-" if r.first_call_s is None else f"{r.first_call_s:.1f}"
        if r.first_call_peak_mb is not None:
            first += f" ({r.first_call_peak_mb:.0f})"
        if r.compile_cache_loaded is not None:
            first += " (cache hit)" if r.compile_cache_loaded else " (cold, cached)"
        paper = f"{r.paper_params_m} / {r.paper_fps}" if r.paper_params_m and not _is_cpu(r) else "-"
        kern = _kernels_cell(r)
        be = _backends_cell(r.backends)
        if r.error:
            lines.append(f"| {r.profile} | {r.role} | {r.backbone} | {r.size[0]}x{r.size[1]} | {r.batch} | {r.iters} | "
                         f"{r.precision} | {r.cuda_graph} | {be} | {kern} | - | - | - | - | - | - | - | ERROR {r.error} | - |")
            continue
        lines.append(f"| {r.profile} | {r.role} | {r.backbone} | {r.size[0]}x{r.size[1]} | {r.batch} | {r.iters} | "
                     f"{r.precision} | {r.cuda_graph} | {be} | {kern} | {r.params_m:.2f} | {r.median_ms:.2f} | {r.p90_ms:.2f} | "
                     f"{r.p99_ms:.2f} | {r.fps:.1f} | {peak} | {first} | {speed} | {paper} |")
    for extra in (twin_table(results), throughput_table(results)):
        if extra:
            lines += ["", extra.rstrip("\n")]
    warning = noise_warning(results)
    if warning:
        lines += ["", warning]
    return "\n".join(lines) + "\n"


def _format_diff(diff: dict) -> str:
    return ", ".join(f"{k} {v:.2g}" for k, v in diff.items()) or "-"


def twin_table(results: list[ProfileResult]) -> str:
    """Each profile (and sweep) row against its torch-only twin: both medians, the ratio
    (twin / profile: above 1 the profile is faster; :data:`TWIN_TARGET` is the bar) and the
    outputs' largest differences. ``""`` when no row has a twin."""
    by_name = {r.profile: r for r in results if r.role != "twin"}
    pairs = [(by_name[t.twin_of], t) for t in results if t.role == "twin" and t.twin_of in by_name]
    if not pairs:
        return ""
    lines = [f"Against the torch-only twin (every op on torch, same precision; target: the profile "
             f"{TWIN_TARGET}x faster or more):", "",
             "| profile | batch | twin | profile ms | twin ms | twin / profile | target | outputs' max diff |",
             "|---|---|---|---|---|---|---|---|"]
    for p, t in pairs:
        if p.error or t.error:
            lines.append(f"| {p.profile} | {p.batch} | {t.profile} | - | - | - | - | "
                         f"ERROR {(p.error or t.error)[:120]} |")
            continue
        ratio = t.median_ms / p.median_ms
        met = "met" if ratio >= TWIN_TARGET else "missed"
        lines.append(f"| {p.profile} | {p.batch} | {t.profile} | {p.median_ms:.2f} | {t.median_ms:.2f} | "
                     f"{ratio:.2f}x | {met} | {_format_diff(t.max_abs_diff)} |")
    return "\n".join(lines) + "\n"


def breakdown_markdown(results: list[ProfileResult]) -> str:
    """Where each row's time goes (rows with a breakdown): a family table of each profile
    beside its twin, then each one's largest kernels / operators. ``""`` when none has one."""
    from twins_rt.deploy.breakdown import side_by_side, top_table

    rows = [r for r in results if r.breakdown]
    if not rows:
        return ""
    groups: list[list[ProfileResult]] = []
    for r in rows:  # a twin row follows the row it is the twin of
        if r.role == "twin" and groups and groups[-1][0].profile == r.twin_of:
            groups[-1].append(r)
        else:
            groups.append([r])
    out = [f"# Where the time goes ({rows[0].device})", "",
           "Per forward, with the CUDA graph off (the same kernels; decision D-44).", ""]
    for group in groups:
        first = group[0].breakdown
        out += [f"## {' vs '.join(r.profile for r in group)}", "", f"{first['what']}, {first['calls']} forwards.", "",
                side_by_side({r.profile: r.breakdown for r in group})]
        for r in group:
            out += [f"### {r.profile}: largest", "", top_table(r.breakdown, rows=BREAKDOWN_ROWS_SHOWN)]
    return "\n".join(out)


def _size_curves(ok: list[ProfileResult]) -> dict[str, list[ProfileResult]]:
    """batch-1 rows of one setup at two sizes or more, by setup, smallest first."""
    by_setup: dict[str, list[ProfileResult]] = {}
    for r in ok:
        if r.role in ("profile", "sweep") and r.batch == 1:
            by_setup.setdefault(f"{r.backbone} {r.precision}{' graph' if r.cuda_graph else ''}", []).append(r)
    curves = {label: sorted({r.size: r for r in rs}.values(), key=lambda r: r.size[0] * r.size[1])
              for label, rs in by_setup.items()}
    return {label: rs for label, rs in curves.items() if len(rs) > 1}


def _batch_curves(ok: list[ProfileResult]) -> dict[str, list[ProfileResult]]:
    """rows of one profile (or its twin) at one size and two batch sizes or more, by profile."""
    root = {r.profile: r.sweep_of or r.profile for r in ok if r.role in ("profile", "sweep")}
    by_profile: dict[tuple[str, tuple[int, int]], list[ProfileResult]] = {}
    for r in ok:
        if r.role in ("profile", "sweep"):
            by_profile.setdefault((root[r.profile], r.size), []).append(r)
        elif r.role == "twin" and r.twin_of in root:  # the twin's own suffix on its profile's root
            by_profile.setdefault((root[r.twin_of] + r.profile[len(r.twin_of):], r.size), []).append(r)
    curves = {f"{base} {w}x{h}": sorted({r.batch: r for r in rs}.values(), key=lambda r: r.batch)
              for (base, (w, h)), rs in by_profile.items()}
    return {label: rs for label, rs in curves.items() if len(rs) > 1}


def _paper_rows(ok: list[ProfileResult]) -> list[ProfileResult]:
    """GPU profile rows at 640x320, batch 1, one per backbone with a paper FPS (its Table VII)."""
    rows = {r.backbone: r for r in ok if r.role == "profile" and r.paper_fps and not _is_cpu(r)
            and r.size == (640, 320) and r.batch == 1}
    return list(rows.values()) if len(rows) > 1 else []


def plot(results: list[ProfileResult], path: Path) -> None:
    """FPS per profile (beside its fp32 eager reference and torch-only twin), and the panels the
    rows allow: FPS against input size, images per second against batch size, FPS per backbone
    against the paper's (GPU rows at 640x320).

    Decision: a panel only when its rows exist (some profile at two sizes or batch sizes, two
    backbones or more with the paper's FPS): an empty panel beside the bars said nothing."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ok = [r for r in results if not r.error]
    sizes, batches, paper = _size_curves(ok), _batch_curves(ok), _paper_rows(ok)
    panels = 1 + bool(sizes) + bool(batches) + bool(paper)
    fig, axes = plt.subplots(1, panels, figsize=(6.5 * panels, 4.5), squeeze=False)
    axes = list(axes[0])
    ax = axes.pop(0)
    mains = [r for r in ok if r.role == "profile"]
    refs = {(r.backbone, r.size, r.batch): r for r in ok if r.role == "reference"}
    twins = {r.twin_of: r for r in ok if r.role == "twin"}
    xs = range(len(mains))
    bars = [("profile", [r.fps for r in mains]),
            ("fp32 eager reference", [refs[(r.backbone, r.size, r.batch)].fps if (r.backbone, r.size, r.batch) in refs
                                      else 0 for r in mains])]
    if any(r.profile in twins for r in mains):
        bars.append(("torch-only twin", [twins[r.profile].fps if r.profile in twins else 0 for r in mains]))
    width = 0.8 / len(bars)
    for i, (label, fps) in enumerate(bars):
        ax.bar([x + (i - (len(bars) - 1) / 2) * width for x in xs], fps, width, label=label)
    ax.set_xticks(list(xs), [r.profile for r in mains], rotation=20, fontsize=7)
    ax.set_ylabel("FPS (images / s)")
    ax.set_title("FPS per profile")
    ax.legend(fontsize=8)
    if sizes:
        _curves(axes.pop(0), sizes, x=lambda r: r.size[0] * r.size[1] / 1e6, xlabel="input megapixels",
                ylabel="FPS", title="FPS against input size")
    if batches:
        ax = axes.pop(0)
        _curves(ax, batches, x=lambda r: r.batch, xlabel="batch size", ylabel="images / s",
                title="throughput against batch size")
        ax.set_xscale("log", base=2)
        ticks = sorted({r.batch for rs in batches.values() for r in rs})
        ax.set_xticks(ticks, [str(t) for t in ticks])
        ax.minorticks_off()
    if paper:
        ax = axes.pop(0)
        xs = range(len(paper))
        ax.bar([x - 0.2 for x in xs], [r.fps for r in paper], 0.4, label=f"this run ({paper[0].precision})")
        ax.bar([x + 0.2 for x in xs], [r.paper_fps for r in paper], 0.4, label="paper, Table VII (RTX 4090)")
        ax.set_xticks(list(xs), [r.backbone for r in paper])
        ax.set_ylabel("FPS at 640x320")
        ax.set_title("FPS per backbone against the paper")
        ax.legend(fontsize=8)
    fig.suptitle(f"twins_rt deployment profiles on {results[0].device if results else '?'}")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _curves(ax, curves: dict[str, list[ProfileResult]], *, x: Callable[[ProfileResult], float], xlabel: str,
            ylabel: str, title: str) -> None:
    """One line per setup: its rows' FPS against ``x``."""
    for label, rs in curves.items():
        ax.plot([x(r) for r in rs], [r.fps for r in rs], "o-", label=label)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.legend(fontsize=7)


def throughput_table(results: list[ProfileResult]) -> str:
    """Images per second, latency per batch and peak memory of each profile (and twin) at every
    batch size it ran at; ``""`` when none ran at two batch sizes."""
    curves = _batch_curves([r for r in results if not r.error])
    if not curves:
        return ""
    lines = ["Throughput against batch size:", "", "| profile | batch | ms per batch | images / s | memory MB |",
             "|---|---|---|---|---|"]
    for label, rs in curves.items():
        for r in rs:
            peak = "-" if r.peak_memory_mb is None else f"{r.peak_memory_mb:.0f}"
            lines.append(f"| {label} | {r.batch} | {r.median_ms:.2f} | {r.fps:.1f} | {peak} |")
    return "\n".join(lines) + "\n"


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
    split = breakdown_markdown(results)
    if split:
        paths.append(out_dir / f"{stem}-breakdown.md")
        write_text_atomic(paths[-1], split)
    return paths
