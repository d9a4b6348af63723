"""Middlebury, ETH3D, FlyingThings3D, Sintel and folder-of-pairs loaders on small files written in the
real formats; `twins-rt eval` on them (progress bar off, per-dataset table, bad-k)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from _tiny_run import textured_pair, train_tiny, write_image
from twins_rt.cli import main
from twins_rt.data import DataConfig, build_dataset
from twins_rt.data.benchmarks import ETH3D, FlyingThings3D, Middlebury, PairFolder, Sintel, pair_paths
from twins_rt.data.formats import write_flo, write_kitti_disparity, write_pfm
from twins_rt.errors import DataError

H, W = 40, 60  # padded to 64x64: the decoder's stride-32 level needs more than 1x1


def _scene(folder, disp, *, seed=0, nocc=None, calib=None, gt_folder=None):
    left, right = textured_pair(H, W, 3, seed)
    write_image(folder / "im0.png", left)
    write_image(folder / "im1.png", right)
    gt = gt_folder or folder
    write_pfm(gt / "disp0GT.pfm", disp)
    if nocc is not None:
        write_image(gt / "mask0nocc.png", np.where(nocc, 255, 128).astype(np.uint8))
    if calib is not None:
        (folder / "calib.txt").write_text(calib)


def test_middlebury_pfm_calib_and_nocc(tmp_path):
    disp = np.full((H, W), 3.0, np.float32)
    disp[0, :5] = np.inf
    disp[1, :] = 50.0  # >= ndisp: not evaluated
    nocc = np.ones((H, W), bool)
    nocc[2, :4] = False
    root = tmp_path / "MiddEval3" / "trainingQ"
    _scene(root / "Motorcycle", disp, nocc=nocc,
           calib="cam0=[1 0 0; 0 1 0; 0 0 1]\ncam1=[1 0 0; 0 1 0; 0 0 1]\ndoffs=0\nbaseline=193\n"
                 f"width={W}\nheight={H}\nndisp=40\nvmin=1\nvmax=30\n")
    _scene(root / "Piano", disp, seed=1)
    ds = Middlebury(tmp_path / "MiddEval3")  # scenes one level deeper are found too
    assert len(ds) == 2 and ds.metrics == ("epe", "bad2.0")
    s = ds[0]
    assert s["target"].shape == (3, H, W) and s["disparity"].shape == (1, H, W)
    assert s["meta"]["name"] == "Motorcycle" and s["meta"]["ndisp"] == 40
    v = s["valid"][0].numpy()
    assert not v[0, :5].any() and not v[1].any() and not v[2, :4].any() and v.sum() == H * W - 5 - W - 4
    assert s["disparity"][0, 0, 0] == 0 and float(s["disparity"][0, 5, 5]) == 3.0
    (root / "Piano" / "calib.txt").write_text("ndisp\n")
    with pytest.raises(DataError, match="calib.txt.*key=value"):
        ds[1]


def test_eth3d_gt_in_the_download_layout(tmp_path):
    disp = np.full((H, W), 2.0, np.float32)
    nocc = np.ones((H, W), bool)
    nocc[:, 0] = False
    _scene(tmp_path / "two_view_training" / "delivery_area_1l", disp, nocc=nocc,
           gt_folder=tmp_path / "two_view_training_gt" / "delivery_area_1l")
    ds = ETH3D(tmp_path)
    s = ds[0]
    assert ds.metrics == ("epe", "bad1.0") and int(s["valid"].sum()) == H * (W - 1)


def test_flyingthings3d_and_max_disp(tmp_path):
    for split, seq in (("TEST", "0000"), ("TRAIN", "0001")):
        left, right = textured_pair(H, W, 2)
        base = tmp_path / "frames_cleanpass" / split / "A" / seq
        write_image(base / "left" / "0006.png", left)
        write_image(base / "right" / "0006.png", right)
        d = np.full((H, W), 2.0, np.float32)
        d[0, 0] = 300.0
        write_pfm(tmp_path / "disparity" / split / "A" / seq / "left" / "0006.pfm", d, little_endian=False)
    ds = FlyingThings3D(tmp_path)  # split val = TEST
    assert len(ds) == 1 and ds[0]["meta"]["name"] == "TEST/A/0000/left/0006"
    assert not ds[0]["valid"][0, 0, 0] and int(ds[0]["valid"].sum()) == H * W - 1
    assert len(FlyingThings3D(tmp_path, split="all")) == 2


def test_sintel_flo_pairs_and_invalid(tmp_path):
    for i in range(1, 4):
        write_image(tmp_path / "training" / "clean" / "alley_1" / f"frame_{i:04d}.png", textured_pair(H, W, 0, i)[0])
    for i in range(1, 3):
        f = np.full((2, H, W), float(i), np.float32)
        write_flo(tmp_path / "training" / "flow" / "alley_1" / f"frame_{i:04d}.flo", f)
    inv = np.zeros((H, W), np.uint8)
    inv[0] = 255
    write_image(tmp_path / "training" / "invalid" / "alley_1" / "frame_0001.png", inv)
    ds = Sintel(tmp_path)
    assert len(ds) == 2 and ds.metrics == ("epe", "fl")
    s0, s1 = ds[0], ds[1]
    assert s0["flow"].shape == (2, H, W) and float(s1["flow"][0, 0, 0]) == 2.0
    assert int(s0["valid"].sum()) == (H - 1) * W and bool(s1["valid"].all())


def test_pair_folder_with_and_without_ground_truth(tmp_path):
    for i in range(2):
        left, right = textured_pair(H, W, 2, i)
        write_image(tmp_path / "left" / f"{i:03d}.png", left)
        write_image(tmp_path / "right" / f"{i:03d}.png", right)
        write_kitti_disparity(tmp_path / "disparity" / f"{i:03d}.png", np.full((H, W), 2.0))
    ds = build_dataset(DataConfig(name="folder", root=str(tmp_path), split="all"))
    assert isinstance(ds, PairFolder) and len(ds) == 2 and bool(ds[1]["valid"].all())
    assert float(ds[0]["disparity"].mean()) == 2.0
    bare = PairFolder(tmp_path, gt=None, geometry_labels=False)
    assert not bare[0]["valid"].any()
    with pytest.raises(DataError, match="counts must agree"):
        pair_paths(str(tmp_path / "left" / "*.png"), str(tmp_path / "right" / "000.png"))
    assert len(pair_paths(str(tmp_path / "left"), None, task="flow")) == 1  # consecutive frames


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory):
    return train_tiny(tmp_path_factory.mktemp("bench_run") / "run")


def test_eval_on_middlebury_prints_a_table(tmp_path, ckpt, capsys):
    disp = np.full((H, W), 3.0, np.float32)
    _scene(tmp_path / "mb" / "Adirondack", disp)
    out = tmp_path / "ev"
    assert main(["eval", "--checkpoint", str(ckpt), "--data", "middlebury", "--root", str(tmp_path / "mb"),
                 "--out", str(out), "--pictures", "1", "--no-progress"]) == 0
    cap = capsys.readouterr()
    metrics = json.loads(cap.out)
    assert metrics["dataset"] == "middlebury" and metrics["headline"] == ["epe", "bad2.0"]
    assert {"epe", "bad1.0", "bad2.0", "d1"} <= set(metrics) and "miou" not in metrics
    assert "| middlebury | 1 | **" in cap.err and "bad-2.0 %" in cap.err
    assert "bad-2.0 %" in (out / "metrics.md").read_text()
    assert (out / "pictures" / "00000_disparity.png").is_file()


def test_kernel_resources_occupancy_model():
    """The sm_90 occupancy model of benchmarks/kernel_resources.py on cases worked by hand."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
    try:
        import kernel_resources as kr
    finally:
        sys.path.pop(0)
    # 256 threads, 32 registers: 8 warps a block, 8 blocks fill the 64 warps (2048 threads)
    assert kr.occupancy(block=256, registers=32, shared_bytes=0) == (1.0, 8, "threads")
    # 76 registers -> 2,560 a warp (76 * 32 = 2,432 rounded up to 256s), 20,480 a 256-thread block: 3 blocks
    assert kr.occupancy(block=256, registers=76, shared_bytes=0) == (24 / 64, 3, "registers")
    # 255 registers at 128 threads: 8,192 a warp, 32,768 a block -> 2 blocks, 8 of 64 warps
    assert kr.occupancy(block=128, registers=255, shared_bytes=32768) == (8 / 64, 2, "registers")
    # 144 KiB of shared memory (+1 KiB reserved) leaves room for one block of 228 KiB
    assert kr.occupancy(block=128, registers=40, shared_bytes=147456)[1:] == (1, "shared memory")
    # 96 threads (3 warps) at 96 registers: 3,072 a warp, 5 warps per 16,384-register sub-partition,
    # 20 warps an SM -> 6 blocks (not 65,536 / 9,216 = 7: a warp cannot straddle sub-partitions)
    assert kr.occupancy(block=96, registers=96, shared_bytes=0) == (18 / 64, 6, "registers")
    # shared memory in 128-byte units: 100 bytes take 128 (+1 KiB reserved): 233,472 // 1,152 = 202 -> 32 blocks
    assert kr.occupancy(block=32, registers=16, shared_bytes=100)[1:] == (32, "blocks")
    assert kr.occupancy(block=32, registers=16, shared_bytes=46 * 1024)[1] == 233472 // (46 * 1024 + 1024)
    with pytest.raises(ValueError, match="registers must be in 0..255"):
        kr.occupancy(block=128, registers=300, shared_bytes=0)


