"""``twins-rt profile``'s torch-only twin and breakdown (twins_rt/deploy/report.py, breakdown.py):
the twin is the profile with every op on torch, compiled and graphed; the outputs of both are
compared on the same weights and inputs; the breakdown groups what ran by family."""

from __future__ import annotations

import dataclasses
import json
import math

import pytest
import torch

from twins_rt.cli import main
from twins_rt.deploy import DeployProfile
from twins_rt.deploy.breakdown import FAMILIES, OTHER, family_of, side_by_side, summarise, top_table
from twins_rt.deploy.report import TWIN_TARGET, compare_outputs, twin_of, twin_table
from twins_rt.ops import OPS


def _profile(**kw) -> DeployProfile:
    base = dict(name="p", backbone="tiny", size=(128, 64), iters=2, device="cpu", precision="bf16", num_classes=3,
                backends={"corr_volume": "warp"}, fused_lookup=False, channels_last=True, compile_regions=True,
                compile=True, kernels={"recorded_launches": False})
    base.update(kw)
    return DeployProfile(**base)


@pytest.mark.parametrize("device_type", ["cuda", "cpu"])
@pytest.mark.parametrize("compiled", [True, False])
def test_twin_is_the_profile_on_torch_compiled(device_type, compiled):
    p = _profile()
    t = twin_of(p, device_type=device_type, compiled=compiled)
    assert t.backends == {op: "torch" for op in OPS}
    # the profile compiles regions: so does its twin (when compiled); freezing is never the twin's
    assert t.compile is compiled and t.compile_regions is compiled and not t.compile_freezing
    whole = twin_of(p.replace(compile_regions=False, compile_freezing=True), device_type=device_type,
                    compiled=compiled)
    assert whole.compile is compiled and not whole.compile_regions and not whole.compile_freezing
    assert t.cuda_graph is (device_type == "cuda") and t.kernels == {}
    # everything that is the model's or the input's stays as the profile has it
    for field in ("backbone", "size", "batch", "iters", "precision", "fused_lookup", "channels_last",
                  "cudnn_benchmark", "geometry", "parsing", "num_classes"):
        assert getattr(t, field) == getattr(p, field), field
    assert t.name == f"p@torch-{'compiled' if compiled else 'eager'}"


def test_compare_outputs_names_the_largest_difference_of_each_output():
    a = {"geometry": [torch.zeros(1, 1, 4, 4), torch.zeros(1, 1, 4, 4)], "uncertainty": torch.ones(2, 3),
         "labels": torch.tensor([1, 2, 3, 4]), "meta": "not a tensor", "only_a": torch.ones(1)}
    b = {"geometry": [torch.full((1, 1, 4, 4), 0.5), torch.zeros(1, 1, 4, 4)], "uncertainty": torch.ones(2, 3),
         "labels": torch.tensor([1, 2, 0, 4]), "meta": "not a tensor"}
    b["geometry"][1][0, 0, 1, 2] = -0.25
    b["uncertainty"][1, 1] = 1.125
    d = compare_outputs(a, b)
    assert d == {"geometry": 0.5, "geometry[final]": 0.25, "labels": 0.25, "uncertainty": 0.125}


def test_compare_outputs_non_finite():
    nan, inf = float("nan"), float("inf")
    x = torch.tensor([nan, inf, 1.0])
    assert compare_outputs({"o": x}, {"o": x.clone()}) == {"o": 0.0}  # non-finite in both at the same place
    assert compare_outputs({"o": x}, {"o": torch.tensor([0.0, inf, 1.0])}) == {"o": math.inf}
    assert compare_outputs({"o": x}, {"o": torch.tensor([nan, -inf, 1.0])}) == {"o": math.inf}
    with pytest.raises(ValueError, match="output 'o': shapes differ"):
        compare_outputs({"o": torch.zeros(2)}, {"o": torch.zeros(3)})


@pytest.mark.parametrize("name, family", [
    ("void cudnn::ops::nchwToNhwcKernel<__half, __half, float, false, true>", "layout transposes"),
    ("sm90_xmma_fprop_implicit_gemm_f16f16_f16f32_f32_nhwckrsc_nhwc_tilesize128x128", "convolutions"),
    ("triton_poi_fused_add_convolution_0", "triton (inductor)"),
    ("void at::native::vectorized_elementwise_kernel<4, at::native::clamp_min_kernel_cuda>", "elementwise"),
    ("void at::native::reduce_kernel<512, 1, at::native::ReduceOp<float, MaxNanFunctor<float>>>", "reductions"),
    ("void at::native::unrolled_elementwise_kernel<at::native::direct_copy_kernel_cuda>", "casts / copies"),
    ("void at::native::(anonymous namespace)::CatArrayBatchedCopy<float, unsigned int, 4, 64, 64>", "concatenation"),
    ("corr_lookup_fused_tile_forward_cuda_kernel_forward", "twins_rt kernels"),
    ("twins_rt::corr_volume", "twins_rt kernels"),
    ("nvjet_hsh_256x128_64x4_1x2_h_bz_coopA_NTT", "matmul / GEMM"),
    ("aten::mkldnn_convolution", "convolutions"),
    ("aten::upsample_bilinear2d", "upsampling"),
    ("aten::grid_sampler_2d", "grid_sample"),
    ("aten::native_layer_norm", "normalisation"),
    ("aten::_softmax", "softmax"),
    ("aten::something_new", OTHER),
])
def test_family_of_real_kernel_and_operator_names(name, family):
    assert family_of(name) == family
    assert family == OTHER or family in dict(FAMILIES)


