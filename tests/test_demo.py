"""``twins-rt demo``: the Middlebury motorcycle pair (scikit-image) through infer at its own
size, scored against its ground truth, with a model from ``twins-rt train``.

scikit-image is a dependency (``pyproject.toml``), so this runs in CI.
"""

from __future__ import annotations

import json
import sys

import numpy as np

from twins_rt.cli import main

from _tiny_run import train_tiny


def test_demo_on_the_motorcycle_pair(tmp_path, capsys):
    ckpt = train_tiny(tmp_path / "run")
    out = tmp_path / "demo"
    assert main(["demo", "--weights", str(ckpt), "--device", "cpu", "--out", str(out)]) == 0
    result = json.loads((out / "demo.json").read_text())
    assert result["trained"] and 0 < result["valid_share"] <= 1 and np.isfinite(result["epe"])
    assert 0 <= result["bad4.0"] <= result["bad2.0"] <= 100  # percent, as eval reports bad-k
    sgbm = result["baselines"]["sgbm"]
    assert 0 <= sgbm["bad2.0"] <= 100 and sgbm["epe"] < result["gt_max_disparity"]
    from twins_rt.data import formats

    disp = formats.read_pfm(out / "disparity.pfm")
    gt = formats.read_pfm(out / "input" / "disp0GT.pfm")
    assert disp.shape == gt.shape == (500, 741)  # the input's own size, not the profile's
    for name in ("disparity.png", "uncertainty.png", "disparity_kitti.png", "infer.json", "comparison.png"):
        assert (out / name).is_file(), name
    import cv2

    pic = cv2.imread(str(out / "comparison.png"))
    assert pic.shape[0] >= 500 and pic.shape[1] > 5 * 741  # image, prediction, ground truth, error, SGBM
    text = capsys.readouterr().out
    assert "bad-2.0 %" in text and "bad-4.0 %" in text and "EPE px" in text and "| sgbm |" in text
    row = next(line for line in text.splitlines() if "| model |" in line)
    assert f"{result['bad2.0']:.2f}" in row


def test_demo_without_scikit_image_says_how_to_get_it(tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "skimage", None)  # import skimage -> ImportError
    assert main(["demo", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "pip install scikit-image" in err[0]