def _sanitize_warp():
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "benchmarks" / "sanitize_warp.py"
    spec = importlib.util.spec_from_file_location("sanitize_warp_under_test", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_sanitize_warp_non_finite_cases_pass_on_the_cpu_and_name_a_wrong_tensor(monkeypatch, capsys):
    """The GPU job's non-finite data check (compute-sanitizer drives it) on Warp's CPU backend:
    every case holds, and a kernel that puts NaN where the reference is finite is a violation
    whose log line names the tensor (output or gradient) and counts the mismatches."""
    pytest.importorskip("warp")
    import torch

    from twins_rt import ops

    sw = _sanitize_warp()
    assert sw.bad_features(torch.device("cpu")) == 0
    real = ops.pairwise_sqdiff_linear

    def nan_at_first_output(*a, **k):
        out = real(*a, **k)
        return out.index_fill(1, torch.tensor([0]), float("nan"))

    monkeypatch.setattr(ops, "pairwise_sqdiff_linear", nan_at_first_output)
    capsys.readouterr()
    assert sw.bad_features(torch.device("cpu")) == 9  # the three shapes x three bad values
    log = capsys.readouterr().out
    assert "pairwise_sqdiff_linear K22 D1 pred=inf" in log and "POLICY VIOLATED" in log
    assert "tensor 0 (0: output" in log and "finiteness mismatches" in log
