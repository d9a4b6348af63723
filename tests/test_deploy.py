"""Deployment runtime on the CPU: engine, profiling report, tuning, inference command.

Tiny models (timm's ``atto`` ConvNeXt, small decoders) at 64x128 keep this quick; the
GPU fast path (fp16, CUDA graphs) is measured by ``benchmarks/`` on the GPU machine.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from twins_rt.cli import main
from twins_rt.deploy import DeployProfile, InferenceEngine, build_model, load_profile
from twins_rt.deploy.report import profile_deployments, reference_of, write_report
from twins_rt.deploy.tune import Tolerance, tune, write_tune_report

SMALL = dict(backbone="atto", pixel_decoder_layers=1, decoder_layers=1, decoder_dim=32, num_queries=4,
             decoder_heads=2, pixel_decoder_ffn=64, decoder_ffn=64, uncertainty_k=2, hidden_dim=16,
             uncertainty_hidden=8)


def _profile(**kw) -> DeployProfile:
    base = dict(name="t", backbone="tiny", size=(128, 64), iters=2, device="cpu", precision="fp32", num_classes=3)
    base.update(kw)
    return DeployProfile(**base)


@pytest.fixture()
def eager_compile(monkeypatch):
    """The engine's ``torch.compile`` with dynamo's eager backend (static shapes): dynamo's
    tracing, guards and recompile counting without inductor's compile time."""
    import twins_rt.deploy.engine as engine_mod

    real = torch.compile
    monkeypatch.setattr(engine_mod.torch, "compile", lambda m, **kw: real(m, backend="eager", dynamic=False))


def _engine(profile: DeployProfile, seed: int = 0) -> InferenceEngine:
    torch.manual_seed(seed)
    return InferenceEngine(profile, model=build_model(profile, **SMALL))


def test_engine_runs_profile_and_matches_plain_model():
    prof = _profile(backends={"corr_volume": "torch", "corr_lookup": "torch"}, fused_lookup=False)
    eng = _engine(prof)
    t, s = eng.example_inputs()
    out = eng(t, s)
    assert len(out["geometry"]) == 2 and out["geometry"][-1].shape == (1, 1, 64, 128)
    with torch.no_grad():
        plain = eng.model(t, s, iters=2)
    torch.testing.assert_close(out["geometry"][-1], plain["geometry"][-1])


def test_engine_fused_and_volume_lookups_agree():
    a = _engine(_profile(fused_lookup=True))
    b = _engine(_profile(fused_lookup=False))
    b.model.load_state_dict(a.model.state_dict())
    t, s = a.example_inputs()
    torch.testing.assert_close(a(t, s)["geometry"][-1], b(t, s)["geometry"][-1], rtol=1e-4, atol=1e-4)


def test_engine_profile_backends_are_strict(monkeypatch):
    from twins_rt.ops import BackendError
    from twins_rt.ops._registry import Backend

    eng = _engine(_profile(backends={"corr_lookup_fused": "warp"}))
    t, s = eng.example_inputs()
    eng(t, s)  # warp runs on the CPU
    with pytest.raises(ValueError, match="target must be a"):
        eng(t[:, :2], s)
    # a backend the profile names but that cannot run: an error, where auto would fall back
    real = Backend.unavailable_reason
    monkeypatch.setattr(Backend, "unavailable_reason",
                        lambda self: "pretend Warp is missing" if self.name == "warp" else real(self))
    with pytest.raises(BackendError, match="pretend Warp is missing"):
        eng(t, s)
    auto = _engine(_profile(backends={"corr_lookup_fused": "auto"}))
    assert auto(t, s)["geometry"][-1].shape == (1, 1, 64, 128)


def test_engine_refuses_cuda_without_gpu_and_fp16_on_cpu():
    if torch.cuda.is_available():
        pytest.skip("this machine has a GPU")  # pragma: no cover
    with pytest.raises(RuntimeError, match="no CUDA device"):
        InferenceEngine(_profile(device="cuda"), model=torch.nn.Identity())
    with pytest.raises(ValueError, match="fp16"):
        InferenceEngine(dataclasses.replace(_profile(), precision="fp16"), model=torch.nn.Identity())


