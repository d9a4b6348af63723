"""benchmarks/flops.py: the FLOP count under an FPS (tiny shapes, timm's atto backbone)."""

from __future__ import annotations

import json

import pytest

from _bench import load_benchmark
from test_deploy import SMALL

flops = load_benchmark("flops")

OVERRIDES = {k: v for k, v in SMALL.items() if k != "backbone"}


def test_one_more_iteration_costs_the_update_blocks_convolutions():
    """Counted as 2 FLOPs per multiply-add: one more refinement iteration adds at least the
    stride-4 GRU's gate convolution, 2 * (H/4 * W/4) * (3 hidden) * (2 hidden) * 9."""
    a = flops.count("atto", size=(64, 64), iters=2, overrides=OVERRIDES)
    b = flops.count("atto", size=(64, 64), iters=3, overrides=OVERRIDES)
    hd = OVERRIDES["hidden_dim"]
    convzr = 2 * 16 * 16 * (3 * hd) * (2 * hd) * 9 / 1e9
    per_iter = b["gflop"] - a["gflop"]
    assert per_iter == pytest.approx(b["parts"]["refinement"] - a["parts"]["refinement"], rel=1e-6)
    assert per_iter > convzr
    assert {k: v for k, v in a["parts"].items() if k != "refinement"} == \
        pytest.approx({k: v for k, v in b["parts"].items() if k != "refinement"})
    assert sum(a["parts"].values()) <= a["gflop"] * (1 + 1e-9) and a["parts"]["encoder"] > 0


def test_main_writes_the_table_with_the_implied_tflops(tmp_path, monkeypatch):
    real = flops.count
    monkeypatch.setattr(flops, "count", lambda b, **kw: real(b, overrides=OVERRIDES, **kw))
    assert flops.main(["--backbones", "atto", "--size", "64x64", "--iters", "2", "--fps", "atto=50",
                       "--out", str(tmp_path)]) == 0
    (row,) = json.loads((tmp_path / "flops.json").read_text())
    assert row["tflops_per_s"] == pytest.approx(row["gflop"] * 50 / 1e3)
    assert "| atto |" in (tmp_path / "flops.md").read_text()
    for bad in (["--backbones", "huge"], ["--size", "640x300"], ["--fps", "tiny=fast"], ["--iters", "1"],
                ["--backbones", "atto", "--fps", "tiny=9"]):
        with pytest.raises(SystemExit):
            flops.main(bad + ["--out", str(tmp_path)])
