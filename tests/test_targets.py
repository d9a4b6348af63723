"""benchmarks/targets.py: the fast-path and kernel targets read from a results folder (written here in
the formats bench_ops.py, twins-rt profile and twins-rt tune write)."""

from __future__ import annotations

import json

import pytest

from _bench import load_benchmark

targets = load_benchmark("targets")


def _t(ms):
    return {"median_ms": ms, "p10_ms": ms, "p90_ms": ms, "p99_ms": ms, "mean_ms": ms, "runs": 20}


def _row(group, case, variant, fwd, fwd_bwd=None, graph=None, peak=None, fraction=None, error="", graph_bwd=None):
    extra = {"fwd_graph": _t(graph)} if graph else {}
    if graph_bwd:
        extra["fwd_bwd_graph"] = _t(graph_bwd)
    return {"group": group, "case": case, "variant": variant, "fwd": _t(fwd), "fwd_bwd": fwd_bwd and _t(fwd_bwd),
            "peak_fwd_mb": peak, "fraction_of_limit": fraction, "error": error, "extra": extra}


def _profile(name, backbone, batch, fps, role="profile", error="", size=(640, 320), iters=12, twin_of=""):
    return {"profile": name, "role": role, "backbone": backbone, "batch": batch, "fps": fps, "error": error,
            "size": list(size), "iters": iters, "geometry": "stereo", "parsing": "semantic", "twin_of": twin_of}


def test_targets_read_every_result_kind(tmp_path):
    s = ("corr_lookup_fused", "stereo-640x320-C96-L3-r4")
    rows = [_row(*s, "reference", 1.0, 3.0, graph=0.8, peak=20.0, graph_bwd=1.6),
            _row(*s, "warp", 0.2, 1.0, graph=0.1, peak=4.0, graph_bwd=1.3),
            _row("corr_volume", "stereo-640x320-C96", "torch.matmul", 0.04, graph=0.03),
            _row("corr_volume", "stereo-640x320-C96", "warp", 0.25, graph=0.036),
            _row("linear_attention", "N12800-C96", "reference", 0.2, error=""),
            _row("linear_attention", "N12800-C96", "warp", 0.1, fraction=0.31, error="RuntimeError: x"),
            _row("corr_volume", "stereo-640x320-C96-fp16", "torch.matmul", 0.02),
            _row("corr_volume", "stereo-640x320-C96-fp16", "warp", 0.05),
            _row("pairwise_sqdiff_linear", "K22-O64-640x320-fp16", "reference", 1.2, 2.0),
            _row("pairwise_sqdiff_linear", "K22-O64-640x320-fp16", "warp", 0.2, 0.1)]
    (tmp_path / "ops").mkdir()
    (tmp_path / "ops" / "ops.json").write_text(json.dumps({"meta": {}, "rows": rows}))
    (tmp_path / "p1").mkdir()
    (tmp_path / "p1" / "profile.json").write_text(json.dumps([
        _profile("tiny-compile", "tiny", 1, 104.0), _profile("tiny@fp32", "tiny", 1, 200.0, role="reference"),
        _profile("tiny@320x160", "tiny", 1, 180.0, role="sweep", size=(320, 160)),
        _profile("tiny@6it", "tiny", 1, 190.0, iters=6),
        _profile("tiny-compile@b8", "tiny", 8, 310.0), _profile("large", "large", 1, float("nan"), error="OOM"),
        # the torch-only twin is faster here: its FPS is not the runtime's, only the ratio's
        _profile("tiny-compile@torch-compiled", "tiny", 1, 130.0, role="twin", twin_of="tiny-compile"),
        # a slower profile nearer its (slower) twin: the fastest profile's ratio is the one reported
        _profile("tiny-regions", "tiny", 1, 60.0), _profile("tiny-regions@torch-compiled", "tiny", 1, 61.0, role="twin",
                                                           twin_of="tiny-regions")]))
    (tmp_path / "tune-x-tuned.json").write_text(json.dumps({"speedup": 4.2}))
    (tmp_path / "tune-x-trials.json").write_text(json.dumps([{"knob": "start"}]))
    text = targets.report(tmp_path)
    line = {ln.split(" | ")[1]: ln for ln in text.splitlines() if ln.startswith(("| 9 ", "| 10 ", "| 29 "))}
    # neither the reference row nor the twin's
    assert "| 104 | missed (69% of the target) |" in line["TwInS-Tiny 640x320 batch 1, FPS"]
    assert "| 0.8 | missed (67% of the target) |" in line["TwInS-Tiny batch 1 / its torch-only compiled twin, FPS ratio"]
    assert "not measured" in line["TwInS-Tiny batch 8 / its torch-only compiled twin, FPS ratio"]
    assert "| 310 | met |" in line["TwInS-Tiny 640x320 batch 8, img/s"]
    assert "not measured" in line["TwInS-Large 640x320 batch 1, FPS"]  # its only row failed
    assert "| 4.2 | met |" in line["tuned profile over fp32 eager"]
    assert "| 5 | met |" in line["fused stereo lookup speed-up fwd, eager"]
    assert "| 8 | met |" in line["fused stereo lookup speed-up fwd, graph replay"]
    assert "| 3 | met |" in line["fused stereo lookup speed-up fwd+bwd, eager"]
    assert "| 0.2 | met |" in line["fused stereo lookup peak memory / reference"]
    assert "| 0.4 | met |" in line["fused stereo lookup backward / reference backward, eager"]  # (1.0-0.2)/(3.0-1.0)
    # graph replay: forward + backward 1.6 / 1.3, the backward alone (1.3-0.1)/(1.6-0.8)
    assert "| 1.23 | missed (62% of the target) |" in line["fused stereo lookup speed-up fwd+bwd, graph replay"]
    assert "| 1.5 | met |" in line["fused stereo lookup backward / reference backward, graph replay"]
    assert "not measured" in line["corr_volume backward / reference backward, graph replay"]
    assert "| 6.25 | missed (24% of the target) |" in line["corr_volume float32 time / torch.matmul, eager"]
    assert "| 1.2 | met |" in line["corr_volume float32 time / torch.matmul, graph replay"]  # 0.036/0.03
    assert "not measured" in line["linear_attention N12800 C96 speed-up fwd, eager"]  # the Warp row failed
    assert "| 0.4 | missed (80% of the target) |" in line["corr_volume float16 rate / cuBLAS float16, eager"]  # 0.02/0.05
    assert "not measured" in line["corr_volume float16 rate / cuBLAS float16, graph replay"]  # no graph rows
    assert "| 6 | met |" in line["pairwise_sqdiff_linear K22 float16 speed-up fwd, eager"]
    # a backward timed below zero (fwd+bwd under fwd: noise) is not a measurement
    assert targets.Ops([_row("g", "c", "warp", 0.3, 0.2)], "-").ms(("g", "c"), "warp", "bwd") is None
    assert text.rstrip().endswith("not measured.")