def test_profile_report_writes_json_markdown_plot(tmp_path, monkeypatch):
    import twins_rt.deploy.report as report

    real = report.InferenceEngine
    monkeypatch.setattr(report, "InferenceEngine",
                        lambda p, device=None, model_overrides=None, **kw: real(p, model=build_model(p, **SMALL),
                                                                               device=device, **kw))
    results = profile_deployments([_profile(name="a")], sizes=((64, 64),), warmup=0, runs=2, progress=False)
    assert [r.role for r in results] == ["profile", "reference", "sweep"]
    assert all(not r.error and r.fps > 0 and r.p99_ms >= r.median_ms for r in results)
    paths = write_report(results, tmp_path)
    data = json.loads(paths[0].read_text())
    assert data[0]["profile"] == "a" and data[1]["precision"] == "fp32"
    assert "speed-up vs fp32 eager" in paths[1].read_text()
    assert paths[2].stat().st_size > 1000


def test_reference_is_fp32_eager():
    ref = reference_of(_profile(precision="bf16", channels_last=True, backends={"linear_attention": "warp"}))
    assert (ref.precision, ref.cuda_graph, ref.channels_last, ref.backends) == ("fp32", False, False, {})


def test_tune_keeps_only_settings_within_tolerance(tmp_path, monkeypatch):
    import twins_rt.deploy.tune as tune_mod

    monkeypatch.setattr(tune_mod, "probe_precision", lambda device, precision: 1.0)  # bf16 is tried here
    prof = _profile()
    snapshots = []
    # max_rounds=1: one timing round a trial (the noise rule has its own tests, test_tune_limits.py)
    result = tune(prof, device="cpu", trial_limit_s=600, tolerance=Tolerance(), passes=1, warmup=0, runs=1, max_rounds=1,
                  progress=False, model_overrides=SMALL, knobs=("precision", "fused_lookup", "channels_last",
                                                "backends.linear_attention"), on_trial=snapshots.append)
    assert result.trials[0].knob == "start" and result.trials[0].accepted
    # every trial reached on_trial as it finished (twins-rt tune keeps them on disk)
    assert [len(s) for s in snapshots] == list(range(1, len(result.trials) + 1)) and snapshots[-1] == result.trials
    chosen = [t for t in result.trials if t.chosen]
    assert all(t.accepted for t in chosen)
    # bf16 drifts far more than 0.1 px mean on a random network: it must not be accepted blindly
    for t in result.trials:
        if t.accepted:
            assert t.geometry_mean_px <= 0.1 and t.geometry_max_px <= 2.0
    knobs = {t.knob for t in result.trials}
    assert knobs == {"start", "precision", "fused_lookup", "channels_last", "backends.linear_attention"}
    with pytest.raises(ValueError, match="knobs: unknown"):
        tune(prof, device="cpu", trial_limit_s=600, knobs=("turbo",), model_overrides=SMALL, progress=False)
    paths = write_tune_report(result, tmp_path, device="cpu")
    tuned = load_profile(paths[0])
    assert tuned.name == "t-tuned" and tuned.device == "cpu"
    assert "| knob |" in paths[2].read_text()
    strict = tune(prof, device="cpu", trial_limit_s=600, tolerance=Tolerance(geometry_mean_px=-1.0), passes=1, max_rounds=1,
                  warmup=0, runs=1, progress=False, model_overrides=SMALL, knobs=("precision",))
    assert not any(t.accepted for t in strict.trials)  # nothing can meet a negative tolerance


