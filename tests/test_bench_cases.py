"""One benchmark case table: every benchmark script's case list is the specs' bench cases
(``twins_rt.ops._spec.bench_cases``), and none keeps a private shape table."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from _bench import BENCHMARKS, load_benchmark
from twins_rt import ops
from twins_rt.ops import _spec

SCRIPTS = ("bench_ops", "op_memory", "ncu_ops", "targets")


@pytest.fixture(scope="module")
def scripts():
    return {name: load_benchmark(name) for name in SCRIPTS}


def _view(benchmark: str, *, quick: bool = False) -> set[tuple[str, str]]:
    return {(c.op, c.label(benchmark)) for c in _spec.bench_cases(quick=quick, benchmark=benchmark)}


def test_every_script_lists_the_view(scripts):
    bench, memory, ncu, targets = (scripts[n] for n in SCRIPTS)
    for quick in (False, True):
        listed = [(c.op, c.name) for c in bench.cases(quick=quick)]
        assert len(listed) == len(set(listed)) and set(listed) == _view("ops", quick=quick)
    assert {c.op for c in bench.cases()} == {op for g in bench.groups().values() for op in g}
    view = _spec.bench_cases(benchmark="memory")
    assert [(op, name) for op, name, _ in memory.cases(small=False)] == [(c.label("memory"), c.name) for c in view]
    assert [name for _, name, _ in memory.cases(small=True)] == [(c.small or c).name for c in view]
    assert memory.TARGETS == {c.label("memory"): c.memory_target for c in view}
    assert set(ncu.case_names()) == {c.label("ncu") for c in _spec.bench_cases(benchmark="ncu")}
    assert list(ncu.cases(torch.device("cpu"))) == ncu.case_names()
    assert set(targets.CASES) <= _view("ops")


def test_the_tables_keep_their_names_and_shapes(scripts):
    """The names and shapes every table and JSON file has used, now from one place."""
    bench, memory, ncu = scripts["bench_ops"], scripts["op_memory"], scripts["ncu_ops"]
    assert [op for op, _, _ in memory.cases(small=False)] == ["corr_lookup_fused/stereo", "corr_lookup_fused/flow",
                                                              "pairwise_sqdiff_linear"]
    assert [n for _, n, _ in memory.cases(small=False)] == ["stereo-640x320-C96-L3-r4", "flow-640x320/s4-C96-L3-r4",
                                                            "K22-O64-640x320"]
    assert [n for _, n, _ in memory.cases(small=True)] == ["stereo-20x40-C24", "flow-20x40-C24", "K22-O64-160x80"]
    assert memory.TARGETS == {"corr_lookup_fused/stereo": 0.25, "corr_lookup_fused/flow": 1 / 20,
                              "pairwise_sqdiff_linear": 0.1}
    assert ncu.case_names() == ["fused-stereo-640x320-C96", "fused-flow-s4-C96", "corr_volume-stereo-640x320-C96",
                                "linear_attention-N12800-C96", "pairwise_sqdiff_linear-K22-O64",
                                "depthwise_conv2d-convnext-t-s1-640x320-N2", "ms_deform_attn-640x320-N1"]
    shapes = {(c.op, c.name): tuple(t.shape for t in c.build("cpu").args if isinstance(t, torch.Tensor))
              for c in bench.cases()}
    assert shapes["corr_lookup_fused", "stereo-KITTI1248x384-C96-L3-r4"] == ((1, 96, 96, 312),) * 2 + ((1, 1, 96, 312),)
    assert shapes["corr_lookup_fused", "flow-640x320/s8-C96-L3-r4"] == ((1, 96, 40, 80),) * 2 + ((1, 2, 40, 80),)
    assert shapes["linear_attention", "N3200-C384"] == ((1, 3200, 384),) * 3
    assert shapes["pairwise_sqdiff_linear", "K32-O64-640x320"] == ((32, 1, 1, 320, 640), (64, 496), (64,))
    assert shapes["corr_volume", "stereo-640x320-C192"] == ((1, 192, 80, 160),) * 2
    # the pixel decoder at 640x320: 3 levels (strides 8, 16, 32), every position a query
    assert shapes["ms_deform_attn", "640x320-N8"] == ((8, 4200, 8, 32), (8, 4200, 8, 3, 4, 2), (8, 4200, 8, 3, 4))
    half = next(c for c in bench.cases() if c.name == "K22-O64-640x320-fp16")
    assert {t.dtype for t in half.build("cpu").args} == {torch.float16}


def test_no_script_keeps_a_private_case_table():
    """The scripts that run cases name none of them: no case name and no input drawn there."""
    for name in ("bench_ops", "op_memory", "ncu_ops"):
        src = (BENCHMARKS / f"{name}.py").read_text()
        for case in _spec.bench_cases():
            for label in {case.name, *case.labels.values()}:
                assert f'"{label}"' not in src, (name, label)
        assert "twins_rt.ops._cases" not in src and "lookup_centres" not in src, name


def test_a_new_ops_bench_case_reaches_every_script_and_leaves(scripts):
    bench, memory, ncu = scripts["bench_ops"], scripts["op_memory"], scripts["ncu_ops"]
    base = _spec.get("pairwise_sqdiff_linear")
    case = dataclasses.replace(base.bench_cases[1], op="toy_bench", labels={}, memory_target=None, small=None,
                               benchmarks=frozenset(_spec.BENCHMARKS))
    toy = dataclasses.replace(base, name="toy_bench", bench_cases=(case,))
    with _spec.registered(toy):
        assert ("toy_bench", case.name) in _view("ops")
        assert [(c.op, c.name) for c in bench.cases("toy_bench")] == [("toy_bench", case.name)]
        assert ("toy_bench", case.name) in [(op, n) for op, n, _ in memory.cases(small=True)]
        assert f"toy_bench-{case.name}" in ncu.case_names()
        assert memory.targets()["toy_bench"] is None
    assert "toy_bench" not in {c.op for c in _spec.bench_cases()} and "toy_bench" not in ops.OPS
    assert "toy_bench" not in bench.groups() and f"toy_bench-{case.name}" not in ncu.case_names()


def test_register_refuses_bad_bench_cases():
    base = _spec.get("pairwise_sqdiff_linear")
    case = base.bench_cases[0]
    for cases, match in (((case, case), "repeated names"),
                         ((dataclasses.replace(case, op="other"),), "is for op"),
                         ((dataclasses.replace(case, benchmarks=frozenset({"gpu"})),), "unknown benchmarks")):
        with pytest.raises(ValueError, match=match):
            _spec.register(dataclasses.replace(base, name="toy_refused_bench", bench_cases=tuple(
                dataclasses.replace(c, op="toy_refused_bench") if c.op == base.name else c for c in cases)))
        assert "toy_refused_bench" not in ops.OPS
