"""``tune`` on slow and loaded machines: the trial time limit, the half-precision probe's
skip, the noise rule; ``profile``'s loaded-machine warning and report layout.

Slow trials are faked (monkeypatched engines and trial runners): no test asserts a timing
of real work, only what tune decides from the numbers it is given.
"""

from __future__ import annotations

import dataclasses
import time

import pytest
import torch

import twins_rt.deploy.tune as tune_mod
from twins_rt.deploy.report import ProfileResult, noise_warning, plot, to_markdown
from twins_rt.deploy.timing import DeadlineExceeded, call_with_deadline
from twins_rt.deploy.tune import OverLimit, Tolerance, Trial, TrialJob, beats, run_trial, tune, write_tune_report

from test_deploy import SMALL, _profile  # the tiny model and CPU profile the deploy tests use


# ------------------------------------------------------------------ the time limit

def sleep_then_return(seconds: float, value: int) -> int:
    """Module level: a spawned process imports it by name."""
    time.sleep(seconds)
    return value


def test_call_with_deadline_kills_a_call_that_never_returns():
    """A call past its limit is stopped (its process killed), not waited for: a forward that
    never returns cannot hang tune with ``isolate``."""
    t0 = time.perf_counter()
    with pytest.raises(DeadlineExceeded, match="did not finish in 20 s"):
        call_with_deadline(sleep_then_return, limit_s=20, kwargs={"seconds": 3600, "value": 1})
    assert time.perf_counter() - t0 < 120  # far below the hour the call asked for
    assert call_with_deadline(sleep_then_return, limit_s=300, kwargs={"seconds": 0, "value": 7}) == 7


class _FakeEngine:
    """An engine whose forward takes ``seconds`` (counted in ``calls``)."""

    def __init__(self, seconds: float, calls: list):
        self.seconds, self.calls, self.model = seconds, calls, None

    def __call__(self, *inputs, clone: bool = False):
        self.calls.append(self.seconds)
        time.sleep(self.seconds)
        return {}


def _job(**kw) -> TrialJob:
    base = dict(profile=_profile(), state={}, overrides={}, device="cpu", inputs=(), ref_out={},
                tolerance=Tolerance(), warmup=0, runs=1, max_rounds=1, target_spread=0.1, limit_s=1.0)
    base.update(kw)
    return TrialJob(**base)


def test_a_trial_predicted_over_the_limit_never_runs_its_full_forward(monkeypatch):
    """The small-input probe ran 50x slower than the reference's: the extrapolated full
    forward (1 s x 50) is past the 5 s limit, so the full-size engine is never called."""
    calls: dict[str, list] = {"small": [], "full": []}

    def engine(job, profile):
        kind = "small" if profile.size != job.profile.size else "full"
        return _FakeEngine(0.05, calls[kind])

    monkeypatch.setattr(tune_mod, "_engine", engine)
    small = tune_mod._small_profile(_profile())
    with pytest.raises(OverLimit, match="over the limit: predicted"):
        run_trial(_job(limit_s=5.0, extrapolate=(1000.0, 1.0, small)))
    assert len(calls["small"]) == 2 and calls["full"] == []  # first call (set-up) and a second, then stop


def test_a_first_forward_past_the_limit_stops_the_trial(monkeypatch):
    calls: list = []
    monkeypatch.setattr(tune_mod, "_engine", lambda job, profile: _FakeEngine(1.2, calls))
    with pytest.raises(OverLimit, match="first forward ended after"):
        run_trial(_job(limit_s=1.0))
    assert calls == [1.2]  # no timed runs after it


def _fake_trials(monkeypatch, timings: dict) -> list:
    """tune's trials answered from ``timings``: (knob value or 'start') -> (median, p10, p90)
    or an exception to raise; returns the list of trial profiles run."""
    ran = []

    def fake(job):
        p = job.profile
        key = "start" if not ran else ("bf16" if p.precision == "bf16" else
                                       "channels_last" if p.channels_last else "fused_off")
        ran.append(key)
        answer = timings[key]
        if isinstance(answer, Exception):
            raise answer
        median, p10, p90 = answer
        return {"geometry_mean_px": 0.0, "geometry_max_px": 0.0, "median_ms": median, "p10_ms": p10,
                "p90_ms": p90, "runs": 5, "accepted": True}

    monkeypatch.setattr(tune_mod, "run_trial", fake)
    return ran