def test_tune_and_profile_forget_each_compiled_engine_they_are_done_with(monkeypatch, eager_compile):
    """A compiled trial's (or profile row's) compiled versions are dropped when it ends
    (``reset_compiled``), so a search's compiled trials never add up to the recompile limit;
    eager trials leave dynamo alone."""
    import twins_rt.deploy.report as report_mod
    import twins_rt.deploy.tune as tune_mod

    resets = []
    monkeypatch.setattr(tune_mod, "reset_compiled", lambda: resets.append("tune"))
    monkeypatch.setattr(report_mod, "reset_compiled", lambda: resets.append("profile"))
    result = tune(_profile(), device="cpu", trial_limit_s=600, passes=1, warmup=0, runs=1, max_rounds=1, progress=False,
                  model_overrides=SMALL, try_compile=True, knobs=("compile",))
    compiled = [t for t in result.trials if t.settings.get("compile")]
    assert compiled and not any(t.error for t in result.trials), [t.error for t in result.trials]
    assert resets == ["tune"] * len(compiled)
    resets.clear()
    report_mod.measure_profile(_profile(compile=True), device="cpu", warmup=0, runs=1,
                               model_overrides=SMALL)
    report_mod.measure_profile(_profile(), device="cpu", warmup=0, runs=1, model_overrides=SMALL)
    assert resets == ["profile"]
    torch._dynamo.reset()


def test_tune_command_keeps_every_trial_on_disk(tmp_path):
    """``twins-rt tune`` writes ``tune-<name>-trials.json`` after every trial (a search cut
    short keeps them); at the end it holds the report's trials."""
    toml = tmp_path / "cli.toml"
    toml.write_text(_profile(name="cli", backbone="atto").to_toml())
    assert main(["tune", str(toml), "--knobs", "precision", "--runs", "1", "--max-rounds", "1", "--passes", "1", "--trial-limit", "600",
                 "--out", str(tmp_path / "o")]) == 0
    kept = json.loads((tmp_path / "o" / "tune-cli-trials.json").read_text())
    report = json.loads((tmp_path / "o" / "tune-cli-tuned.json").read_text())
    assert [t["knob"] for t in kept] == [t["knob"] for t in report["trials"]] == ["start", "precision"]


def test_tune_command_keeps_the_profile_chosen_so_far(tmp_path, monkeypatch):
    """A search cut short (here: stopped after its second trial) leaves ``<name>-tuned.toml``
    with the settings chosen so far, loadable, beside the trials: the file name the
    session job (benchmarks/gpu_fastpath.sh) profiles next."""
    import twins_rt.deploy.tune as tune_mod

    real = tune_mod.tune

    def cut_short(*a, on_trial=None, **kw):
        def stop_after_two(trials):
            on_trial(trials)
            if len(trials) == 2:
                raise KeyboardInterrupt
        return real(*a, on_trial=stop_after_two, **kw)

    monkeypatch.setattr(tune_mod, "tune", cut_short)
    monkeypatch.setattr(tune_mod, "probe_precision", lambda device, precision: 1.0)  # bf16 is the second trial
    toml = tmp_path / "cli.toml"
    toml.write_text(_profile(name="cli", backbone="atto").to_toml())
    # the CLI answers Ctrl-C with one line and exit code 130
    assert main(["tune", str(toml), "--knobs", "precision", "--runs", "1", "--max-rounds", "1", "--passes", "1", "--trial-limit", "600",
                 "--out", str(tmp_path / "o")]) == 130
    kept = json.loads((tmp_path / "o" / "tune-cli-trials.json").read_text())
    assert len(kept) == 2 and kept[0]["chosen"]
    best = load_profile(tmp_path / "o" / "cli-tuned.toml")
    last_chosen = [t for t in kept if t["chosen"]][-1]
    assert best.name == "cli-tuned" and best.precision == last_chosen["settings"]["precision"]
    assert "search not finished" in (tmp_path / "o" / "cli-tuned.toml").read_text()
    assert not (tmp_path / "o" / "tune-cli-tuned.json").exists()  # the final report never ran


