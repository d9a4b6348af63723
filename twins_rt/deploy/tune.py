"""``twins-rt tune``: search a profile's knobs on this device, keep only accurate settings.

Coordinate search. The starting point is the given profile; every knob (precision, CUDA
graph, fused lookup, per-op backends, channels-last, the run-time kernel switches of the
profile's ``[kernels]`` table, optionally torch.compile) is tried in
turn at each of its values with the others held at the best setting so far. A trial is
**accepted** only if its outputs stay within :class:`Tolerance` of the fp32 eager
reference model (same weights, same inputs), and it **wins** if it is also faster
(median latency) by more than ``min_gain``. Two passes over the knobs; every trial is
reported, accepted or not, with its latency and its errors.

Where the spec is silent: the output comparison uses the final iteration's geometry
(mean and max absolute difference in pixels), the semantic map agreement (share of equal
pixels of ``model.postprocess``) for semantic models and the sign agreement of the mask
logits for instance models. Weights are random unless ``weights`` is given: tune on the
trained checkpoint you deploy, since tolerances of random networks are not meaningful for
accuracy, only for numerical drift.

Slow and loaded machines (decisions):

- **Knob space fits the device.** Before the search, half precision on the CPU is timed on
  one small convolution against fp32 (:func:`probe_precision`); a precision more than
  ``max_half_slowdown`` times slower is not tried, and the report says why (a bf16
  convolution ran 165x slower than fp32 on a 2-core CPU without bf16 units, and one bf16
  forward of ``cpu-tiny`` did not return in 300 s). Backends of ops the current lookup does
  not call (the volume ops with ``fused_lookup = true``, the fused lookup without) are not
  tried either: they cannot change the timing.
- **A time limit per trial** (``trial_limit_s``). In-process (the default: a fresh process
  per trial costs its own import, model build and first-call kernel set-up, about 20 s a
  trial on a 2-core machine) a trial first runs the candidate on a small input
  (:func:`_small_profile`) and extrapolates its full-size time from the fp32 reference's
  ratio; a prediction over the limit stops the trial before its first full forward. The
  full-size first forward is checked against the limit, and the timed runs stop at it.
  What in-process cannot do is stop one forward that never returns: ``isolate=True`` runs
  each trial in a spawned process killed at the limit
  (:func:`twins_rt.deploy.timing.call_with_deadline`). Either way the trial is reported
  "over the limit".
- **A time budget for the whole search** (``budget_s``): trials not started in it are
  reported as not tried, so ``tune`` ends with a report.
- **Decisions outside the noise.** Each trial repeats rounds of timed runs until its
  spread (p90 - p10) is within ``target_spread`` of the median or ``max_rounds`` ran
  (:func:`twins_rt.deploy.timing.measure_stable`), and a candidate wins only if its median
  beats the incumbent's by more than the larger of both spreads and ``min_gain`` of the
  incumbent (:func:`beats`).
- **Progress**: one line per trial as it starts and as it ends (stderr).
"""

from __future__ import annotations

import dataclasses
import json
import math
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import torch

from twins_rt import kernel_config
from twins_rt.deploy.engine import InferenceEngine, build_model, load_weights, reset_compiled
from twins_rt.deploy.profile import NEEDS_COMPILE, DeployProfile
from twins_rt.deploy.report import reference_of
from twins_rt._files import safe_name, write_text_atomic
from twins_rt._limits import MIN_ITERS
from twins_rt.deploy.timing import DeadlineExceeded, Latency, call_with_deadline, measure_stable
from twins_rt.ops import _spec


@dataclass(frozen=True)
class Tolerance:
    """How far a tuned setting's outputs may drift from the fp32 eager reference."""

    geometry_mean_px: float = 0.1
    geometry_max_px: float = 2.0
    segmentation_agreement: float = 0.99


@dataclass
class Trial:
    knob: str
    value: object
    settings: dict
    median_ms: float = float("nan")
    p10_ms: float = float("nan")
    p90_ms: float = float("nan")
    runs: int = 0
    geometry_mean_px: float = float("nan")
    geometry_max_px: float = float("nan")
    segmentation_agreement: float = float("nan")
    accepted: bool = False
    chosen: bool = False
    #: stopped at the trial time limit (or predicted over it from the small-input probe)
    over_limit: bool = False
    #: wall time the trial took, first call and timed runs, seconds
    seconds: float = float("nan")
    error: str = ""

    @property
    def spread_ms(self) -> float:
        return self.p90_ms - self.p10_ms


