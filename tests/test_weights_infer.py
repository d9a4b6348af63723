"""Models built from the checkpoint's config, `twins-rt export`, `create_model(pretrained=)`,
inference at the images' own size with raw outputs in the field's formats."""

from __future__ import annotations

import json
import logging
import os
import subprocess
import sys

import cv2
import numpy as np
import pytest
import torch

from _tiny_run import FAKE_ATTO_HF_CACHE, textured_pair, train_tiny, write_image
from twins_rt.weights import load_model_file
from twins_rt.cli import main
from twins_rt.data.formats import read_flo, read_kitti_disparity, read_kitti_flow, read_pfm
from twins_rt.errors import CheckpointError


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    d = tmp_path_factory.mktemp("runs")
    return {"stereo": train_tiny(d / "stereo"),
            "flow": train_tiny(d / "flow", "--geometry", "flow", "--parsing", "instance")}


@pytest.fixture(scope="module")
def pair(tmp_path_factory):
    d = tmp_path_factory.mktemp("pair")
    left, right = textured_pair(50, 75, 3)
    return write_image(d / "left.png", left), write_image(d / "right.png", right)


def test_train_checkpoint_runs_in_infer_at_its_own_size(runs, pair, tmp_path, caplog):
    out = tmp_path / "o"
    with caplog.at_level(logging.WARNING):
        assert main(["infer", "--weights", str(runs["stereo"]), "--target", str(pair[0]), "--source", str(pair[1]),
                     "--out", str(out), "--device", "cpu", "--no-progress", "--max-disp", "8", "--outputs", "all"]) == 0
    assert not [r for r in caplog.records if "untrained" in r.getMessage()]
    d = read_pfm(out / "disparity.pfm")
    assert d.shape == (50, 75) and np.array_equal(d, np.load(out / "disparity.npy"))
    kd, kv = read_kitti_disparity(out / "disparity_kitti.png")
    assert np.abs(kd[kv] - d[kv]).max() <= 1 / 256 + 1e-6  # rounding; a valid 0 is stored as 1/256
    info = json.loads((out / "infer.json").read_text())
    assert info["backbone"] == "atto" and info["num_classes"] == 8 and info["iters"] == 2 and info["trained"]
    assert info["pairs"][0]["padded_size"] == [96, 64] and info["pairs"][0]["disparity_range"] == [0.0, 8.0]
    sem = cv2.imread(str(out / "semantic.png"), cv2.IMREAD_UNCHANGED)
    meta = json.loads((out / "semantic.json").read_text())
    assert sem.shape == (50, 75) and set(np.unique(sem).tolist()) == set(meta["present"])
    assert meta["classes"]["0"] != "class 0"  # the synthetic scenes' class names


def test_export_is_small_and_loads_back(runs, pair, tmp_path, capsys):
    st, half = tmp_path / "m.safetensors", tmp_path / "h.safetensors"
    assert main(["export", str(runs["stereo"]), "--out", str(st)]) == 0
    assert main(["export", str(runs["stereo"]), "--out", str(half), "--fp16"]) == 0
    assert "MB" in capsys.readouterr().out
    size = runs["stereo"].stat().st_size
    assert st.stat().st_size < size / 2 and half.stat().st_size < st.stat().st_size * 0.6
    full, loaded = load_model_file(runs["stereo"]), load_model_file(st)
    assert loaded.kind == "export" and loaded.spec.config == full.spec.config and loaded.spec.iters == 2
    m = loaded.build_model()
    for k, v in full.state.items():
        assert torch.equal(m.state_dict()[k], v), k
    assert load_model_file(half).build_model().state_dict()["decoder.class_embed.weight"].dtype == torch.float32
    out_a, out_b = tmp_path / "a", tmp_path / "b"
    for w, o in ((runs["stereo"], out_a), (st, out_b)):
        assert main(["infer", "--weights", str(w), "--target", str(pair[0]), "--source", str(pair[1]),
                     "--out", str(o), "--device", "cpu", "--no-progress", "--outputs", "npy"]) == 0
    assert np.array_equal(np.load(out_a / "disparity.npy"), np.load(out_b / "disparity.npy"))
    with pytest.raises(CheckpointError, match="no EMA teacher"):
        load_model_file(runs["stereo"], teacher=True)
    # eval and profile read the export too
    capsys.readouterr()
    assert main(["eval", "--checkpoint", str(st), "--max-samples", "1", "--pictures", "0", "--no-progress",
                 "--data-opt", "size=[64,64]"]) == 0
    assert json.loads(capsys.readouterr().out)["headline"] == ["epe", "d1"]
    prof = tmp_path / "p.toml"
    prof.write_text('name = "p"\nbackbone = "tiny"\nsize = [64, 64]\niters = 2\ndevice = "cpu"\nnum_classes = 19\n')
    assert main(["profile", str(prof), "--weights", str(st), "--runs", "1", "--warmup", "0",
                 "--out", str(tmp_path / "prof")]) == 0
    assert "atto" in (tmp_path / "prof" / "profile.md").read_text()  # built as the export says, not tiny


def test_infer_without_weights_warns_once(pair, tmp_path, caplog, monkeypatch):
    import twins_rt.deploy.infer as infer
    from _tiny_run import _TINY

    real = infer.build_model
    monkeypatch.setattr(infer, "build_model", lambda p, **kw: real(p, **{**_TINY, **kw}))
    prof = tmp_path / "p.toml"
    prof.write_text('name = "p"\nbackbone = "atto"\niters = 2\ndevice = "cpu"\nnum_classes = 3\n')
    with caplog.at_level(logging.WARNING):
        assert main(["infer", "--profile", str(prof), "--target", str(pair[0]), "--source", str(pair[1]),
                     "--out", str(tmp_path / "o"), "--no-progress"]) == 0
    warn = [r.getMessage() for r in caplog.records if r.levelno >= logging.WARNING]
    assert len(warn) == 1 and "untrained" in warn[0] and "\n" not in warn[0]