def test_tune_reports_over_the_limit_and_skips_slow_half_precision(monkeypatch, tmp_path):
    """bf16 probed 165x slower than fp32 is not tried (the reason is in the report); a trial
    over the limit is reported so, never chosen, and the search goes on."""
    probed = []
    monkeypatch.setattr(tune_mod, "probe_precision", lambda device, precision: probed.append(precision) or 165.0)
    ran = _fake_trials(monkeypatch, {"start": (100.0, 99.0, 101.0),
                                     "channels_last": OverLimit("over the limit: the first forward ended after 99 s"),
                                     "fused_off": (50.0, 49.0, 51.0)})
    result = tune(_profile(), device="cpu", passes=1, progress=False, model_overrides=SMALL, warmup=0, runs=1,
                  knobs=("precision", "channels_last", "fused_lookup"))
    by_knob = {t.knob: t for t in result.trials if t.knob != "start"}
    assert probed == ["bf16"] and "bf16" not in ran
    assert "165.0x slower than fp32" in by_knob["precision"].error and not by_knob["precision"].accepted
    over = by_knob["channels_last"]
    assert over.over_limit and not over.chosen and "over the limit" in over.error
    assert by_knob["fused_lookup"].chosen and result.tuned_ms == 50.0
    md = write_tune_report(result, tmp_path, device="cpu")[2].read_text()
    assert "165.0x slower" in md and "over the limit" in md


def test_tune_never_prefers_a_knob_inside_the_noise(monkeypatch):
    """Turning the fused lookup off is 10 % faster by median, but the start's runs spread over
    30 ms: not chosen. channels_last (tried next, from the start) is 50 % faster, well
    outside both spreads: chosen."""
    monkeypatch.setattr(tune_mod, "probe_precision", lambda device, precision: 1.0)
    _fake_trials(monkeypatch, {"start": (100.0, 85.0, 115.0), "fused_off": (90.0, 88.0, 92.0),
                               "channels_last": (50.0, 48.0, 52.0)})
    result = tune(_profile(), device="cpu", passes=1, progress=False, model_overrides=SMALL, warmup=0, runs=1,
                  knobs=("channels_last", "fused_lookup"))
    chosen = {t.knob: t.chosen for t in result.trials}
    assert chosen == {"start": True, "fused_lookup": False, "channels_last": True}
    assert result.tuned.fused_lookup and result.tuned.channels_last and result.tuned_ms == 50.0


def test_beats_needs_more_than_both_spreads_and_the_minimum_gain():
    inc = Trial(knob="start", value="", settings={}, median_ms=100.0, p10_ms=95.0, p90_ms=105.0)
    assert not beats(dataclasses.replace(inc, median_ms=91.0, p10_ms=90.0, p90_ms=92.0), inc, min_gain=0.02)
    assert beats(dataclasses.replace(inc, median_ms=89.0, p10_ms=88.0, p90_ms=90.0), inc, min_gain=0.02)
    wide = dataclasses.replace(inc, median_ms=80.0, p10_ms=60.0, p90_ms=110.0)  # its own spread is 50
    assert not beats(wide, inc, min_gain=0.02)
    assert not beats(dataclasses.replace(inc, median_ms=99.0, p10_ms=99.0, p90_ms=99.0),
                     dataclasses.replace(inc, p10_ms=100.0, p90_ms=100.0), min_gain=0.02)  # 1 % < min_gain


def test_probe_precision_returns_a_ratio():
    ratio = tune_mod.probe_precision(torch.device("cpu"), "bf16", repeats=1)
    assert ratio > 0 and ratio == ratio


