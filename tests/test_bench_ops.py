"""``benchmarks/bench_ops.py`` and ``benchmarks/ncu_ops.py`` pieces that run without CUDA: the
OpenCL kernel / staging split and its table, the CUDA-graph table, the ncu CSV summary (the
benchmarks themselves need a GPU)."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest
import torch

from _bench import load_benchmark, script_env
from twins_rt import ops
from twins_rt.deploy.timing import Latency

ROOT = Path(__file__).resolve().parents[1]


def _bench_ops():
    return load_benchmark("bench_ops")


@pytest.fixture(scope="module")
def bench():
    return _bench_ops()


def _lat(ms: float) -> Latency:
    return Latency(median_ms=ms, p10_ms=ms, p90_ms=ms, p99_ms=ms, mean_ms=ms, runs=20)


@pytest.mark.opencl
def test_opencl_split_times_kernels_and_staging(bench):
    f1 = torch.randn(1, 8, 5, 7, requires_grad=True)
    f2 = torch.randn(1, 8, 5, 7, requires_grad=True)
    fwd = lambda: ops.corr_volume(f1, f2, mode="stereo", backend="opencl")  # noqa: E731
    grad = torch.randn_like(fwd())

    def step():
        torch.autograd.backward(fwd(), grad)

    t = bench.opencl_split(fwd, step, repeat=2)
    assert set(t) == {f"{p}_{k}_ms" for p in ("fwd", "fwd_bwd") for k in ("kernel", "transfer", "wall")}
    assert 0 < t["fwd_kernel_ms"] <= t["fwd_wall_ms"] and t["fwd_bwd_kernel_ms"] > t["fwd_kernel_ms"]
    assert t["fwd_transfer_ms"] == 0 and t["fwd_bwd_transfer_ms"] == 0  # PoCL on the CPU: zero-copy
    assert "fwd_bwd_kernel_ms" not in bench.opencl_split(fwd, repeat=1)


def test_opencl_table_compares_kernel_time_with_reference_and_warp(bench):
    rows = [bench.Row("corr_volume", "c1", "reference", fwd=_lat(1.0)),
            bench.Row("corr_volume", "c1", "warp", fwd=_lat(0.5)),
            bench.Row("corr_volume", "c1", "opencl", fwd=_lat(4.0),
                      extra={"fwd_kernel_ms": 0.25, "fwd_transfer_ms": 3.5, "fwd_wall_ms": 4.1})]
    md = bench.to_markdown(rows, {"device": "test", "torch": torch.__version__, "limits": {}, "opencl_device": "GPU-X"})
    assert "OpenCL device: GPU-X." in md
    line = next(x for x in md.splitlines() if x.startswith("| corr_volume | c1 | 0.250"))
    cells = [c.strip() for c in line.strip("|").split("|")]
    assert cells[3] == "3.500" and cells[4] == "4.100" and cells[5] == "-"
    assert cells[7] == "4.00x" and cells[8] == "2.00x"  # 1.0 / 0.25 and 0.5 / 0.25
    assert "kernel time beside the host staging" in md
    assert "kernel time beside" not in bench.to_markdown(rows[:2], {"device": "t", "torch": "-", "limits": {}})


def test_graph_table_gives_host_share_and_speed_up_over_the_reference_graph(bench):
    from dataclasses import asdict

    rows = [bench.Row("corr_lookup_fused", "c1", "reference", fwd=_lat(1.0), extra={"fwd_graph": asdict(_lat(0.8))}),
            bench.Row("corr_lookup_fused", "c1", "warp", fwd=_lat(0.5), extra={"fwd_graph": asdict(_lat(0.1))}),
            bench.Row("corr_lookup_fused", "c1", "torch", fwd=_lat(4.0),
                      extra={"fwd_graph_error": "RuntimeError: capture failed"}),
            bench.Row("corr_lookup_fused", "c1", "opencl", fwd=_lat(6.0))]
    md = bench.to_markdown(rows, {"device": "test", "torch": torch.__version__, "limits": {}})
    table = md.split("## CUDA-graph replay", 1)[1]
    lines = [ln for ln in table.splitlines() if ln.startswith("| corr_lookup_fused")]
    assert lines[0].startswith("| corr_lookup_fused | c1 | reference | 0.800 | 1.000 (1.000-1.000) | 20 % | 1.00x |")
    assert lines[1].startswith("| corr_lookup_fused | c1 | warp | 0.100 | 0.500 (0.500-0.500) | 80 % | 8.00x |")
    assert "| - | RuntimeError: capture failed |" in lines[2]
    assert len(lines) == 3  # the host-staged OpenCL row has no graph time
    assert "## CUDA-graph replay" not in bench.to_markdown(rows[3:], {"device": "t", "torch": "", "limits": {}})


def test_graph_table_gives_forward_backward_replay_beside_eager(bench):
    from dataclasses import asdict

    rows = [bench.Row("linear_attention", "c1", "reference", fwd=_lat(1.0), fwd_bwd=_lat(3.0),
                      extra={"fwd_graph": asdict(_lat(0.8)), "fwd_bwd_graph": asdict(_lat(2.0))}),
            bench.Row("linear_attention", "c1", "warp", fwd=_lat(0.5), fwd_bwd=_lat(2.5),
                      extra={"fwd_graph": asdict(_lat(0.4)), "fwd_bwd_graph": asdict(_lat(0.5))}),
            bench.Row("linear_attention", "c1", "torch", fwd=_lat(1.0), fwd_bwd=_lat(3.0),
                      extra={"fwd_graph": asdict(_lat(0.8)), "fwd_bwd_graph_error": "RuntimeError: no"})]
    md = bench.to_markdown(rows, {"device": "test", "torch": torch.__version__, "limits": {}})
    lines = [ln for ln in md.split("## CUDA-graph replay", 1)[1].splitlines() if ln.startswith("| linear_attention")]
    assert lines[0].endswith("| 2.000 | 3.000 (3.000-3.000) | 1.00x |")
    assert lines[1].endswith("| 0.500 | 2.500 (2.500-2.500) | 4.00x |")  # 2.0 / 0.5
    assert lines[2].endswith("| - | 3.000 (3.000-3.000) | RuntimeError: no |")


@pytest.mark.parametrize("script", ["bench_ops", "op_memory", "ncu_ops"])
def test_benchmark_lookup_centres_cover_the_image_as_the_models_do(script):
    """Every lookup benchmark draws its centres from ``lookup_centres`` (through the fused
    lookup's bench cases, which every script reads), whose range per axis is the model's pixel
    grid (x over the width, y over the height), not x's range for both."""
    from twins_rt.models.geometry import IterativeRefinement
    from twins_rt.ops._cases import lookup_centres
    from twins_rt.ops._spec import bench_cases

    src = (ROOT / "benchmarks" / f"{script}.py").read_text()
    assert "torch.rand(" not in src and "torch.randn(1" not in src  # no inputs drawn by the script itself
    spec_src = (ROOT / "twins_rt" / "ops" / "corr_lookup_fused" / "__init__.py").read_text()
    assert "_cases.lookup_centres(" in spec_src
    h, w = 40, 96
    grid = IterativeRefinement._grid(type("R", (), {"mode": "flow"})(), torch.zeros(1, 2, h, w))
    c = lookup_centres(2, h, w, generator=torch.Generator().manual_seed(0))
    for axis in (0, 1):
        lo, hi = grid[:, axis].min().item(), grid[:, axis].max().item() + 1
        assert lo <= c[:, axis].min().item() and c[:, axis].max().item() < hi
        assert abs(c[:, axis].mean().item() - (lo + hi) / 2) < 0.05 * (hi - lo)
    with pytest.raises(ValueError, match="cdim"):
        lookup_centres(3, h, w)
    # the bench cases' centres are those: inside the image on both axes
    case = next(x for x in bench_cases("corr_lookup_fused") if x.params["mode"] == "flow")
    coords = case.build("cpu", generator=torch.Generator().manual_seed(0)).args[2]
    hh, ww = case.params["h"], case.params["w"]
    assert 0 <= coords[:, 0].min() and coords[:, 0].max() < ww and 0 <= coords[:, 1].min() and coords[:, 1].max() < hh


def test_ncu_summary_reads_the_details_csv(tmp_path):
    """``benchmarks/ncu_ops.py --summarise``: ncu's details CSV (program output before the
    header, one line per launch and metric) becomes one markdown row per launch."""
    import subprocess
    import sys

    header = ('"ID","Process ID","Process Name","Host Name","Kernel Name","Context","Stream","Block Size",'
              '"Grid Size","Device","CC","Section Name","Metric Name","Metric Unit","Metric Value"')

    def line(i, kernel, metric, unit, value):
        return (f'"{i}","7","python3","h","{kernel}","1","7","(256, 1, 1)","(50, 1, 1)","0","9.0",'
                f'"GPU Speed Of Light Throughput","{metric}","{unit}","{value}"')

    csv = "\n".join(["==PROF== Connected to process 7", "drove fused-stereo-640x320-C96", header,
                     line(0, "stereo_dots_1a2b_cuda_kernel_forward(launch_bounds_t, array_t<float>)", "Duration", "us", "61.25"),
                     line(0, "stereo_dots_1a2b_cuda_kernel_forward(launch_bounds_t, array_t<float>)", "Memory Throughput", "%", "12.40"),
                     line(0, "stereo_dots_1a2b_cuda_kernel_forward(launch_bounds_t, array_t<float>)", "Compute (SM) Throughput", "%", "48.10"),
                     line(1, "stereo_interp_cuda_kernel_forward(launch_bounds_t)", "Duration", "us", "9.80"),
                     line(1, "stereo_interp_cuda_kernel_forward(launch_bounds_t)", "DRAM Throughput", "%", "33.0"),
                     "== rc=0 [10:00:00]"])
    path = tmp_path / "ncu.csv"
    path.write_text(csv + "\n")
    out = tmp_path / "ncu.md"
    subprocess.run([sys.executable, str(ROOT / "benchmarks" / "ncu_ops.py"), "--summarise", str(path), "--out", str(out)],
                   check=True, capture_output=True, env=script_env())
    lines = out.read_text().splitlines()
    assert lines[0] == "| # | kernel | duration | compute % | memory % | DRAM % |"
    assert lines[2] == "| 0 | `stereo_dots_1a2b_cuda_kernel_forward` | 61.25 us | 48.10 % | 12.40 % | - |"
    assert lines[3] == "| 1 | `stereo_interp_cuda_kernel_forward` | 9.80 us | - | - | 33.0 % |"
    bad = tmp_path / "bad.csv"
    bad.write_text("no header here\n")
    res = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "ncu_ops.py"), "--summarise", str(bad)],
                         capture_output=True, text=True, env=script_env())
    assert res.returncode != 0 and "no ncu CSV header" in res.stderr


