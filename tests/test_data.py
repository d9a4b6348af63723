"""Dataset loaders read small files written in each dataset's real format."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
import torch

from twins_rt.data import KITTI2015, VKITTI2, Cityscapes, DataConfig, build_dataset
from twins_rt.data.cityscapes import LABEL_TO_TRAIN
from twins_rt.data.vkitti2 import BASELINE_CM, FX, VKITTI2_COLORS

H, W = 6, 8


def _write(path, img):
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), img), path


def _rgb_const(rgb):
    """Constant-colour image (JPG-safe), returned as BGR for cv2.imwrite."""
    return np.broadcast_to(np.array(rgb[::-1], np.uint8), (H, W, 3)).copy()


# ---------------------------------------------------------------------- Virtual KITTI 2
def _vkitti_root(tmp_path, frames=(0, 1, 2)):
    root = tmp_path / "vkitti2"
    base = root / "Scene01" / "clone" / "frames"
    for i in frames:
        for cam in (0, 1):
            _write(base / "rgb" / f"Camera_{cam}" / f"rgb_{i:05d}.jpg", _rgb_const((10 * i + 100 * cam, 50, 200)))
        depth = np.full((H, W), 1000, np.uint16)
        depth[0, :] = 65535  # far plane
        depth[1, 0] = 500
        _write(base / "depth" / "Camera_0" / f"depth_{i:05d}.png", depth)
        cls = np.zeros((H, W, 3), np.uint8)  # Undefined
        cls[2:, :] = VKITTI2_COLORS[5]  # Road -> 5
        cls[3:5, 1:4] = VKITTI2_COLORS[12]  # Car -> 12
        cls[3:5, 5:7] = VKITTI2_COLORS[13]  # Van -> 13
        cls[5, 7] = (1, 2, 3)  # not in the table -> 255
        _write(base / "classSegmentation" / "Camera_0" / f"classgt_{i:05d}.png", cls[..., ::-1].copy())
        inst = np.zeros((H, W), np.uint8)
        inst[3:5, 1:4] = 1
        inst[3:5, 5:7] = 4
        _write(base / "instanceSegmentation" / "Camera_0" / f"instancegt_{i:05d}.png", inst)
        r = np.full((H, W), 65535 * 3 // 4, np.uint16)  # u = 0.5 (W - 1) - tiny rounding
        g = np.full((H, W), 65535 // 4, np.uint16)  # v = -0.5 (H - 1)
        b = np.ones((H, W), np.uint16)
        b[0, 0] = 0  # invalid
        _write(base / "forwardFlow" / "Camera_0" / f"flow_{i:05d}.png", np.stack([b, g, r], -1))
    return root


def test_vkitti2_stereo(tmp_path):
    root = _vkitti_root(tmp_path)
    ds = VKITTI2(root, scenes=("Scene01",), split="all", instances=True)
    assert len(ds) == 2  # frames 0 and 1 have a next frame
    s = ds[0]
    assert s["target"].shape == (3, H, W) and s["target"].dtype == torch.float32
    np.testing.assert_allclose(s["target"][:, 0, 0].numpy(), np.array([0, 50, 200]) / 255, atol=3 / 255)
    np.testing.assert_allclose(s["source"][:, 0, 0].numpy(), np.array([100, 50, 200]) / 255, atol=3 / 255)
    disp, valid = s["disparity"], s["valid"]
    assert disp.shape == (1, H, W) and valid.dtype == torch.bool
    assert not valid[0, 0].any() and valid[0, 1:].all()
    assert disp[0, 2, 3] == pytest.approx(FX * BASELINE_CM / 1000, rel=1e-6)
    assert disp[0, 1, 0] == pytest.approx(FX * BASELINE_CM / 500, rel=1e-6)
    sem = s["semantic"]
    assert sem.dtype == torch.int64
    assert sem[0, 0] == 255 and sem[2, 0] == 5 and sem[3, 1] == 12 and sem[3, 5] == 13 and sem[5, 7] == 255
    inst = s["instances"]
    assert inst["labels"].tolist() == [12, 13]
    assert inst["masks"].shape == (2, H, W) and inst["masks"][0].sum() == 6 and inst["masks"][1, 3:5, 5:7].all()


def test_vkitti2_flow_and_split(tmp_path):
    root = _vkitti_root(tmp_path)
    ds = VKITTI2(root, task="flow", scenes=("Scene01",), split="train", train_fraction=0.5, semantic=False)
    assert len(ds) == 1 and "semantic" not in ds[0]
    s = ds[0]
    np.testing.assert_allclose(s["source"][:, 0, 0].numpy(), np.array([10, 50, 200]) / 255, atol=3 / 255)  # frame 1
    flow, valid = s["flow"], s["valid"]
    assert flow.shape == (2, H, W)
    assert not valid[0, 0, 0] and valid.sum() == H * W - 1
    u = (2 * (65535 * 3 // 4) / 65535 - 1) * (W - 1)
    v = (2 * (65535 // 4) / 65535 - 1) * (H - 1)
    assert flow[0, 1, 1] == pytest.approx(u, abs=1e-4) and flow[1, 1, 1] == pytest.approx(v, abs=1e-4)
    assert flow[:, 0, 0].abs().sum() == 0
    assert len(VKITTI2(root, task="flow", scenes=("Scene01",), split="val", train_fraction=0.5)) == 1


def test_vkitti2_missing(tmp_path):
    root = _vkitti_root(tmp_path)
    with pytest.raises(FileNotFoundError, match="Scene02"):
        VKITTI2(root, scenes=("Scene02",))
    (root / "Scene01/clone/frames/depth/Camera_0/depth_00001.png").unlink()
    with pytest.raises(FileNotFoundError, match="depth_00001.png"):
        VKITTI2(root, scenes=("Scene01",), split="all")[1]


# ---------------------------------------------------------------------- Cityscapes
def _cityscapes_root(tmp_path):
    root = tmp_path / "cityscapes"
    stem, nxt = "aachen_000000_000019", "aachen_000000_000020"
    _write(root / "leftImg8bit/train/aachen" / f"{stem}_leftImg8bit.png", _rgb_const((255, 0, 0)))
    _write(root / "rightImg8bit/train/aachen" / f"{stem}_rightImg8bit.png", _rgb_const((0, 255, 0)))
    _write(root / "leftImg8bit_sequence/train/aachen" / f"{nxt}_leftImg8bit.png", _rgb_const((0, 0, 255)))
    # a frame without next frame: not a collection
    _write(root / "leftImg8bit/train/aachen" / "aachen_000001_000019_leftImg8bit.png", _rgb_const((1, 1, 1)))
    p = np.zeros((H, W), np.uint16)
    p[2, 3] = 1 + 256 * 10  # d = 10
    p[4, 4] = 1  # d = 0, valid
    _write(root / "disparity/train/aachen" / f"{stem}_disparity.png", p)
    cam = root / "camera/train/aachen" / f"{stem}_camera.json"
    cam.parent.mkdir(parents=True)
    cam.write_text(json.dumps({"extrinsic": {"baseline": 0.209313}, "intrinsic": {"fx": 2262.52}}))
    lab = np.full((H, W), 7, np.uint8)  # road -> 0
    lab[0] = 23  # sky -> 10
    lab[1, :2] = 0  # unlabeled -> 255
    lab[3:5, 0:3] = 26  # car -> 13
    lab[5, :] = 24  # person -> 11
    _write(root / "gtFine/train/aachen" / f"{stem}_gtFine_labelIds.png", lab)
    inst = lab.astype(np.uint16).copy()
    inst[3:5, 0:2] = 26000
    inst[3:5, 2] = 26001
    inst[5, :] = 24  # a person group without instance id: plain label id
    _write(root / "gtFine/train/aachen" / f"{stem}_gtFine_instanceIds.png", inst)
    return root


def test_cityscapes_label_map():
    assert LABEL_TO_TRAIN[7] == 0 and LABEL_TO_TRAIN[33] == 18 and LABEL_TO_TRAIN[0] == 255 and LABEL_TO_TRAIN[-1] == 255
    assert (LABEL_TO_TRAIN != 255).sum() == 19


def test_cityscapes(tmp_path):
    root = _cityscapes_root(tmp_path)
    ds = Cityscapes(root, split="train", instances=True)
    assert len(ds) == 1
    s = ds[0]
    np.testing.assert_allclose(s["target"][:, 0, 0].numpy(), [1, 0, 0])
    np.testing.assert_allclose(s["source"][:, 0, 0].numpy(), [0, 1, 0])
    assert not s["valid"].any() and s["disparity"].abs().sum() == 0  # no geometry labels by default
    sem = s["semantic"]
    assert sem[0, 0] == 10 and sem[1, 0] == 255 and sem[2, 2] == 0 and sem[3, 0] == 13 and sem[5, 0] == 11
    inst = s["instances"]
    assert inst["labels"].tolist() == [13, 13]
    assert inst["masks"].sum(dim=(1, 2)).tolist() == [4, 2]
    flow = Cityscapes(root, task="flow")[0]
    np.testing.assert_allclose(flow["source"][:, 0, 0].numpy(), [0, 0, 1])
    assert flow["flow"].shape == (2, H, W) and not flow["valid"].any()
    geo = Cityscapes(root, geometry_labels=True)[0]
    assert geo["disparity"][0, 2, 3] == 10.0 and geo["valid"][0, 4, 4] and geo["disparity"][0, 4, 4] == 0
    assert geo["valid"].sum() == 2
    assert geo["meta"]["fx"] == pytest.approx(2262.52) and geo["meta"]["baseline"] == pytest.approx(0.209313)
    assert len(Cityscapes(root, require_next=False)) == 2


def test_cityscapes_missing(tmp_path):
    root = _cityscapes_root(tmp_path)
    with pytest.raises(FileNotFoundError, match="leftImg8bit.val"):
        Cityscapes(root, split="val")
    (root / "gtFine/train/aachen/aachen_000000_000019_gtFine_labelIds.png").unlink()
    with pytest.raises(FileNotFoundError, match="gtFine_labelIds.png"):
        Cityscapes(root)[0]


# ---------------------------------------------------------------------- KITTI 2015
def _kitti_root(tmp_path, n=3):
    root = tmp_path / "kitti"
    tr = root / "training"
    for i in range(n):
        _write(tr / "image_2" / f"{i:06d}_10.png", _rgb_const((i, 10, 20)))
        _write(tr / "image_2" / f"{i:06d}_11.png", _rgb_const((i, 11, 21)))
        _write(tr / "image_3" / f"{i:06d}_10.png", _rgb_const((i, 12, 22)))
        d = np.zeros((H, W), np.uint16)
        d[1, 2] = 256 * 5 + 128  # 5.5 px
        _write(tr / "disp_occ_0" / f"{i:06d}_10.png", d)
        rgb = np.zeros((H, W, 3), np.uint16)
        rgb[..., 0] = 2**15 + 64 * 3  # u = 3
        rgb[..., 1] = 2**15 - 32  # v = -0.5
        rgb[..., 2] = 1
        rgb[0, 0, 2] = 0
        _write(tr / "flow_occ" / f"{i:06d}_10.png", rgb[..., ::-1].copy())
        lab = np.full((H, W), 7, np.uint8)
        lab[2:4, 2:4] = 26
        _write(tr / "semantic" / f"{i:06d}_10.png", lab)
        inst = np.zeros((H, W), np.uint16)
        inst[2:4, 2:4] = 26 * 256 + 1
        inst[2, 2] = 26 * 256 + 2
        inst[5, :] = 7 * 256  # stuff: instance 0
        _write(tr / "instance" / f"{i:06d}_10.png", inst)
    return root


def test_kitti2015(tmp_path):
    root = _kitti_root(tmp_path)
    ds = KITTI2015(root, split="train", num_train=2)
    assert len(ds) == 2 and len(KITTI2015(root, split="val", num_train=2)) == 1
    s = ds[1]
    np.testing.assert_allclose(s["target"][:, 0, 0].numpy() * 255, [1, 10, 20], atol=1e-4)
    np.testing.assert_allclose(s["source"][:, 0, 0].numpy() * 255, [1, 12, 22], atol=1e-4)
    assert s["disparity"][0, 1, 2] == 5.5 and s["valid"].sum() == 1
    assert s["semantic"][0, 0] == 0 and s["semantic"][2, 2] == 13
    inst = s["instances"]
    assert inst["labels"].tolist() == [13, 13] and inst["masks"].sum(dim=(1, 2)).tolist() == [3, 1]
    f = KITTI2015(root, task="flow", split="all")[0]
    np.testing.assert_allclose(f["source"][:, 0, 0].numpy() * 255, [0, 11, 21], atol=1e-4)
    assert f["flow"][0, 3, 3] == 3.0 and f["flow"][1, 3, 3] == -0.5
    assert not f["valid"][0, 0, 0] and f["valid"].sum() == H * W - 1 and f["flow"][:, 0, 0].abs().sum() == 0
    unl = KITTI2015(root, geometry_labels=False)[0]
    assert not unl["valid"].any()


def test_kitti2015_missing_and_registry(tmp_path):
    with pytest.raises(FileNotFoundError, match="image_2"):
        KITTI2015(tmp_path)
    root = _kitti_root(tmp_path, n=1)
    assert "semantic" in build_dataset(DataConfig(name="kitti2015", root=str(root), split="all"))[0]
    with pytest.raises(ValueError, match="DataConfig.root"):
        build_dataset(DataConfig(name="kitti2015"))
    with pytest.raises(ValueError, match="DataConfig.name"):
        build_dataset(DataConfig(name="nope", root="x"))
    with pytest.raises(ValueError, match="task"):
        KITTI2015(root, task="depth")