def test_main_writes_targets_md_and_refuses_a_file(tmp_path):
    (tmp_path / "ops").mkdir()
    (tmp_path / "ops" / "ops.json").write_text(json.dumps({"meta": {}, "rows": []}))
    assert targets.main([str(tmp_path)]) == 0
    assert (tmp_path / "targets.md").read_text().startswith("# Fast-path and kernel targets")
    with pytest.raises(SystemExit):
        targets.main([str(tmp_path / "ops" / "ops.json")])


def test_first_output_targets_take_each_warm_modes_fastest_successful_row(tmp_path):
    """Issue 29's first-output target (<= 15 s from process start) per way of starting from saved
    artefacts: the compile cache's and the AOT package's ``infer`` rows of every
    ``first_output.json`` (failed rows and cold starts left out), and the fresh process of an
    ``aoti.json`` that did not fail."""
    for name, rows in (("a", [{"mode": "cold", "rc": 0, "wall_s": 9.0}, {"mode": "warm", "rc": 0, "wall_s": 31.3},
                              {"mode": "aot-warm", "rc": 1, "wall_s": 2.0}]),
                       ("b", [{"mode": "warm", "rc": 0, "wall_s": 20.0}, {"mode": "aot-warm", "rc": 0, "wall_s": 12.5}])):
        (tmp_path / name).mkdir()
        (tmp_path / name / "first_output.json").write_text(json.dumps({"target_s": 15.0, "rows": rows}))
    (tmp_path / "aoti").mkdir()
    (tmp_path / "aoti" / "aoti.json").write_text(json.dumps({"fresh_wall_s": 51.0}))
    (tmp_path / "aoti2").mkdir()
    (tmp_path / "aoti2" / "aoti.json").write_text(json.dumps({"fresh_wall_s": 1.0, "failed": "fresh process"}))
    got = {t.what: t for t in targets.first_output_targets(tmp_path)}
    warm, aot, fresh = (got[f"process start -> first output, {how}, s"] for how in (
        "compile cache (`infer`)", "AOT package (`infer`)", "AOT package (a fresh process loading it)"))
    assert (warm.value, warm.met, warm.source) == (20.0, False, "b/first_output.json: warm")
    assert (aot.value, aot.met, aot.source) == (12.5, True, "b/first_output.json: aot-warm")
    assert (fresh.value, fresh.met) == (51.0, False)
    assert all(t.value is None for t in targets.first_output_targets(tmp_path / "a" / "nothing-here"))


def test_kernel_targets_read_the_default_kernels_table_before_an_opt_in_ones(tmp_path):
    """Without the full op table (``ops``), the kernel targets come from ``ops-defaults``, not from
    an opt-in kernel's table that sorts first."""
    case = ("depthwise_conv2d", "convnext-t-s1-640x320-N2")
    for folder, warp_ms in (("ops-attention-simt", 9.0), ("ops-defaults", 0.5)):
        (tmp_path / folder).mkdir()
        rows = [_row(*case, "reference", 1.0, 3.0), _row(*case, "warp", warp_ms, warp_ms + 1.0)]
        (tmp_path / folder / "ops.json").write_text(json.dumps({"meta": {}, "rows": rows}))
    text = targets.report(tmp_path)
    line = next(ln for ln in text.splitlines() if "depthwise_conv2d float32 backward / reference backward, eager" in ln)
    assert "| 0.5 | met | ops-defaults/ops.json |" in line, line  # (1.5 - 0.5) / (3.0 - 1.0)