def test_flow_instance_folder_of_frames(runs, tmp_path):
    frames = tmp_path / "frames"
    for i in range(3):
        write_image(frames / f"f{i}.png", textured_pair(40, 60, 0, i)[0])
    out = tmp_path / "o"
    assert main(["infer", "--weights", str(runs["flow"]), "--target", str(frames), "--out", str(out), "--device", "cpu",
                 "--no-progress", "--iters", "3", "--size", "64x64", "--score-threshold", "0.0", "--outputs", "all"]) == 0
    assert sorted(p.name for p in out.iterdir() if p.is_dir()) == ["f0", "f1"]  # consecutive pairs
    f = read_flo(out / "f0" / "flow.flo")
    assert f.shape == (2, 40, 60) and np.array_equal(f, np.load(out / "f0" / "flow.npy"))
    kf, kv = read_kitti_flow(out / "f0" / "flow_kitti.png")
    assert kv.all() and np.abs(kf - f).max() <= 1 / 128 + 1e-5
    inst = json.loads((out / "f0" / "instances.json").read_text())
    ids = cv2.imread(str(out / "f0" / "instances.png"), cv2.IMREAD_UNCHANGED)
    assert ids.dtype == np.uint16 and ids.shape == (40, 60) and int(ids.max()) <= len(inst["instances"])
    assert len(inst["instances"]) == inst["detections"]  # threshold 0 keeps every detection
    info = json.loads((out / "infer.json").read_text())
    assert info["iters"] == 3 and info["pairs"][0]["run_size"] == [64, 64]
    out2 = tmp_path / "o2"
    assert main(["infer", "--weights", str(runs["flow"]), "--target", str(frames / "f0.png"),
                 "--source", str(frames / "f1.png"), "--out", str(out2), "--device", "cpu", "--no-progress",
                 "--score-threshold", "1.0", "--outputs", "seg"]) == 0
    assert json.loads((out2 / "instances.json").read_text())["instances"] == []
    # a stereo model cannot pair consecutive frames
    assert main(["infer", "--weights", str(runs["stereo"]), "--target", str(frames), "--out", str(tmp_path / "x"),
                 "--device", "cpu", "--no-progress"]) == 2


def test_pictures_colour_bars_and_constant_uncertainty():
    from twins_rt import imaging as viz

    flat = np.full((40, 50), 0.7, np.float32)
    flat[0, 0] = 0.7000001
    pic = viz.uncertainty_to_color(flat, colorbar=True)
    assert pic.shape[0] >= 40 and pic.shape[1] > 50
    body = pic[:40, :50].reshape(-1, 3)
    mid = viz._cmap(np.array([0.5]), "inferno")[0]
    assert np.abs(body.astype(int) - mid).max() <= 40  # the middle of the scale, not one solid end colour
    lo, hi = viz.robust_range(np.linspace(0, 1, 1001))
    assert abs(lo - 0.02) < 1e-6 and abs(hi - 0.98) < 1e-6
    masks = np.zeros((3, 20, 30), bool)
    masks[0, :5], masks[1, 5:10], masks[2, 10:] = True, True, True
    ov = viz.instance_overlay(torch.rand(3, 20, 30), masks, labels=[0, 1, 2], scores=[0.9, 0.2, 0.6],
                              score_threshold=0.5, class_names=["a", "b", "c"])
    assert ov.shape[1] > 30
    img = torch.rand(3, 20, 30)
    kept = viz.instance_overlay(img, masks, labels=[0, 1, 2], scores=[0.9, 0.2, 0.6], score_threshold=0.5, legend=False)
    assert np.array_equal(kept[5:10], viz.image_to_uint8(img)[5:10])  # the 0.2 instance is not drawn
    assert not np.array_equal(kept[:5], viz.image_to_uint8(img)[:5])


PRETRAINED_SCRIPT = r"""
import os, sys, torch, timm
from safetensors.torch import save_file
import twins_rt
from twins_rt.errors import CheckpointError
kw = dict(decoder_layers=1, pixel_decoder_layers=1)
try:
    twins_rt.create_model("atto", pretrained=True, **kw)
except CheckpointError as e:
    print("ERR", e)
""" + FAKE_ATTO_HF_CACHE + r"""
m = twins_rt.create_model("atto", pretrained="d2_in1k", **kw)
print("CACHE", bool((m.encoder.stem[0].weight == 0.5).all()))
"""


def test_pretrained_through_timm_offline(tmp_path):
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "HF_HOME": str(tmp_path / "hf"), "HF_HUB_CACHE": ""}
    env.pop("HF_HUB_CACHE")
    proc = subprocess.run([sys.executable, "-c", PRETRAINED_SCRIPT], env=env, capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    err = [ln for ln in proc.stdout.splitlines() if ln.startswith("ERR")]
    assert len(err) == 1 and "huggingface-cli download timm/convnext_atto.d2_in1k" in err[0]
    assert str(tmp_path / "hf" / "hub") in err[0] and "local file" in err[0]
    assert "CACHE True" in proc.stdout
    with pytest.raises(FileNotFoundError, match="nothing is downloaded"):
        __import__("twins_rt").create_model("atto", pretrained=str(tmp_path / "missing.pth"))
