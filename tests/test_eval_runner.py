"""`twins-rt train` then `twins-rt eval` on synthetic data with a tiny model; instance evaluation."""

from __future__ import annotations

import json

from test_train import TINY

from twins_rt.cli import main


def _model_flags() -> list[str]:
    flags = ["--backbone", "atto", "--backend", "torch", "--iters", "2"]
    for k, v in TINY.items():
        flags += ["--model-opt", f"{k}={json.dumps(v)}"]
    return flags


def test_cli_train_then_eval(tmp_path, capsys):
    out = tmp_path / "run"
    rc = main(["train", "--steps", "1", "--crop", "64x32", "--out", str(out), "--no-progress", "--loss-opt", "num_points=64",
               "--data-opt", "num_samples=2", "--data-opt", "size=[32, 64]", *_model_flags()])
    assert rc == 0 and (out / "checkpoint_last.pt").exists() and (out / "loss_curve.png").exists()
    assert json.loads((out / "log.jsonl").read_text().splitlines()[0])["step"] == 1
    capsys.readouterr()
    ev = tmp_path / "eval"
    rc = main(["eval", "--checkpoint", str(out / "checkpoint_last.pt"), "--out", str(ev), "--max-samples", "2",
               "--pictures", "1", "--data-opt", "size=[40, 70]", "--data-opt", "num_samples=2"])
    assert rc == 0
    printed = json.loads(capsys.readouterr().out)
    metrics = json.loads((ev / "metrics.json").read_text())
    for k in ("epe", "d1", "miou", "mfsc"):
        assert isinstance(metrics[k], float) and k in printed
    assert len(metrics["iou"]) == 8 and metrics["num_samples"] == 2
    names = {p.name for p in (ev / "pictures").iterdir()}
    # 40x70 is padded to 64x96 inside evaluate and cropped back
    assert {"00000_image.png", "00000_disparity.png", "00000_disparity_gt.png", "00000_uncertainty.png",
            "00000_pseudo_mask.png", "00000_semantic.png"} <= names


def test_eval_instances_flow(tmp_path):
    import torch

    from twins_rt.data import SyntheticScenes
    from twins_rt.eval import EvalConfig, evaluate
    from twins_rt.train import ModelConfig, build_model

    ds = SyntheticScenes(2, size=(32, 64), task="flow", seed=1, num_objects=(2, 3))
    torch.manual_seed(0)
    model = build_model(ModelConfig(backbone="atto", geometry="flow", parsing="instance", backend="torch", iters=2,
                                    options={**TINY, "instance_topk": 32}), ds)  # all (query, class) pairs: see report
    m = evaluate(model, ds, EvalConfig(iters=2, out_dir=str(tmp_path), num_pictures=1))
    assert {"epe", "d1", "map", "ap50"} <= set(m) and 0.0 <= m["map"] <= 100.0
    assert (tmp_path / "pictures" / "00000_flow.png").exists() and (tmp_path / "pictures" / "00000_instances.png").exists()


class _NoGroundTruth:
    """A stereo dataset whose first ``bad`` samples' ground truth has no valid pixel (a
    disparity PFM of only inf reads as all invalid)."""

    def __init__(self, base, bad: int) -> None:
        self.base, self.bad, self.num_classes = base, bad, base.num_classes

    def __len__(self) -> int:
        return len(self.base)

    def __getitem__(self, i: int) -> dict:
        s = dict(self.base[i])
        if i < self.bad:
            s["valid"] = s["valid"] & False
        return s


def test_eval_warns_when_ground_truth_has_no_valid_pixel(caplog):
    """Samples without one valid ground-truth pixel are counted and warned about: with none
    valid there is no EPE / D1 (as before) but a line says why instead of a silent gap."""
    import logging

    import torch

    from twins_rt.data import SyntheticScenes
    from twins_rt.eval import EvalConfig, evaluate
    from twins_rt.train import ModelConfig, build_model

    base = SyntheticScenes(2, size=(32, 64), task="stereo", seed=1)
    torch.manual_seed(0)
    model = build_model(ModelConfig(backbone="atto", geometry="stereo", backend="torch", iters=2, options=TINY), base)
    with caplog.at_level(logging.WARNING, logger="twins_rt.eval.runner"):
        m = evaluate(model, _NoGroundTruth(base, 2), EvalConfig(iters=2, progress=False))
    assert "epe" not in m and m["samples_without_valid_ground_truth"] == 2
    assert "2 of 2 samples have no valid ground-truth pixel" in caplog.text and "no geometry metric" in caplog.text
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="twins_rt.eval.runner"):
        m = evaluate(model, _NoGroundTruth(base, 1), EvalConfig(iters=2, progress=False))
    assert "epe" in m and m["samples_without_valid_ground_truth"] == 1 and "1 of 2 samples" in caplog.text
    caplog.clear()
    m = evaluate(model, base, EvalConfig(iters=2, progress=False))
    assert "samples_without_valid_ground_truth" not in m and "ground-truth" not in caplog.text