def test_float16_cases_build_float16_inputs_and_use_the_float16_limit(bench, monkeypatch):
    """The kernel targets in float16: ``corr_volume`` at C96 and ``pairwise_sqdiff_linear`` K22
    get float16 rows (inputs float16, the fraction taken of the float16 matmul rate)."""
    built = []

    def fake_measure(row, make, *, backward, runs):
        fwd, leaves = make()
        assert callable(fwd)
        built.append((row.group, row.case, row.variant, {t.dtype for t in leaves}))
        row.fwd = _lat(1.0)
        return row

    monkeypatch.setattr(bench, "measure", fake_measure)
    cpu = torch.device("cpu")
    limits = {"matmul_fp32_TFLOPs": 50.0, "matmul_fp16_TFLOPs": 800.0, "copy_GBps": 3000.0}
    case = next(c for c in bench.cases("corr") if c.name == "stereo-640x320-C96-fp16")
    rows = bench.bench_case(case, limits, runs=1, backends=["warp"], device=cpu)
    assert [r.case for r in rows] == ["stereo-640x320-C96-fp16"] * 3
    assert [r.variant for r in rows] == ["torch.matmul", "reference", "warp"]
    assert rows[0].fraction_of_limit == pytest.approx(2 * 80 * 160 * 160 * 96 / 1e-3 / 1e12 / 800.0)
    assert not any(r.case.endswith("-fp16")
                   for r in bench.bench_pairwise(limits, runs=1, backends=["warp"], quick=True, device=cpu))
    rows = bench.bench_pairwise(limits, runs=1, backends=["warp"], quick=False, device=cpu)
    half = [r for r in rows if r.case.endswith("-fp16")]
    assert [r.case for r in half] == ["K22-O64-640x320-fp16"] * 2 and [r.variant for r in half] == ["reference", "warp"]
    assert all(dts == {torch.float16} for g, c, v, dts in built if c.endswith("-fp16") and v != "torch.matmul")
    assert all(dts == {torch.float32} for g, c, v, dts in built if not c.endswith("-fp16") and dts)
    full = next(r for r in rows if r.case == "K22-O64-640x320")
    assert half[0].fraction_of_limit == pytest.approx(full.fraction_of_limit * 50.0 / 800.0)
    # the roofline: FLOPs at the dtype's matmul rate (or bytes at copy speed, if longer)
    assert half[0].extra["floor_ms"] == pytest.approx(max(half[0].flops / 800e12, (half[0].bytes_min or 0) / 3000e9) * 1e3)
    assert full.extra["floor_ms"] == pytest.approx(max(full.flops / 50e12, (full.bytes_min or 0) / 3000e9) * 1e3)