def beats(candidate: Trial, incumbent: Trial, *, min_gain: float) -> bool:
    """Whether ``candidate`` is faster than ``incumbent`` by more than the noise: its median
    below the incumbent's by more than ``max(both p90 - p10 spreads, min_gain * incumbent
    median)``. A difference inside either trial's spread decides nothing."""
    if not (math.isfinite(candidate.median_ms) and math.isfinite(incumbent.median_ms)):
        return math.isfinite(candidate.median_ms)
    margin = max(candidate.spread_ms, incumbent.spread_ms, min_gain * incumbent.median_ms)
    return candidate.median_ms < incumbent.median_ms - margin


def probe_precision(device: torch.device, precision: str, *, repeats: int = 3) -> float:
    """How many times slower one small convolution (1x32x64x128, 3x3, 32 channels) runs in
    ``precision`` (under autocast, as the engine runs it) than in fp32 on ``device``: the
    best of ``repeats`` calls each, after one warm-up. A few seconds at worst."""
    dtype = {"bf16": torch.bfloat16, "fp16": torch.float16}[precision]
    g = torch.Generator().manual_seed(0)
    x = torch.rand((1, 32, 64, 128), generator=g).to(device)
    w = torch.rand((32, 32, 3, 3), generator=g).to(device)

    def best(half: bool) -> float:
        times = []
        for _ in range(repeats + 1):
            with torch.inference_mode(), torch.autocast(device.type, dtype=dtype, enabled=half):
                t0 = time.perf_counter()
                torch.nn.functional.conv2d(x, w, padding=1)
                if device.type == "cuda":
                    torch.cuda.synchronize(device)
                times.append(time.perf_counter() - t0)
        return min(times[1:])

    return best(True) / best(False)


@dataclass
class TuneResult:
    base: DeployProfile
    tuned: DeployProfile
    reference_ms: float
    tuned_ms: float
    tolerance: Tolerance
    trials: list[Trial] = field(default_factory=list)
    reference_p10_ms: float = float("nan")
    reference_p90_ms: float = float("nan")
    #: the whole search, wall clock, seconds
    seconds: float = float("nan")

    @property
    def speedup(self) -> float:
        return self.reference_ms / self.tuned_ms


# The ops the model calls, in the order tune searches their backend knob: a view of the
# registered specs' ``tune_rank``.
OPS_IN_MODEL = _spec.name_view(lambda specs: [s.name for s in sorted((s for s in specs if s.tune_rank is not None),
                                                                     key=lambda s: s.tune_rank)])

#: ``[kernels]`` switches tune tries, with their values: they act at run time, and only on
#: the Warp kernels (searched where the Warp backend is available)
KERNEL_KNOBS: dict[str, list] = {"kernels.recorded_launches": [True, False],
                                 # every named kernel switch with its names (auto is one of the others)
                                 **{f"kernels.{name}": [c for c in s.choices if c != "auto"]
                                    for name, s in kernel_config.SWITCHES.items() if s.choices}}

#: ``[kernels]`` switches tune does not try, and why (each is reported as a trial with this error)
SKIPPED_KNOBS: dict[str, str] = {
    f"kernels.{name}": (f"fixed once Warp loads its kernel modules, and tune runs every trial in one process; "
                        f"time it as its own profile ([kernels] {name} = ...) in a new process, with a kernel "
                        f"bundle built for it ({how})")
    for name, how in (("tile_block_dim", "TWINS_RT_TILE_BLOCK_DIM=256 twins-rt build-kernels"),
                      ("warp_mathdx", "twins-rt build-kernels --mathdx"))}


def _unused_op_knobs(profile: DeployProfile) -> dict[str, str]:
    """Backend knobs of ops ``profile``'s lookup does not call, with why (trying them would
    time the same forward again)."""
    unused = ("corr_volume", "corr_lookup") if profile.fused_lookup else ("corr_lookup_fused",)
    why = f"not called with fused_lookup = {str(profile.fused_lookup).lower()}"
    return {f"backends.{op}": why for op in unused}