def test_infer_command_writes_pngs_and_arrays(tmp_path, monkeypatch):
    import twins_rt.deploy.infer as infer

    real = infer.build_model
    monkeypatch.setattr(infer, "build_model", lambda p, **kw: real(p, **{**SMALL, **kw}))
    rng = np.random.default_rng(0)
    for name in ("a.png", "b.png"):
        cv2.imwrite(str(tmp_path / name), rng.integers(0, 255, (50, 100, 3), dtype=np.uint8))
    prof_path = tmp_path / "p.toml"
    prof_path.write_text(_profile(name="p").to_toml())
    out = tmp_path / "out"
    assert main(["infer", "--profile", str(prof_path), "--target", str(tmp_path / "a.png"),
                 "--source", str(tmp_path / "b.png"), "--out", str(out), "--no-progress", "--outputs", "all"]) == 0
    for f in ("disparity.png", "uncertainty.png", "segmentation.png", "disparity.npy", "disparity.pfm",
              "disparity_kitti.png", "uncertainty.npy", "semantic.png", "semantic.json"):
        assert (out / f).stat().st_size > 0, f
    assert np.load(out / "disparity.npy").shape == (50, 100)  # the input's own size (padded and cropped back)
    assert (np.load(out / "uncertainty.npy") > 0).all()
    assert cv2.imread(str(out / "semantic.png"), cv2.IMREAD_UNCHANGED).shape == (50, 100)
    img = cv2.imread(str(out / "disparity.png"))
    assert img.shape[0] == 50 and img.shape[1] > 100  # the picture, then its colour bar
    info = json.loads((out / "infer.json").read_text())
    assert info["trained"] is False
    # where a start's seconds went before the first pair: this process's age at the call (pytest's,
    # here: more than the weights and the engine), the model, the engine
    startup = info["startup"]
    assert startup["model_s"] > 0 and startup["engine_s"] > 0 and startup["before_s"] > startup["engine_s"]


@pytest.mark.parametrize("channels_last", [False, True])
def test_compiled_engine_is_one_graph_and_matches_eager(monkeypatch, channels_last):
    """``compile = true``: the model call is compiled with the contexts entered outside it
    (autocast inside a compiled function broke dynamo); with ``fullgraph=True`` any graph
    break fails here, also in channels-last (the session job's compiled tune tries it). The
    ``eager`` dynamo backend keeps the test fast (inductor's own compile of the same graph is
    exercised on the GPU by benchmarks/gpu_fastpath.sh)."""
    import twins_rt.deploy.engine as engine_mod

    calls = []
    real_compile = torch.compile

    def compile_fullgraph(model, **kw):
        calls.append(model)
        return real_compile(model, backend="eager", fullgraph=True, **kw)

    monkeypatch.setattr(engine_mod.torch, "compile", compile_fullgraph)
    torch.manual_seed(0)
    prof = _profile(compile=True, precision="bf16", fused_lookup=True, backends={"corr_lookup_fused": "warp"},
                    channels_last=channels_last)
    model = build_model(prof, **SMALL)
    eng = InferenceEngine(prof, model=model)
    assert len(calls) == 1 and calls[0] is eng.model
    t, s = eng.example_inputs()
    out = eng(t, s)
    ref = eng.eager(t, s)
    for a, b in zip(out["geometry"], ref["geometry"]):
        torch.testing.assert_close(a, b)
    torch.testing.assert_close(out["pred_masks"], ref["pred_masks"])


def test_compiled_engine_compiles_each_batch_size_statically(monkeypatch):
    """The engine compiles with ``dynamic=False``: a second batch size is a second static
    compile (plain integer shapes), not a recompile of the model with a symbolic batch."""
    import twins_rt.deploy.engine as engine_mod

    graphs = []

    def counting_backend(gm, example_inputs):
        # a dynamic compile takes the symbolic sizes as extra non-tensor graph inputs
        graphs.append([x for x in example_inputs if not isinstance(x, torch.Tensor)])
        return gm.forward

    real_compile = torch.compile
    seen_kw = {}

    def compile_counting(model, **kw):
        seen_kw.update(kw)
        return real_compile(model, backend=counting_backend, **kw)

    monkeypatch.setattr(engine_mod.torch, "compile", compile_counting)
    torch._dynamo.reset()
    prof = _profile(compile=True, precision="fp32", fused_lookup=True)
    eng = InferenceEngine(prof, model=build_model(prof, **SMALL))
    t, s = eng.example_inputs()
    eng(t, s)
    eng(torch.cat([t, t]), torch.cat([s, s]))
    assert seen_kw.get("dynamic") is False
    assert len(graphs) >= 2  # one per batch size
    assert all(extra == [] for extra in graphs), graphs