def test_roofline_table_gives_each_graph_replay_against_its_floor(bench):
    from dataclasses import asdict

    case = next(c for c in bench.cases("corr") if c.name == "stereo-640x320-C96-L3-r4")
    limits = {"copy_GBps": 2000.0, "matmul_fp32_TFLOPs": 50.0, "matmul_fp16_TFLOPs": 700.0}
    floor = bench.floor_ms(case, limits)
    assert floor == pytest.approx(case.bytes_min / 2000e9 * 1e3)  # a lookup: bytes, no FLOPs given
    rows = [bench.Row("corr_lookup_fused", case.name, "warp", fwd=_lat(0.5),
                      extra={"fwd_graph": asdict(_lat(10 * floor)), "floor_ms": floor}),
            bench.Row("corr_lookup_fused", case.name, "opencl", fwd=_lat(6.0), extra={"floor_ms": floor})]
    md = bench.to_markdown(rows, {"device": "test", "torch": torch.__version__, "limits": limits})
    table = md.split("## Against the roofline (graph replay)", 1)[1]
    lines = [ln for ln in table.splitlines() if ln.startswith("| corr_lookup_fused")]
    assert len(lines) == 1 and lines[0].endswith(" | 10.0x |")  # the row without a graph replay has none
    assert bench.floor_ms(bench.BenchCase("x", "y", {}, None, torch.float32), limits) is None