def _available_backends(device: torch.device) -> list[str]:
    from twins_rt import ops

    return [n for n, b in ops.BACKENDS.items() if b.unavailable_reason() is None and device.type in b.dtypes]


def skipped_knobs(device: torch.device) -> dict[str, str]:
    """The :data:`SKIPPED_KNOBS` that would matter on ``device`` (the Warp ones where Warp runs)."""
    return dict(SKIPPED_KNOBS) if "warp" in _available_backends(device) else {}


def knob_space(profile: DeployProfile, *, device: torch.device, try_compile: bool) -> list[tuple[str, list]]:
    """The knobs and values worth trying on ``device`` (an op's backend knob: the backends
    available here that implement it)."""
    from twins_rt import ops

    cuda = device.type == "cuda"
    space: list[tuple[str, list]] = [("precision", ["fp32", "bf16", "fp16"] if cuda else ["fp32", "bf16"])]
    if cuda:
        space += [("cuda_graph", [False, True]), ("cudnn_benchmark", [True, False])]
    space.append(("fused_lookup", [True, False] if profile.geometry == "stereo" else [True]))
    available = _available_backends(device)
    for op in OPS_IN_MODEL:
        space.append((f"backends.{op}", ["auto"] + [b for b in available if ops.BACKENDS[b].implements(op)]))
    space.append(("channels_last", [False, True]))
    if "warp" in available:
        space += list(KERNEL_KNOBS.items())
    if try_compile:
        space += [("compile", [False, True]), ("compile_regions", [False, True]), ("compile_freezing", [False, True])]
    return space


def _apply(profile: DeployProfile, knob: str, value) -> DeployProfile:
    if knob.startswith("backends."):
        backends = dict(profile.backends)
        backends[knob.split(".", 1)[1]] = value
        return profile.replace(backends=backends)
    if knob.startswith("kernels."):
        return profile.replace(kernels={**profile.kernels, knob.split(".", 1)[1]: value})
    # compile_freezing / compile_regions need compile: turning one on turns compile on,
    # compile off turns both off
    if knob in NEEDS_COMPILE and value:
        return profile.replace(compile=True, **{knob: True})
    if knob == "compile" and not value:
        return profile.replace(compile=False, **dict.fromkeys(NEEDS_COMPILE, False))
    return profile.replace(**{knob: value})


def _current(profile: DeployProfile, knob: str) -> object:
    """The value ``knob`` has in ``profile`` (an unnamed ``[kernels]`` switch: the process's own)."""
    group, _, name = knob.partition(".")
    if group == "backends":
        return profile.backends.get(name, "auto")
    if group == "kernels":
        return profile.kernels.get(name, kernel_config.get(name))
    return getattr(profile, knob)


def best_so_far(base: DeployProfile, trials: list[Trial]) -> DeployProfile | None:
    """The profile the search has chosen so far (the last chosen trial's settings, named
    ``<base>-tuned`` like the final one); ``None`` before any trial was accepted."""
    chosen = [t for t in trials if t.chosen]
    if not chosen:
        return None
    return base.replace(**chosen[-1].settings, name=f"{base.name}-tuned")


def _settings(p: DeployProfile) -> dict:
    return {k: v for k, v in dataclasses.asdict(p).items() if k not in ("name",)}


def compare_outputs(out: dict, ref: dict, model) -> dict[str, float]:
    g, gr = out["geometry"][-1].float(), ref["geometry"][-1].float()
    diff = (g - gr).abs()
    result = {"geometry_mean_px": diff.mean().item(), "geometry_max_px": diff.max().item()}
    if "pred_masks" in out and model.config.parsing == "semantic":
        a = model.postprocess(out)["semantic"]
        b = model.postprocess(ref)["semantic"]
        result["segmentation_agreement"] = (a == b).float().mean().item()
    elif "pred_masks" in out:
        result["segmentation_agreement"] = ((out["pred_masks"] > 0) == (ref["pred_masks"] > 0)).float().mean().item()
    return result


@dataclass(frozen=True)
class TrialJob:
    """Everything one trial needs, picklable (``isolate`` sends it to a spawned process)."""

    profile: DeployProfile
    state: dict
    overrides: dict
    device: str
    inputs: tuple
    ref_out: dict
    tolerance: Tolerance
    warmup: int
    runs: int
    max_rounds: int
    target_spread: float
    limit_s: float
    #: (reference full-size ms, reference small-input ms, small profile) for the
    #: extrapolation probe; None skips it (compiled or graph-captured trials, isolated runs)
    extrapolate: tuple[float, float, DeployProfile] | None = None