@pytest.mark.parametrize("freezing", [False, True])
def test_compile_freezing_reaches_inductor_options(monkeypatch, freezing):
    """``compile_freezing`` is inductor's ``freezing`` option (and no options without it); that
    the weights really become constants is the next test's, with inductor."""
    import twins_rt.deploy.engine as engine_mod

    seen = {}
    monkeypatch.setattr(engine_mod.torch, "compile", lambda model, **kw: seen.update(kw) or model)
    prof = _profile(compile=True, compile_freezing=freezing)
    InferenceEngine(prof, model=build_model(prof, **SMALL))
    assert seen["options"] == ({"freezing": True} if freezing else None) and seen["dynamic"] is False
    # tune's knob: freezing on turns compile on, compile off turns freezing off
    from twins_rt.deploy.tune import _apply

    off = _profile(compile=False)
    assert _apply(off, "compile_freezing", True).compile is True
    assert _apply(_profile(compile=True, compile_freezing=True), "compile", False).compile_freezing is False


class _Tiny(torch.nn.Module):
    """An engine-shaped model (``(target, source, iters=) -> dict``) that inductor compiles in
    seconds: what the compile settings do, without the TwInS model's minutes of compile."""

    def __init__(self):
        super().__init__()
        self.conv = torch.nn.Conv2d(6, 4, 3, padding=1)

    def forward(self, target, source, iters=2):
        return {"y": self.conv(torch.cat([target, source], 1)) * iters}


@pytest.mark.parametrize("freezing", [False, True])
def test_compile_freezing_folds_the_weights_into_the_compiled_graph(freezing):
    """Real inductor: with ``compile_freezing`` the weights are constants of the compiled
    graph, so changing one after the first call leaves the output as it was; without it the
    output follows the weight (the control: this test can fail). The ``freezing`` option
    alone did not freeze (dynamo lifts parameters as constants only under inductor's global
    flag), which the test before this one could not see."""
    torch._dynamo.reset()
    prof = _profile(compile=True, compile_freezing=freezing)
    eng = InferenceEngine(prof, model=_Tiny().eval())
    t, s = eng.example_inputs()
    first = eng(t, s)["y"].clone()
    with torch.no_grad():
        eng.model.conv.weight.mul_(2.0)
    changed = (eng(t, s)["y"] - first).abs().max().item()
    assert (changed == 0.0) if freezing else (changed > 1e-3), changed
    import torch._inductor.config as inductor_config

    assert inductor_config.freezing is False  # the engine's setting ends with its call
    torch._dynamo.reset()


def test_a_hit_recompile_limit_is_an_error_not_a_silent_eager_run(monkeypatch, eager_compile):
    """dynamo counts compiled versions per function across every engine of a process; past
    the limit it would run the model eagerly under a row labelled compiled. The engine makes
    that an error that names the profile (the eager backend: no inductor time)."""
    import twins_rt.deploy.engine as engine_mod

    monkeypatch.setattr(engine_mod, "RECOMPILE_LIMIT", 2)
    torch._dynamo.reset()
    # three engines, three sizes: three versions of the one forward's code
    engines = [InferenceEngine(_profile(name=f"p{i}", compile=True, size=(64 + 32 * i, 64)), model=_Tiny().eval())
               for i in range(3)]
    for eng in engines[:2]:
        eng(*eng.example_inputs())
    with pytest.raises(engine_mod.RecompileLimitError, match="profile 'p2'.*2 compiled versions"):
        engines[2](*engines[2].example_inputs())
    torch._dynamo.reset()
    engines[2](*engines[2].example_inputs())  # after a reset the same engine compiles again