def test_bench_rows_keep_their_cases_order_and_variants(bench, monkeypatch):
    """The rows the groups produce: every case name and variant of the tables, in table order
    (the volume beside the lookup of its shape), from the specs' bench cases."""
    def fake_measure(row, make, *, backward, runs):
        row.fwd = _lat(1.0)
        return row

    monkeypatch.setattr(bench, "measure", fake_measure)
    limits = {"matmul_fp32_TFLOPs": 50.0, "matmul_fp16_TFLOPs": 800.0, "copy_GBps": 3000.0}
    rows = bench.bench_corr(limits, runs=1, backends=["warp"], quick=False)
    lookup = ["reference", "torch", "warp"]
    volume = ["torch.matmul", "reference", "warp"]
    expected = [("corr_lookup_fused", "stereo-640x320-C96-L3-r4", v) for v in lookup]
    expected += [("corr_volume", "stereo-640x320-C96", v) for v in volume]
    expected += [("corr_volume", "stereo-640x320-C96-fp16", v) for v in volume]
    expected += [("corr_lookup_fused", "stereo-640x320-C96-L3-r4-fp16", v) for v in lookup]
    for c in (128, 192):
        expected += [("corr_lookup_fused", f"stereo-640x320-C{c}-L3-r4", v) for v in lookup]
        expected += [("corr_volume", f"stereo-640x320-C{c}", v) for v in volume]
    for name in ("stereo-KITTI1248x384-C96-L3-r4", "flow-640x320/s8-C96-L3-r4", "flow-640x320/s4-C96-L3-r4"):
        expected += [("corr_lookup_fused", name, v) for v in lookup]
    assert [(r.group, r.case, r.variant) for r in rows] == expected
    assert [r.case for r in bench.bench_corr(limits, runs=1, backends=[], quick=True)][::2] == [
        "stereo-640x320-C96-L3-r4", "stereo-640x320-C96", "stereo-640x320-C96-fp16", "stereo-640x320-C96-L3-r4-fp16",
        "stereo-KITTI1248x384-C96-L3-r4",
        "flow-640x320/s8-C96-L3-r4", "flow-640x320/s4-C96-L3-r4"]
    assert [r.case for r in bench.bench_attention(limits, runs=1, backends=[], quick=False)] == [
        "N12800-C96", "N12800-C192", "N3200-C192", "N3200-C384", "N800-C384", "N800-C768", "N200-C768"]
    assert [r.case for r in bench.bench_pairwise(limits, runs=1, backends=[], quick=False)] == [
        "K8-O64-640x320", "K12-O64-640x320", "K22-O64-640x320", "K32-O64-640x320", "K22-O64-640x320-fp16"]
    # the quick rows: the model's K12 and the paper's K22
    assert [r.case for r in bench.bench_pairwise(limits, runs=1, backends=[], quick=True)] == [
        "K12-O64-640x320", "K22-O64-640x320"]
    # --cases: the stereo lookup rows at 640x320 alone (the volume rows beside them start otherwise)
    assert [r.case for r in bench.bench_group("corr", limits, runs=1, backends=[], quick=True,
                                              only=("stereo-640x320-C96-L3",))][::2] == [
        "stereo-640x320-C96-L3-r4", "stereo-640x320-C96-L3-r4-fp16"]
    with pytest.raises(SystemExit, match=r"--cases: \['stereo-9x9'\] start no case of \['corr'\]"):
        bench.main(["--out", "unused", "--groups", "corr", "--quick", "--cases", "stereo-640x320,stereo-9x9"])
    fused = rows[0]
    assert fused.bytes_min == (2 * 96 * 80 * 160 + 80 * 160 + 27 * 80 * 160) * 4 and fused.flops is None
    assert fused.extra["volume_MB"] == 80 * 160 * 160 * 4 / 2**20
    assert fused.achieved.endswith("GB/s (min bytes)")