class OverLimit(RuntimeError):
    """A trial passed (or was predicted to pass) its time limit."""


def _engine(job: TrialJob, profile: DeployProfile) -> InferenceEngine:
    model = build_model(profile, **job.overrides)
    model.load_state_dict(job.state)
    return InferenceEngine(profile, model=model, device=torch.device(job.device))


def _small_profile(profile: DeployProfile) -> DeployProfile:
    """``profile`` at a quarter of each side (multiples of 32, at least 64x32) and
    :data:`~twins_rt._limits.MIN_ITERS` iterations: the extrapolation probe's input."""
    w, h = (max(floor, side // 4 // 32 * 32) for side, floor in zip(profile.size, (64, 32)))
    return profile.replace(size=(w, h), iters=MIN_ITERS, batch=1)


def _small_inputs(profile: DeployProfile, device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(1)
    shape = (1, 3, profile.height, profile.width)
    return torch.rand(shape, generator=g).to(device), torch.rand(shape, generator=g).to(device)


def _timed_call(fn: Callable[[], object], device: torch.device) -> float:
    t0 = time.perf_counter()
    fn()
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    return time.perf_counter() - t0


def run_trial(job: TrialJob) -> dict:
    """One trial: the fields of :class:`Trial` it measured (raises :class:`OverLimit` past
    the limit). Module level, so that a spawned process can run it."""
    dev = torch.device(job.device)
    t_start = time.perf_counter()
    eng = _engine(job, job.profile)
    if job.extrapolate is not None:
        ref_ms, ref_small_ms, small = job.extrapolate
        eng_small = _engine(job, small)
        small_in = _small_inputs(small, dev)

        def predicted_s() -> float:  # the reference's full-size time, scaled by the small inputs' ratio
            small_ms = _timed_call(lambda: eng_small(*small_in), dev) * 1000
            return ref_ms / 1000 * small_ms / ref_small_ms

        predicted = predicted_s()
        if predicted > job.limit_s:  # the first call may hold one-time set-up (kernel builds): once more
            predicted = predicted_s()
        del eng_small
        if predicted > job.limit_s:
            raise OverLimit(f"over the limit: predicted {predicted:.0f} s a forward from a "
                            f"{small.width}x{small.height} probe (limit {job.limit_s:.0f} s)")
    t_forward = time.perf_counter()
    out = eng(*job.inputs, clone=True)
    forward_s = time.perf_counter() - t_forward
    first_s = time.perf_counter() - t_start
    if first_s > job.limit_s:
        raise OverLimit(f"over the limit: the first forward ended after {first_s:.0f} s (limit {job.limit_s:.0f} s)")
    fields = compare_outputs(out, job.ref_out, eng.model)
    left = job.limit_s - (time.perf_counter() - t_start)
    # the limit holds the timed runs too: warm-up calls only where they fit beside one timed run
    # (the first forward, an upper bound that holds the one-time set-up and any compile, already
    # warmed the engine), and at least one timed run (it may end past the limit by one forward)
    warmup = job.warmup if left > forward_s * (job.warmup + 1) else 0
    lat = measure_stable(lambda: eng(*job.inputs), device=dev, warmup=warmup, runs=job.runs,
                         max_rounds=job.max_rounds, target_spread=job.target_spread, max_seconds=max(left, 0.0), min_runs=1)
    seg = fields.get("segmentation_agreement", float("nan"))
    accepted = (fields["geometry_mean_px"] <= job.tolerance.geometry_mean_px
                and fields["geometry_max_px"] <= job.tolerance.geometry_max_px
                and (seg != seg or seg >= job.tolerance.segmentation_agreement))
    return {**fields, "median_ms": lat.median_ms, "p10_ms": lat.p10_ms, "p90_ms": lat.p90_ms, "runs": lat.runs,
            "accepted": accepted}


def _say(line: str, progress: bool) -> None:
    if progress:
        print(line, file=sys.stderr, flush=True)


def tune(profile: DeployProfile, *, device: str | None = None, weights: str | Path | None = None,
         tolerance: Tolerance = Tolerance(), try_compile: bool = False, passes: int = 2, min_gain: float = 0.02,
         warmup: int = 1, runs: int = 5, max_rounds: int = 3, target_spread: float = 0.1, seed: int = 0,
         progress: bool = True, model_overrides: dict | None = None, knobs: tuple[str, ...] | None = None,
         trial_limit_s: float = 60.0, budget_s: float | None = None, isolate: bool = False,
         max_half_slowdown: float = 1.5,
         on_trial: Callable[[list[Trial]], None] | None = None) -> TuneResult:
    """Search the knobs of ``profile``; returns the fastest accepted profile and every trial.

    ``on_trial(trials so far)`` runs after every trial (``twins-rt tune`` writes them to
    ``tune-<name>-trials.json``, so a search stopped part-way keeps the trials it ran).
    ``knobs`` restricts the search to those names (``precision``, ``cuda_graph``,
    ``fused_lookup``, ``channels_last``, ``cudnn_benchmark``, ``compile``, ``compile_regions``, ``compile_freezing``,
    ``backends`` or ``backends.<op>``, ``kernels`` or ``kernels.<switch>``); a knob of
    :data:`SKIPPED_KNOBS` in the search is reported as a trial that says why it was not tried.
    ``trial_limit_s``, ``budget_s``, ``isolate``, ``max_half_slowdown``, ``max_rounds`` and
    ``target_spread``: see the module docstring.
    """
    t_begin = time.perf_counter()
    if trial_limit_s <= 0:
        raise ValueError(f"trial_limit_s must be > 0, got {trial_limit_s}")
    dev = torch.device(device or profile.device)
    space = knob_space(profile, device=dev, try_compile=try_compile)
    skipped = skipped_knobs(dev)
    if knobs is not None:
        names = {k for k, _ in space} | {"backends", "kernels", "compile", "compile_freezing", "compile_regions",
                                         "cuda_graph"} | set(KERNEL_KNOBS) | set(SKIPPED_KNOBS)
        bad = [k for k in knobs if k not in names]
        if bad:
            raise ValueError(f"knobs: unknown {bad}; expected names from {sorted(names)}")

        def wanted(k: str) -> bool:
            return k in knobs or any(k.startswith(f"{group}.") and group in knobs for group in ("backends", "kernels"))
        space = [(k, v) for k, v in space if wanted(k)]
        skipped = {k: why for k, why in skipped.items() if wanted(k)}
    # half precision only where a convolution in it is not much slower than fp32 (probed)
    not_tried: list[Trial] = []
    if dev.type == "cpu":
        for i, (knob, values) in enumerate(space):
            if knob != "precision":
                continue
            keep = []
            for v in values:
                if v == "fp32" or v == profile.precision:
                    keep.append(v)
                    continue
                ratio = probe_precision(dev, v)
                if ratio > max_half_slowdown:
                    not_tried.append(Trial(knob=knob, value=v, settings={}, error=(
                        f"skipped: a {v} convolution ran {ratio:.1f}x slower than fp32 on this CPU "
                        f"(limit {max_half_slowdown}x)")))
                    _say(f"tune: {v} skipped: a small convolution ran {ratio:.1f}x slower than fp32", progress)
                else:
                    keep.append(v)
            space[i] = (knob, keep)
    torch.manual_seed(seed)
    overrides = model_overrides or {}
    base_model = build_model(profile, **overrides)
    if weights is not None:
        load_weights(base_model, weights)
    state = {k: v.detach().clone() for k, v in base_model.state_dict().items()}
    del base_model

    ref_profile = reference_of(profile)
    _say(f"tune: timing the fp32 eager reference {ref_profile.name} ...", progress)
    ref_job = TrialJob(profile=ref_profile, state=state, overrides=overrides, device=str(dev), inputs=(),
                       ref_out={}, tolerance=tolerance, warmup=warmup, runs=runs, max_rounds=max_rounds,
                       target_spread=target_spread, limit_s=trial_limit_s)
    ref_engine = _engine(ref_job, ref_profile)
    inputs = ref_engine.example_inputs(seed=seed)
    ref_out = ref_engine(*inputs, clone=True)
    ref_lat: Latency = measure_stable(lambda: ref_engine(*inputs), device=dev, warmup=warmup, runs=runs,
                                      max_rounds=max_rounds, target_spread=target_spread, max_seconds=trial_limit_s,
                                      min_runs=min(3, runs))
    ref_ms = ref_lat.median_ms
    small = _small_profile(ref_profile)
    small_engine = _engine(ref_job, small)
    small_in = _small_inputs(small, dev)
    _timed_call(lambda: small_engine(*small_in), dev)
    ref_small_ms = min(_timed_call(lambda: small_engine(*small_in), dev) for _ in range(2)) * 1000
    del ref_engine, small_engine
    _say(f"tune: reference {ref_ms:.1f} ms (p10-p90 {ref_lat.p10_ms:.1f}-{ref_lat.p90_ms:.1f}, {ref_lat.runs} runs)",
         progress)

    job = dataclasses.replace(ref_job, inputs=inputs, ref_out=ref_out)
    counter = {"n": 0}

    def evaluate(p: DeployProfile, knob: str, value) -> Trial:
        counter["n"] += 1
        trial = Trial(knob=knob, value=value, settings=_settings(p))
        _say(f"tune: trial {counter['n']} {knob} = {value} ...", progress)
        extrapolate = None if (isolate or p.compile or p.cuda_graph) else (ref_ms, ref_small_ms, _small_profile(p))
        trial_job = dataclasses.replace(job, profile=p, extrapolate=extrapolate)
        t0 = time.perf_counter()
        try:
            if isolate:
                fields = call_with_deadline(run_trial, limit_s=trial_limit_s, kwargs={"job": trial_job})
            else:
                fields = run_trial(trial_job)
            for k, v in fields.items():
                setattr(trial, k, v)
        except (OverLimit, DeadlineExceeded) as exc:
            trial.over_limit = True
            msg = str(exc)
            trial.error = msg if msg.startswith("over the limit") else f"over the limit: {msg}"
        except (RuntimeError, ValueError, torch.cuda.OutOfMemoryError) as exc:
            trial.error = f"{type(exc).__name__}: {str(exc).splitlines()[0][:300]}"
        finally:
            if p.compile and not isolate:  # the trial's engine is done: its compiled versions must not count
                reset_compiled()
            if dev.type == "cuda":
                torch.cuda.empty_cache()
        trial.seconds = time.perf_counter() - t0
        verdict = trial.error or (f"{trial.median_ms:.1f} ms (p10-p90 {trial.p10_ms:.1f}-{trial.p90_ms:.1f}), "
                                  f"{'within' if trial.accepted else 'outside'} tolerance")
        _say(f"tune: trial {counter['n']} {knob} = {value}: {verdict} [{trial.seconds:.0f} s]", progress)
        return trial

    def emit(trials: list[Trial]) -> None:
        if on_trial is not None:
            on_trial(list(trials))

    trials: list[Trial] = []
    best = profile
    start = evaluate(best, "start", "profile as given")
    trials.append(start)
    if not start.accepted:  # the given settings are off-tolerance: start from the fp32 eager reference
        best = ref_profile.replace(name=profile.name)
        start = evaluate(best, "start", "fp32 eager")
        trials.append(start)
    incumbent = start
    start.chosen = start.accepted
    trials += [Trial(knob=k, value="not tried", settings=_settings(best), error=why) for k, why in skipped.items()]
    for t in not_tried:
        t.settings = _settings(best)
    trials += not_tried
    emit(trials)
    steps = [(k, v) for _ in range(passes) for k, vals in space for v in vals]
    reported_unused: set[tuple[str, object]] = set()
    for knob, value in steps:
        current = _current(best, knob)
        if value == current:
            continue
        unused = _unused_op_knobs(best).get(knob)
        if unused:
            if (knob, value) not in reported_unused:
                reported_unused.add((knob, value))
                trials.append(Trial(knob=knob, value=value, settings=_settings(best), error=f"not tried: {unused}"))
                emit(trials)
            continue
        if budget_s is not None and time.perf_counter() - t_begin > budget_s:
            trials.append(Trial(knob=knob, value=value, settings=_settings(best),
                                error=f"not tried: the search's time budget ({budget_s:.0f} s) was spent"))
            emit(trials)
            continue
        try:
            candidate = _apply(best, knob, value)
        except ValueError as exc:
            trials.append(Trial(knob=knob, value=value, settings=_settings(best), error=str(exc)))
            emit(trials)
            continue
        trial = evaluate(candidate, knob, value)
        trials.append(trial)
        if trial.accepted and (not incumbent.accepted or beats(trial, incumbent, min_gain=min_gain)):
            best, incumbent, trial.chosen = candidate, trial, True
        emit(trials)
    tuned = best.replace(name=f"{profile.name}-tuned")
    best_ms = incumbent.median_ms if incumbent.accepted else float("inf")
    return TuneResult(base=profile, tuned=tuned, reference_ms=ref_ms, tuned_ms=best_ms, tolerance=tolerance,
                      trials=trials, reference_p10_ms=ref_lat.p10_ms, reference_p90_ms=ref_lat.p90_ms,
                      seconds=time.perf_counter() - t_begin)


def _speedup_note(result: TuneResult) -> str:
    """A line saying whether the speed-up over the reference is outside both spreads."""
    chosen = [t for t in result.trials if t.chosen]
    if not chosen or not math.isfinite(result.tuned_ms):
        return ""
    ref = Trial(knob="reference", value="", settings={}, median_ms=result.reference_ms,
                p10_ms=result.reference_p10_ms, p90_ms=result.reference_p90_ms)
    if beats(chosen[-1], ref, min_gain=0.0):
        return "The speed-up over the reference is outside both spreads.\n"
    return ("**The speed-up over the reference is inside the noise** (the two p10-p90 ranges overlap past the "
            "difference): rerun on an idle machine before trusting it.\n")


def write_tune_report(result: TuneResult, out_dir: Path, *, device: str) -> list[Path]:
    """``<name>.toml`` (the tuned profile), ``tune-<name>.json`` and ``tune-<name>.md``, each written whole."""
    out_dir.mkdir(parents=True, exist_ok=True)
    name = safe_name(result.tuned.name)  # a profile's name is free text (decision D-48)
    toml_path, json_path, md_path = out_dir / f"{name}.toml", out_dir / f"tune-{name}.json", out_dir / f"tune-{name}.md"
    header = (f"# tuned by `twins-rt tune` on {device}: {result.tuned_ms:.2f} ms vs {result.reference_ms:.2f} ms "
              f"fp32 eager ({result.speedup:.2f}x), tolerance {dataclasses.asdict(result.tolerance)}\n")
    write_text_atomic(toml_path, header + result.tuned.to_toml())
    write_text_atomic(json_path, json.dumps({
        "device": device, "base": dataclasses.asdict(result.base), "tuned": dataclasses.asdict(result.tuned),
        "reference_ms": result.reference_ms, "reference_p10_ms": result.reference_p10_ms,
        "reference_p90_ms": result.reference_p90_ms, "tuned_ms": result.tuned_ms, "speedup": result.speedup,
        "seconds": result.seconds, "tolerance": dataclasses.asdict(result.tolerance),
        "trials": [dataclasses.asdict(t) for t in result.trials]}, indent=1, default=str))
    lines = [f"# twins-rt tune: {result.base.name} on {device}", "",
             f"fp32 eager reference {result.reference_ms:.2f} ms (p10-p90 {result.reference_p10_ms:.2f}-"
             f"{result.reference_p90_ms:.2f}); tuned {result.tuned_ms:.2f} ms (**{result.speedup:.2f}x**); "
             f"search {result.seconds:.0f} s; tolerance {dataclasses.asdict(result.tolerance)}", "",
             _speedup_note(result),
             "A trial is chosen only if its median beats the chosen one's by more than both p90-p10 spreads "
             "and the minimum gain.", "",
             "| knob | value | median ms | p10-p90 ms | runs | geo mean px | geo max px | seg agreement | accepted | "
             "chosen | s | error |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for t in result.trials:
        lines.append(f"| {t.knob} | {t.value} | {t.median_ms:.2f} | {t.p10_ms:.2f}-{t.p90_ms:.2f} | {t.runs} | "
                     f"{t.geometry_mean_px:.4f} | {t.geometry_max_px:.3f} | {t.segmentation_agreement:.4f} | "
                     f"{t.accepted} | {t.chosen} | {t.seconds:.0f} | {t.error} |")
    write_text_atomic(md_path, "\n".join(lines) + "\n")
    return [toml_path, json_path, md_path]
