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
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import torch

from twins_rt import kernel_config
from twins_rt.deploy.engine import InferenceEngine, build_model, load_weights, reset_compiled
from twins_rt.deploy.profile import NEEDS_COMPILE, DeployProfile
from twins_rt.deploy.report import reference_of
from twins_rt.deploy.timing import measure_latency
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
    geometry_mean_px: float = float("nan")
    geometry_max_px: float = float("nan")
    segmentation_agreement: float = float("nan")
    accepted: bool = False
    chosen: bool = False
    error: str = ""


@dataclass
class TuneResult:
    base: DeployProfile
    tuned: DeployProfile
    reference_ms: float
    tuned_ms: float
    tolerance: Tolerance
    trials: list[Trial] = field(default_factory=list)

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
                                 "kernels.pairwise_forward": ["tile", "simt"]}

#: ``[kernels]`` switches tune does not try, and why (each is reported as a trial with this error)
SKIPPED_KNOBS: dict[str, str] = {
    f"kernels.{name}": (f"fixed once Warp loads its kernel modules, and tune runs every trial in one process; "
                        f"time it as its own profile ([kernels] {name} = ...) in a new process, with a kernel "
                        f"bundle built for it ({how})")
    for name, how in (("tile_block_dim", "TWINS_RT_TILE_BLOCK_DIM=256 twins-rt build-kernels"),
                      ("warp_mathdx", "twins-rt build-kernels --mathdx"))}


def _available_backends(device: torch.device) -> list[str]:
    from twins_rt import ops

    return [n for n, b in ops.BACKENDS.items() if b.unavailable_reason() is None and device.type in b.dtypes]


def skipped_knobs(device: torch.device) -> dict[str, str]:
    """The :data:`SKIPPED_KNOBS` that would matter on ``device`` (the Warp ones where Warp runs)."""
    return dict(SKIPPED_KNOBS) if "warp" in _available_backends(device) else {}


def knob_space(profile: DeployProfile, *, device: torch.device, try_compile: bool) -> list[tuple[str, list]]:
    """The knobs and values worth trying on ``device``."""
    cuda = device.type == "cuda"
    space: list[tuple[str, list]] = [("precision", ["fp32", "bf16", "fp16"] if cuda else ["fp32", "bf16"])]
    if cuda:
        space += [("cuda_graph", [False, True]), ("cudnn_benchmark", [True, False])]
    space.append(("fused_lookup", [True, False] if profile.geometry == "stereo" else [True]))
    available = _available_backends(device)
    for op in OPS_IN_MODEL:
        space.append((f"backends.{op}", ["auto"] + available))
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


