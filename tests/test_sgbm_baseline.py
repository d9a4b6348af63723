"""``--baseline sgbm``: OpenCV StereoSGBM beside the model, scored by the same metric code, holes as errors."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
import torch

from twins_rt.metrics import GeometryMetric
from twins_rt.eval.runner import metrics_table
from twins_rt.sgbm import SGBMBaseline, num_disparities_for, sgbm_disparity

D = 8  # the pair's true disparity (px), above D1's 3 px so that every hole is an outlier


class _Pairs(torch.utils.data.Dataset):
    """Fronto-parallel textured pairs at disparity D; a block of the right image is replaced by unrelated noise
    (no match there: SGBM's uniqueness and left-right checks leave holes)."""

    task = "stereo"
    dataset = "pairs"
    num_classes = 3

    def __init__(self, n: int = 2, size: tuple[int, int] = (48, 96)) -> None:
        self.n, self.size = n, size

    def __len__(self) -> int:
        return self.n

    def __getitem__(self, i: int) -> dict:
        rng = np.random.default_rng(i)
        h, w = self.size
        base = cv2.resize(rng.random((h // 2, (w + D) // 2, 3)).astype(np.float32), (w + D, h),
                          interpolation=cv2.INTER_LINEAR)
        left, right = base[:, :w].copy(), base[:, D:D + w].copy()  # left x shows right x - D
        right[16:40, 40:64] = rng.random((24, 24, 3))
        to = lambda a: torch.from_numpy(np.ascontiguousarray(a)).permute(2, 0, 1)  # noqa: E731
        return {"target": to(left), "source": to(right), "disparity": torch.full((1, h, w), float(D)),
                "valid": torch.ones(1, h, w, dtype=torch.bool), "semantic": torch.zeros(h, w, dtype=torch.int64),
                "meta": {"dataset": "pairs", "name": str(i)}}


def test_sgbm_finds_the_disparity_and_leaves_holes_where_nothing_matches():
    s = _Pairs()[0]
    pred, holes = sgbm_disparity(s["target"], s["source"], num_disparities=16)
    assert pred.shape == holes.shape == (1, 48, 96)
    assert holes.any() and holes[0, 16:40, 40:72].float().mean() > holes.float().mean()  # mostly in the block
    assert (pred[holes] == 0).all()
    good = ~holes & (torch.arange(96) >= 2)  # away from the block and the 2 leftmost columns
    assert ((pred[good] - D).abs() <= 1).float().mean() > 0.9
    # the left band is computed (padded on the left), not a band of numDisparities holes
    assert not holes[0, :, :16].all()


def test_baseline_uses_the_metric_code_and_counts_holes_as_errors():
    ds = _Pairs(2)
    batch = {k: torch.stack([ds[i][k] for i in range(2)]) for k in ("target", "source", "disparity", "valid")}
    batch["meta"] = [ds[i]["meta"] for i in range(2)]
    base = SGBMBaseline()
    preds = base.update(batch)
    got = base.compute()
    ref = GeometryMetric()
    holes = torch.zeros_like(batch["valid"])
    for b in range(2):
        p, h = sgbm_disparity(batch["target"][b], batch["source"][b],
                              num_disparities=num_disparities_for(96, gt_max=float(D)))
        assert torch.equal(p, preds[b])
        holes[b] = h
        ref.update(p[None], batch["disparity"][b:b + 1], batch["valid"][b:b + 1])
    want = ref.compute()
    for k in ("epe", "d1", "bad2.0"):
        assert got[k] == want[k], k
    share = 100.0 * float(holes.double().mean())
    assert got["holes"] == pytest.approx(share) and share > 1.0
    # every hole is an outlier (gt = 8 px > 3 px and > 5 %): D1 >= the hole share, and the holes' error is gt
    err = (preds - batch["disparity"]).abs()
    assert got["d1"] >= share
    assert torch.equal(err[holes], torch.full_like(err[holes], float(D)))
    assert got["d1"] == pytest.approx(100.0 * float((err > 3.0).double().mean()))


def test_num_disparities_is_a_multiple_of_16_covering_the_range():
    assert num_disparities_for(741, gt_max=59.9) == 64
    assert num_disparities_for(741, gt_max=64.0) == 80  # strictly above the largest disparity
    assert num_disparities_for(741, ndisp=70) == 80
    assert num_disparities_for(741) == 96  # stereo_match.cpp's (W / 8 + 15) & -16
    with pytest.raises(ValueError, match="multiple of 16"):
        sgbm_disparity(torch.zeros(3, 8, 32), torch.zeros(3, 8, 32), num_disparities=20)


def test_evaluate_reports_sgbm_beside_the_model(tmp_path):
    from test_train import TINY

    from twins_rt.eval import EvalConfig, evaluate
    from twins_rt.train import ModelConfig, build_model

    ds = _Pairs(2, size=(48, 96))
    torch.manual_seed(0)
    model = build_model(ModelConfig(backbone="atto", backend="torch", iters=2, options=dict(TINY)), ds)
    m = evaluate(model, ds, EvalConfig(iters=2, out_dir=str(tmp_path), num_pictures=1, baseline="sgbm", progress=False))
    sg = m["baselines"]["sgbm"]
    assert {"epe", "d1", "bad2.0", "holes"} <= set(sg) and sg["holes"] > 1.0
    table = metrics_table([m])
    lines = table.splitlines()
    assert lines[0].startswith("| dataset | method | samples |") and len(lines) == 4
    assert lines[2].startswith("| pairs | model | 2 |") and lines[3].startswith("| pairs | sgbm | 2 |")
    assert f"{sg['epe']:.3f}" in lines[3]
    saved = json.loads((tmp_path / "metrics.json").read_text())
    assert saved["baselines"]["sgbm"]["d1"] == pytest.approx(sg["d1"])
    assert (tmp_path / "pictures" / "00000_disparity_sgbm.png").exists()
    assert "method" not in metrics_table([{k: v for k, v in m.items() if k != "baselines"}])  # unchanged without


def test_eval_command_refuses_sgbm_on_flow(capsys):
    from twins_rt.cli import main

    rc = main(["eval", "--geometry", "flow", "--baseline", "sgbm", "--backbone", "atto", "--data-opt", "num_samples=1",
               "--data-opt", "size=[32, 64]", "--no-progress"])
    assert rc != 0
    assert "--baseline sgbm" in capsys.readouterr().err


def test_motorcycle_dataset_at_native_size_and_sgbm_on_it():
    from twins_rt.data.registry import DataConfig, build_dataset

    ds = build_dataset(DataConfig(name="motorcycle", split="val"))
    assert len(ds) == 1 and ds.metrics == ("epe", "d1", "bad2.0")
    s = ds[0]
    assert s["target"].shape == s["source"].shape == (3, 500, 741)
    assert s["valid"].float().mean().item() == pytest.approx(0.9265, abs=1e-3)  # finite ground truth
    assert float(s["disparity"][s["valid"]].min()) > 7.0  # so a hole (0 px) is an error in D1 and bad-2
    base = SGBMBaseline()
    base.update({k: s[k][None] for k in ("target", "source", "disparity", "valid")} | {"meta": [s["meta"]]})
    got = base.compute()
    assert 0.0 < got["holes"] < 30.0 and got["d1"] >= got["holes"] and got["epe"] < 10.0
    with pytest.raises(ValueError, match="root"):
        build_dataset(DataConfig(name="motorcycle", root="/somewhere"))