def test_summarise_per_forward_by_family_and_name():
    rows = [("aten::mkldnn_convolution", 3000.0, 6), ("aten::addmm", 1500.0, 30), ("aten::mkldnn_convolution", 600.0, 3),
            ("aten::add", 300.0, 9), ("aten::empty", 0.0, 12)]
    b = summarise(rows, calls=3, what="CPU operators, self time", top=2)
    assert b.total_ms == pytest.approx(1.8)
    assert b.families == (("convolutions", pytest.approx(1.2)), ("matmul / GEMM", pytest.approx(0.5)),
                          ("elementwise", pytest.approx(0.1)))
    assert [(r.name, r.count) for r in b.top] == [("aten::mkldnn_convolution", 3), ("aten::addmm", 10)]
    d = b.to_dict()
    assert "| convolutions | 1.200 | 1.200 |" in side_by_side({"a": d, "b": d})
    assert "| `aten::addmm` | matmul / GEMM | 0.500 | 10 |" in top_table(d)
    shown = top_table(d, rows=1)  # the report keeps more rows than its table shows
    assert "mkldnn_convolution" in shown and "aten::addmm" not in shown
    with pytest.raises(ValueError, match="calls must be >= 1"):
        summarise(rows, calls=0, what="x")


def test_twin_table_ratio_and_target():
    from twins_rt.deploy.report import ProfileResult

    def row(name, role, ms, **kw):
        return ProfileResult(profile=name, role=role, backbone="tiny", geometry="stereo", parsing="semantic",
                             size=(640, 320), batch=1, iters=12, precision="fp16", cuda_graph=True, compile=True,
                             compile_freezing=False, compile_regions=False, fused_lookup=False, channels_last=False,
                             cudnn_benchmark=True, backends={}, device="NVIDIA H100", params_m=1.0, median_ms=ms,
                             p90_ms=ms, p99_ms=ms, fps=1000 / ms, peak_memory_mb=None, runs=3, **kw)

    rows = [row("fast", "profile", 5.0), row("fast@torch-compiled", "twin", 7.5, twin_of="fast",
                                               max_abs_diff={"geometry[final]": 1e-3}),
            row("slow", "profile", 10.0), row("slow@torch-compiled", "twin", 11.0, twin_of="slow")]
    md = twin_table(rows)
    assert f"target: the profile {TWIN_TARGET}x faster" in md
    assert "| fast | 1 | fast@torch-compiled | 5.00 | 7.50 | 1.50x | met | geometry[final] 0.001 |" in md
    assert "| slow | 1 | slow@torch-compiled | 10.00 | 11.00 | 1.10x | missed | - |" in md
    assert twin_table(rows[::2]) == ""


def test_profile_command_times_the_twin_and_writes_the_breakdown(tmp_path):
    """On the CPU with --twin eager (a CPU compile of the whole model takes minutes): the Warp
    kernels against every op on torch, on the same weights and inputs."""
    out = tmp_path / "prof"
    assert main(["profile", "--backbones", "atto", "--size", "64x32", "--iters", "2", "--device", "cpu",
                 "--backend", "warp", "--runs", "1", "--warmup", "0", "--twin", "eager", "--no-reference",
                 "--breakdown-calls", "1", "--out", str(out)]) == 0
    rows = json.loads((out / "profile.json").read_text())
    assert [r["role"] for r in rows] == ["profile", "twin"]
    prof, twin = rows
    assert twin["twin_of"] == prof["profile"] and set(twin["backends"].values()) == {"torch"}
    assert set(prof["backends"].values()) == {"warp"}
    diff = twin["max_abs_diff"]
    assert {"geometry", "geometry[final]", "uncertainty", "pred_logits", "pred_masks"} <= set(diff)
    assert all(0 <= v < 1e-3 for v in diff.values()), diff  # fp32 kernels against the reference ops
    assert 0 < diff["geometry"], diff  # the two really ran different kernels
    for r in rows:
        assert r["breakdown"]["calls"] == 1 and r["breakdown"]["total_ms"] > 0
        assert "convolutions" in dict(r["breakdown"]["families"])
    assert "twins_rt kernels" in dict(prof["breakdown"]["families"])  # the Warp kernels, named
    assert "twins_rt kernels" not in dict(twin["breakdown"]["families"])
    assert "Against the torch-only twin" in (out / "profile.md").read_text()
    split = (out / "profile-breakdown.md").read_text()
    assert f"## {prof['profile']} vs {twin['profile']}" in split and "| **total** |" in split