@pytest.mark.parametrize("case", ["fused", "volume-channels-last", "flow-instance"])
def test_compiled_regions_compile_each_region_once_and_match_eager(monkeypatch, case):
    """``compile_regions = true``: three fullgraph regions (encode, ONE refinement step,
    decode), each compiled once and reused by every iteration and every later forward; the
    outputs match the eager model, and the engine's own model stays uncompiled (its
    ``eager`` reference, its state dict). ``eager`` dynamo backend as in the test above."""
    import twins_rt.deploy.engine as engine_mod

    graphs = []
    real_compile = torch.compile

    def record(gm, example_inputs):
        graphs.append(gm)
        return gm.forward

    monkeypatch.setattr(engine_mod.torch, "compile",
                        lambda fn, **kw: real_compile(fn, backend=record, fullgraph=True, **kw))
    torch._dynamo.reset()
    torch.manual_seed(0)
    kw = dict(compile=True, compile_regions=True, iters=3)
    if case == "fused":
        kw.update(precision="bf16", fused_lookup=True, backends={"corr_lookup_fused": "warp"})
    elif case == "volume-channels-last":
        kw.update(fused_lookup=False, channels_last=True)
    else:
        kw.update(geometry="flow", parsing="instance", fused_lookup=True)
    prof = _profile(**kw)
    model = build_model(prof, **SMALL)
    keys = set(model.state_dict())
    eng = InferenceEngine(prof, model=model)
    t, s = eng.example_inputs()
    out = eng(t, s)
    assert len(graphs) == 3, [g.code[:200] for g in graphs]  # encode, step (once for 3 iterations), decode
    eng(t, s)
    assert len(graphs) == 3  # no recompile on the next forward
    assert not eng.model._regions and eng.model.refinement._compiled_step is None
    assert set(eng.model.state_dict()) == keys
    import copy

    copy.deepcopy(eng.model)  # the original still copies; the compiled copy refuses (it would mix weights)
    with pytest.raises(TypeError, match="cannot be deep-copied or pickled"):
        copy.deepcopy(eng._model_call)
    ref = eng.eager(t, s)
    for a, b in zip(out["geometry"], ref["geometry"], strict=True):
        torch.testing.assert_close(a, b)
    torch.testing.assert_close(out["uncertainty"], ref["uncertainty"])
    torch.testing.assert_close(out["pred_masks"], ref["pred_masks"])
    # tune's knob: regions on turns compile on, compile off turns regions off
    from twins_rt.deploy.tune import _apply

    assert _apply(_profile(), "compile_regions", True).compile is True
    assert _apply(_profile(compile=True, compile_regions=True), "compile", False).compile_regions is False