def test_unused_lookup_ops_are_reported_not_timed(monkeypatch):
    """With the fused lookup on, the volume ops' backends cannot change the forward."""
    monkeypatch.setattr(tune_mod, "probe_precision", lambda device, precision: 1.0)
    ran = []
    monkeypatch.setattr(tune_mod, "run_trial", lambda job: ran.append(job.profile.backends) or {
        "geometry_mean_px": 0.0, "geometry_max_px": 0.0, "median_ms": 10.0, "p10_ms": 10.0, "p90_ms": 10.0,
        "runs": 1, "accepted": True})
    result = tune(_profile(fused_lookup=True), device="cpu", passes=1, progress=False, model_overrides=SMALL,
                  warmup=0, runs=1, knobs=("backends.corr_volume",))
    volume = [t for t in result.trials if t.knob == "backends.corr_volume"]
    assert volume and all("not called with fused_lookup = true" in t.error for t in volume)
    assert len(ran) == 1  # the start only


def test_the_search_budget_ends_tune_with_a_report(monkeypatch):
    monkeypatch.setattr(tune_mod, "probe_precision", lambda device, precision: 1.0)
    _fake_trials(monkeypatch, {"start": (100.0, 99.0, 101.0), "channels_last": (50.0, 49.0, 51.0),
                               "fused_off": (50.0, 49.0, 51.0)})
    result = tune(_profile(), device="cpu", passes=1, progress=False, model_overrides=SMALL, warmup=0, runs=1,
                  knobs=("channels_last", "fused_lookup"), budget_s=1e-9)
    late = [t for t in result.trials if t.knob != "start"]
    assert late and all("time budget" in t.error for t in late)


# ------------------------------------------------------------------ profile reports

def _row(**kw) -> ProfileResult:
    base = dict(profile="p", role="profile", backbone="tiny", geometry="stereo", parsing="semantic", size=(256, 128),
                batch=1, iters=4, precision="fp32", cuda_graph=False, compile=False, compile_freezing=False,
                compile_regions=False, fused_lookup=True, channels_last=False, cudnn_benchmark=True, backends={},
                device="cpu (x86_64, 2 threads)", params_m=1.0, median_ms=100.0, p90_ms=110.0, p99_ms=120.0,
                fps=10.0, peak_memory_mb=None, runs=5, paper_params_m=6.4, paper_fps=22)
    base.update(kw)
    return ProfileResult(**base)


def test_profile_warns_when_its_runs_disagree_widely():
    assert noise_warning([_row()]) == ""
    line = noise_warning([_row(), _row(profile="loaded", p90_ms=900.0)])
    assert "loaded p90/median 9.0" in line and "machine looks loaded" in line and "\n" not in line
    assert line in to_markdown([_row(profile="loaded", p90_ms=900.0)])


def test_cpu_rows_leave_out_the_paper_gpu_fps_and_rows_show_their_kernels():
    md = to_markdown([_row(), _row(profile="gpu", device="NVIDIA H100", kernels={"pairwise_forward": "simt",
                                                                                 "recorded_launches": False})])
    cpu_line = next(line for line in md.splitlines() if line.startswith("| p |"))
    gpu_line = next(line for line in md.splitlines() if line.startswith("| gpu |"))
    assert cpu_line.rstrip().endswith("| - |") and "22" not in cpu_line.split("|")[-2]
    assert gpu_line.rstrip().endswith("| 6.4 / 22 |")
    assert "pairwise_forward=simt,recorded_launches=false" in gpu_line


@pytest.mark.parametrize("sizes,panels", [(1, 1), (2, 2)])
def test_profile_plot_has_no_empty_panel(tmp_path, monkeypatch, sizes, panels):
    import matplotlib.pyplot as plt

    made = []
    real = plt.subplots
    monkeypatch.setattr(plt, "subplots", lambda *a, **kw: made.append(a) or real(*a, **kw))
    rows = [_row()] + [_row(role="sweep", size=(512, 256), fps=5.0)] * (sizes - 1)
    plot(rows, tmp_path / "p.png")
    assert made == [(1, panels)] and (tmp_path / "p.png").stat().st_size > 0