def test_profile_without_a_twin_on_the_cpu_by_default(tmp_path):
    out = tmp_path / "prof"
    assert main(["profile", "--backbones", "atto", "--size", "64x32", "--iters", "2", "--device", "cpu",
                 "--runs", "1", "--warmup", "0", "--out", str(out)]) == 0
    rows = json.loads((out / "profile.json").read_text())
    assert [r["role"] for r in rows] == ["profile"] and rows[0]["breakdown"] is None
    assert not (out / "profile-breakdown.md").exists()


def test_throughput_mode_reports_images_per_second_per_batch(tmp_path):
    """--throughput 1,3: each profile and its twin at both batch sizes, in a table and a plot."""
    out = tmp_path / "prof"
    assert main(["profile", "--backbones", "atto", "--size", "64x32", "--iters", "2", "--device", "cpu",
                 "--runs", "1", "--warmup", "0", "--twin", "eager", "--breakdown-calls", "0", "--throughput", "1,3",
                 "--out", str(out)]) == 0
    rows = json.loads((out / "profile.json").read_text())
    assert [(r["role"], r["batch"]) for r in rows] == [("profile", 1), ("twin", 1), ("sweep", 3), ("twin", 3)]
    assert rows[3]["twin_of"] == rows[2]["profile"] and all(r["breakdown"] is None for r in rows)
    md = (out / "profile.md").read_text()
    table = md[md.index("Throughput against batch size:"):]
    for r in rows:
        label = "atto-64x32-fp32" + ("@torch-eager" if r["role"] == "twin" else "")
        assert f"| {label} 64x32 | {r['batch']} | {r['median_ms']:.2f} | {r['fps']:.1f} | - |" in table, table
    assert (out / "profile.png").stat().st_size > 0


def test_plot_panels_follow_the_rows(tmp_path, monkeypatch):
    """The backbones panel takes GPU rows at 640x320 against the paper's FPS; the throughput
    panel a profile at two batch sizes or more; neither appears without its rows."""
    from twins_rt.deploy import report
    from twins_rt.deploy.report import ProfileResult

    def row(name, role, backbone="tiny", batch=1, device="NVIDIA H100 80GB HBM3", **kw):
        return ProfileResult(profile=name, role=role, backbone=backbone, geometry="stereo", parsing="semantic",
                             size=(640, 320), batch=batch, iters=12, precision="fp16", cuda_graph=True, compile=False,
                             compile_freezing=False, compile_regions=False, fused_lookup=False, channels_last=False,
                             cudnn_benchmark=True, backends={}, device=device, params_m=1.0, median_ms=10.0 * batch,
                             p90_ms=10.0, p99_ms=10.0, fps=100.0, peak_memory_mb=500.0, runs=3, paper_fps=22.0, **kw)

    gpu = [row("t", "profile"), row("s", "profile", backbone="small"), row("t@b4", "sweep", batch=4, sweep_of="t"),
           row("t@torch-compiled", "twin", twin_of="t"), row("t@b4@torch-compiled", "twin", batch=4, twin_of="t@b4")]
    assert [r.backbone for r in report._paper_rows(gpu)] == ["tiny", "small"]
    curves = report._batch_curves(gpu)
    assert {k: [r.batch for r in v] for k, v in curves.items()} == {"t 640x320": [1, 4],
                                                                   "t@torch-compiled 640x320": [1, 4]}
    cpu = [dataclasses.replace(r, device="cpu (x86_64, 2 threads)") for r in gpu[:2]]
    assert report._paper_rows(cpu) == [] and report._batch_curves(cpu) == {}
    assert report._paper_rows(gpu[:1]) == []  # one backbone: nothing to set beside the paper
    panels = []
    import matplotlib.pyplot as plt

    real = plt.subplots
    monkeypatch.setattr(plt, "subplots", lambda rows, cols, **kw: (panels.append(cols), real(rows, cols, **kw))[1])
    report.plot(gpu, tmp_path / "gpu.png")
    report.plot(cpu, tmp_path / "cpu.png")
    assert panels == [3, 1] and (tmp_path / "gpu.png").stat().st_size > 0


def test_backbones_can_be_compiled(monkeypatch, tmp_path):
    """--compile (with --cuda-graph: the fast path the backbones table is about) reaches every
    backbone's profile; the run itself is stopped before it compiles anything on the CPU."""
    from twins_rt.deploy import report

    seen = []

    def stop(profiles, **kwargs):
        seen.extend(profiles)
        raise SystemExit(0)

    monkeypatch.setattr(report, "profile_deployments", stop)
    with pytest.raises(SystemExit):
        main(["profile", "--backbones", "atto,femto", "--size", "64x32", "--iters", "2", "--device", "cpu",
              "--compile", "--precision", "bf16", "--no-reference", "--out", str(tmp_path)])
    assert [(p.name, p.compile, p.precision) for p in seen] == [("atto-64x32-bf16-compile", True, "bf16"),
                                                                ("femto-64x32-bf16-compile", True, "bf16")]