def test_compiled_step_sees_one_layout_whatever_the_encoder_hands_over():
    """Inductor's encoder region returned channels-last hidden states to a model with
    contiguous weights; the inductor-compiled step returns them contiguous, so the step
    recompiled for iteration 2. The loop hands iteration 1 its hidden states in the weights'
    format: one compile (a real inductor compile of a tiny step: about 30 s here)."""
    from torch._inductor.compile_fx import compile_fx

    from twins_rt.models.geometry import CorrBlock, IterativeRefinement

    torch.manual_seed(0)
    ref = IterativeRefinement(mode="stereo", hidden_dim=8,
                              corr=CorrBlock(mode="stereo", num_levels=2, radius=1, impl="fused")).eval()
    frames = []

    def inductor_counted(gm, example_inputs):  # inductor: its output strides are the point here
        frames.append(gm)
        return compile_fx(gm, example_inputs)

    twin = ref.with_compiled_step(backend=inductor_counted, fullgraph=True, dynamic=False)
    hidden = [torch.randn(1, 8, 8 // 2**i, 16 // 2**i).contiguous(memory_format=torch.channels_last) for i in range(3)]
    context = [torch.randn(1, 8, 8 // 2**i, 16 // 2**i) for i in range(3)]
    f1, f2 = torch.randn(1, 4, 8, 16), torch.randn(1, 4, 8, 16)
    with torch.no_grad():
        preds, _ = twin(f1, f2, hidden, context, 3)
        expected, _ = ref(f1, f2, hidden, context, 3)
    assert len(frames) == 1
    for a, b in zip(preds, expected, strict=True):
        torch.testing.assert_close(a, b)


def test_compile_regions_pass_freezing_to_every_region(monkeypatch):
    """``compile_regions`` with ``compile_freezing``: each of the three regions' compiles gets
    inductor's freezing option and static shapes (the real inductor compile of a frozen graph
    is tests/test_custom_ops.py's freezing test)."""
    import twins_rt.deploy.engine as engine_mod

    seen = []
    monkeypatch.setattr(engine_mod.torch, "compile", lambda fn, **kw: seen.append((fn.__name__, kw)) or fn)
    prof = _profile(compile=True, compile_regions=True, compile_freezing=True)
    InferenceEngine(prof, model=build_model(prof, **SMALL))
    assert sorted(name for name, _ in seen) == ["decode", "encode", "step"]
    assert all(kw == {"dynamic": False, "options": {"freezing": True}} for _, kw in seen), seen


def test_compile_regions_needs_a_twins_model():
    prof = _profile(compile=True, compile_regions=True)
    with pytest.raises(ValueError, match="compile_regions = true needs a model with with_compiled_regions"):
        InferenceEngine(prof, model=torch.nn.Conv2d(3, 3, 1))


def test_profile_command_keeps_the_rows_it_finished_when_cut_short(tmp_path, monkeypatch):
    """``twins-rt profile`` rewrites its report after every row: a run stopped part-way (the
    device scripts' time limits; a compiled shape takes minutes) keeps what it measured."""
    import twins_rt.deploy.report as report

    real = report.measure_profile
    calls = []

    def measure_then_stop(prof, **kw):
        calls.append(prof.name)
        if len(calls) == 2:
            raise KeyboardInterrupt  # what a timeout's SIGINT / a taken-back machine looks like here
        return real(prof, model_overrides=SMALL_OVERRIDES, **{k: v for k, v in kw.items() if k != "model_overrides"})

    SMALL_OVERRIDES = {k: v for k, v in SMALL.items() if k != "backbone"} | {"backbone": "atto"}
    monkeypatch.setattr(report, "measure_profile", measure_then_stop)
    toml = tmp_path / "p.toml"
    toml.write_text(_profile(name="cut").to_toml())
    # the CLI answers Ctrl-C with one line and exit code 130
    assert main(["profile", str(toml), "--batch-sizes", "2", "--warmup", "0", "--runs", "2",
                 "--out", str(tmp_path / "o")]) == 130
    rows = json.loads((tmp_path / "o" / "profile.json").read_text())
    assert [r["profile"] for r in rows] == ["cut"] and rows[0]["fps"] > 0 and not rows[0]["error"]
    assert rows[0]["first_call_s"] > 0  # the untimed first call (compile / capture on a GPU) is reported
    md = (tmp_path / "o" / "profile.md").read_text()
    assert "| cut |" in md and "| first call s (peak MB) |" in md
    assert not list((tmp_path / "o").glob("*.part*"))


@pytest.mark.parametrize("flag", [True, False])
def test_cudnn_benchmark_is_scoped_to_the_engines_cuda_calls(flag):
    """``cudnn_benchmark`` sets ``torch.backends.cudnn.benchmark`` inside a CUDA engine's
    contexts and restores it after (the flag is process-wide); the fp32 reference's strict
    fp32 context keeps it. The context is entered with the device switched to CUDA by hand
    (no GPU here: these contexts only set flags)."""
    cudnn = torch.backends.cudnn
    prof = _profile(cudnn_benchmark=flag)
    eng = _engine(prof)
    saved = cudnn.benchmark, cudnn.benchmark_limit
    try:
        cudnn.benchmark, cudnn.benchmark_limit = not flag, 3  # the opposite, and a non-default limit
        eng.device = torch.device("cuda")
        with eng._context():
            assert cudnn.benchmark is flag and cudnn.benchmark_limit == 3  # nothing else reset
            assert cudnn.allow_tf32 is False  # fp32: strict, with the benchmark flag kept
        assert cudnn.benchmark is (not flag)
        eng.device = torch.device("cpu")
        with eng._context():
            assert cudnn.benchmark is (not flag)  # no effect on the CPU
    finally:
        cudnn.benchmark, cudnn.benchmark_limit = saved


def test_profiler_breakdown_runs_a_profile_at_another_batch(tmp_path):
    """benchmarks/profiler_breakdown.py (a step of benchmarks/gpu_fastpath.sh): the table comes
    out, at the batch asked for; a bad --batch is refused."""
    from _bench import load_benchmark

    mod = load_benchmark("profiler_breakdown")
    toml = tmp_path / "p.toml"
    toml.write_text(_profile(name="bd", size=(64, 32)).to_toml())
    out = tmp_path / "bd.txt"
    assert mod.main([str(toml), "--calls", "1", "--batch", "2", "--out", str(out)]) == 0
    text = out.read_text()
    assert text.startswith("profile bd batch 2 ") and "CPU operators, self time" in text
    assert "| convolutions | " in text and "`aten::" in text  # the families and the largest operators
    with pytest.raises(SystemExit):
        mod.main([str(toml), "--batch", "0", "--out", str(out)])


def test_compile_time_script(tmp_path, monkeypatch, capsys):
    """``benchmarks/compile_time.py``: the measured child (in-process here, dynamo's ``eager``
    backend for speed) reports the first call, the steady time, the graph count and the
    difference against eager for each scope; a failing child is a row with its error, and the
    table shows both."""
    from _bench import load_benchmark

    ct = load_benchmark("compile_time")
    toml = tmp_path / "p.toml"
    toml.write_text(_profile(name="ct", iters=3).to_toml())
    real_compile = torch.compile
    monkeypatch.setattr(torch, "compile", lambda fn, **kw: real_compile(fn, backend="eager", **kw))
    import twins_rt.deploy as deploy

    real_build = deploy.InferenceEngine
    monkeypatch.setattr(deploy, "InferenceEngine", lambda prof: real_build(prof, model_overrides=SMALL))
    rows = []
    for scope in ct.SCOPES:
        torch._dynamo.reset()
        torch._dynamo.utils.counters.clear()  # (a fresh process in the script)
        assert ct.child(str(toml), scope, {}, 2) == 0
        line = next(ln for ln in capsys.readouterr().out.splitlines() if ln.startswith(ct.RESULT))
        rows.append(dict(json.loads(line[len(ct.RESULT):]), process_s=1.0))
    model, regions = rows
    assert model["graphs"] == 1 and regions["graphs"] == 3  # encode, one step for 3 iterations, decode
    assert all(r["max_abs_diff"] < 1e-4 and r["first_call_s"] > 0 and r["steady_ms"] > 0 for r in rows), rows
    failed = ct.measure(str(tmp_path / "missing.toml"), "model", {}, 1, 120)
    assert "error" in failed and failed["error"].startswith("rc 1")
    md = ct.to_markdown(rows + [failed])
    assert "| model | " in md and "| regions | " in md and "does not exist" in md
    with pytest.raises(SystemExit):
        ct.main([str(toml), "--scopes", "all"])
    assert "--scopes: expected names from" in capsys.readouterr().err


def test_profile_memory_is_the_footprint_after_the_runs_and_the_first_calls_peak_beside_it(monkeypatch):
    """Decision D-40, traced with a fake engine (on the CPU both numbers are None): the first
    call's peak (compile, cuDNN's search, the capture) is read right after it, its spare cache
    is released, and the footprint (what torch holds, the graph's pool included) is read after
    the timed runs."""
    import twins_rt.deploy.report as report_mod

    events = []

    class Engine:
        def __init__(self, profile, **kw):
            self.model = torch.nn.Linear(2, 2)

        def example_inputs(self):
            return torch.zeros(1), torch.zeros(1)

        def __call__(self, t, s):
            events.append("call")

    monkeypatch.setattr(report_mod, "InferenceEngine", Engine)
    monkeypatch.setattr(report_mod, "reset_peak", lambda dev: events.append("reset"))
    monkeypatch.setattr(report_mod, "read_peak_mb", lambda dev: events.append("peak") or 456.0)
    monkeypatch.setattr(report_mod, "release_spare", lambda dev: events.append("release"))
    monkeypatch.setattr(report_mod, "read_footprint_mb", lambda dev: events.append("footprint") or 123.0)
    row = report_mod.measure_profile(_profile(), device="cpu", warmup=1, runs=2, max_seconds=0.0)
    assert events[:4] == ["reset", "call", "peak", "release"] and events[-1] == "footprint", events
    assert events.count("call") >= 4 and "call" not in events[events.index("footprint"):], events
    assert row.peak_memory_mb == 123.0 and row.first_call_peak_mb == 456.0 and not row.error