def tune(profile: DeployProfile, *, device: str | None = None, weights: str | Path | None = None,
         tolerance: Tolerance = Tolerance(), try_compile: bool = False, passes: int = 2, min_gain: float = 0.02,
         warmup: int = 3, runs: int = 20, seed: int = 0, progress: bool = True,
         model_overrides: dict | None = None, knobs: tuple[str, ...] | None = None,
         on_trial: Callable[[list[Trial]], None] | None = None) -> TuneResult:
    """Search the knobs of ``profile``; returns the fastest accepted profile and every trial.

    ``on_trial(trials so far)`` runs after every trial (``twins-rt tune`` writes them to
    ``tune-<name>-trials.json``, so a search stopped part-way keeps the trials it ran).
    ``knobs`` restricts the search to those names (``precision``, ``cuda_graph``,
    ``fused_lookup``, ``channels_last``, ``cudnn_benchmark``, ``compile``, ``compile_regions``, ``compile_freezing``,
    ``backends`` or ``backends.<op>``, ``kernels`` or ``kernels.<switch>``); a knob of
    :data:`SKIPPED_KNOBS` in the search is reported as a trial that says why it was not tried.
    """
    from tqdm import tqdm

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
    torch.manual_seed(seed)
    overrides = model_overrides or {}
    base_model = build_model(profile, **overrides)
    if weights is not None:
        load_weights(base_model, weights)
    state = {k: v.detach().clone() for k, v in base_model.state_dict().items()}
    del base_model

    def engine_for(p: DeployProfile) -> InferenceEngine:
        model = build_model(p, **overrides)
        model.load_state_dict(state)
        return InferenceEngine(p, model=model, device=dev)

    ref_profile = reference_of(profile)
    ref_engine = engine_for(ref_profile)
    inputs = ref_engine.example_inputs(seed=seed)
    ref_out = ref_engine(*inputs, clone=True)
    ref_ms = measure_latency(lambda: ref_engine(*inputs), device=dev, warmup=warmup, runs=runs).median_ms
    ref_model = ref_engine.model
    del ref_engine

    def evaluate(p: DeployProfile, knob: str, value) -> Trial:
        trial = Trial(knob=knob, value=value, settings=_settings(p))
        try:
            eng = engine_for(p)
            out = eng(*inputs, clone=True)
            for k, v in compare_outputs(out, ref_out, ref_model).items():
                setattr(trial, k, v)
            trial.median_ms = measure_latency(lambda: eng(*inputs), device=dev, warmup=warmup, runs=runs).median_ms
            seg_ok = trial.segmentation_agreement != trial.segmentation_agreement or \
                trial.segmentation_agreement >= tolerance.segmentation_agreement
            trial.accepted = (trial.geometry_mean_px <= tolerance.geometry_mean_px
                              and trial.geometry_max_px <= tolerance.geometry_max_px and seg_ok)
        except (RuntimeError, ValueError, torch.cuda.OutOfMemoryError) as exc:
            trial.error = f"{type(exc).__name__}: {str(exc).splitlines()[0][:300]}"
        finally:
            if p.compile:  # the trial's engine is done: its compiled versions must not count against the next
                reset_compiled()
            if dev.type == "cuda":
                torch.cuda.empty_cache()
        return trial

    trials: list[Trial] = []
    best = profile
    start = evaluate(best, "start", "profile as given")
    trials.append(start)
    if not start.accepted:  # the given settings are off-tolerance: start from the fp32 eager reference
        best = ref_profile.replace(name=profile.name)
        start = evaluate(best, "start", "fp32 eager")
        trials.append(start)
    best_ms = start.median_ms if start.accepted else float("inf")
    start.chosen = start.accepted
    trials += [Trial(knob=k, value="not tried", settings=_settings(best), error=why) for k, why in skipped.items()]
    if on_trial is not None:
        on_trial(list(trials))
    steps = [(k, v) for _ in range(passes) for k, vals in space for v in vals]
    for knob, value in tqdm(steps, desc="tune", unit="trial", disable=not progress):
        current = _current(best, knob)
        if value == current:
            continue
        try:
            candidate = _apply(best, knob, value)
        except ValueError as exc:
            trials.append(Trial(knob=knob, value=value, settings=_settings(best), error=str(exc)))
            if on_trial is not None:
                on_trial(list(trials))
            continue
        trial = evaluate(candidate, knob, value)
        trials.append(trial)
        if trial.accepted and trial.median_ms < best_ms * (1 - min_gain):
            best, best_ms, trial.chosen = candidate, trial.median_ms, True
        if on_trial is not None:
            on_trial(list(trials))
    tuned = best.replace(name=f"{profile.name}-tuned")
    return TuneResult(base=profile, tuned=tuned, reference_ms=ref_ms, tuned_ms=best_ms, tolerance=tolerance,
                      trials=trials)


def write_tune_report(result: TuneResult, out_dir: Path, *, device: str) -> list[Path]:
    """``<name>.toml`` (the tuned profile), ``tune-<name>.json`` and ``tune-<name>.md``."""
    out_dir.mkdir(parents=True, exist_ok=True)
    name = result.tuned.name
    toml_path, json_path, md_path = out_dir / f"{name}.toml", out_dir / f"tune-{name}.json", out_dir / f"tune-{name}.md"
    header = (f"# tuned by `twins-rt tune` on {device}: {result.tuned_ms:.2f} ms vs {result.reference_ms:.2f} ms "
              f"fp32 eager ({result.speedup:.2f}x), tolerance {dataclasses.asdict(result.tolerance)}\n")
    toml_path.write_text(header + result.tuned.to_toml())
    json_path.write_text(json.dumps({
        "device": device, "base": dataclasses.asdict(result.base), "tuned": dataclasses.asdict(result.tuned),
        "reference_ms": result.reference_ms, "tuned_ms": result.tuned_ms, "speedup": result.speedup,
        "tolerance": dataclasses.asdict(result.tolerance),
        "trials": [dataclasses.asdict(t) for t in result.trials]}, indent=1, default=str))
    lines = [f"# twins-rt tune: {result.base.name} on {device}", "",
             f"fp32 eager reference {result.reference_ms:.2f} ms; tuned {result.tuned_ms:.2f} ms "
             f"(**{result.speedup:.2f}x**); tolerance {dataclasses.asdict(result.tolerance)}", "",
             "| knob | value | median ms | geo mean px | geo max px | seg agreement | accepted | chosen | error |",
             "|---|---|---|---|---|---|---|---|---|"]
    for t in result.trials:
        lines.append(f"| {t.knob} | {t.value} | {t.median_ms:.2f} | {t.geometry_mean_px:.4f} | {t.geometry_max_px:.3f} | "
                     f"{t.segmentation_agreement:.4f} | {t.accepted} | {t.chosen} | {t.error} |")
    md_path.write_text("\n".join(lines) + "\n")
    return [toml_path, json_path, md_path]