def test_tables_are_written_whole_after_each_group(bench, tmp_path):
    """``write_tables`` (called after every row, by ``RowSink``): a bench_ops run cut short
    keeps the rows it finished; no half-written file is left."""
    import json

    rows = [bench.Row("corr_volume", "c1", "reference", fwd=_lat(1.0))]
    bench.write_tables(rows, {"device": "t", "torch": "-", "limits": {}}, tmp_path / "o")
    rows.append(bench.Row("linear_attention", "c2", "warp", fwd=_lat(0.5)))
    bench.write_tables(rows, {"device": "t", "torch": "-", "limits": {}}, tmp_path / "o")
    data = json.loads((tmp_path / "o" / "ops.json").read_text())
    assert [r["group"] for r in data["rows"]] == ["corr_volume", "linear_attention"]
    assert "| linear_attention | c2 | warp |" in (tmp_path / "o" / "ops.md").read_text()
    assert not list((tmp_path / "o").glob("*.part*"))


def test_a_group_cut_part_way_keeps_every_row_it_finished(bench, monkeypatch, tmp_path):
    """main's ``RowSink`` rewrites the tables after every row, so a step cut inside a group (the
    third measurement raises here, as a timeout's SIGINT would) leaves the first two on disk."""
    import json

    done = []

    def fake_measure(row, make, *, backward, runs):
        if len(done) == 2:
            raise KeyboardInterrupt
        done.append(row.variant)
        row.fwd = _lat(1.0)
        return row

    monkeypatch.setattr(bench, "measure", fake_measure)
    sink = bench.RowSink({"device": "t", "torch": "-", "limits": {}}, tmp_path / "o")
    limits = {"matmul_fp32_TFLOPs": 50.0, "matmul_fp16_TFLOPs": 800.0, "copy_GBps": 3000.0}
    with pytest.raises(KeyboardInterrupt):
        bench.bench_attention(limits, runs=1, backends=["warp", "opencl"], quick=True, rows=sink,
                              device=torch.device("cpu"))
    data = json.loads((tmp_path / "o" / "ops.json").read_text())
    assert [r["variant"] for r in data["rows"]] == done == ["reference", "warp"]


def test_ncu_ops_breakdown_lists_each_cases_kernels(monkeypatch, tmp_path):
    """``ncu_ops.py --breakdown`` (no ncu): per case, a table of what one forward + backward ran,
    written whole; an unknown case is refused naming the valid ones."""
    ncu = load_benchmark("ncu_ops")
    x = torch.randn(64, requires_grad=True)

    def step() -> None:
        x.grad = None
        (x.exp() * 2).sum().backward()

    monkeypatch.setattr(ncu, "cases", lambda device: {"toy-case": step})
    out = tmp_path / "op-kernels.md"
    assert ncu.main(["--breakdown", str(out)]) == 0
    text = out.read_text()
    assert text.startswith("# Kernels of one forward + backward") and "## toy-case" in text
    assert "| kernel / operator | family | ms per forward | calls per forward |" in text and "aten::exp" in text
    with pytest.raises(SystemExit, match=r"unknown \['nope'\]; expected names from \['toy-case'\]"):
        ncu.main(["--breakdown", str(out), "--cases", "nope"])
