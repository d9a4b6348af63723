"""Loaders refuse misaligned or malformed files, naming them (every error names its input)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from test_data import H, W, _cityscapes_root, _kitti_root, _vkitti_root, _write
from twins_rt.data import KITTI2015, VKITTI2, Cityscapes, DataConfig, build_dataset
from twins_rt.errors import DataError, TwinsError


def test_kitti_sizes_must_agree(tmp_path):
    root = _kitti_root(tmp_path, n=1)
    bad = root / "training" / "disp_occ_0" / "000000_10.png"
    _write(bad, np.zeros((H - 2, W + 4), np.uint16))  # the 40x90-beside-64x128 case, small
    with pytest.raises(DataError, match=r"disp_occ_0/000000_10\.png is 12x4 .*image_2/000000_10\.png is 8x6"):
        KITTI2015(root, semantic=False)[0]
    root2 = _kitti_root(tmp_path / "b", n=1)
    _write(root2 / "training" / "image_3" / "000000_10.png", np.zeros((H, W + 1, 3), np.uint8))
    with pytest.raises(DataError, match="image_3/000000_10.png"):
        KITTI2015(root2, semantic=False)[0]
    root3 = _kitti_root(tmp_path / "c", n=1)
    _write(root3 / "training" / "flow_occ" / "000000_10.png", np.zeros((H + 1, W, 3), np.uint16))
    with pytest.raises(DataError, match="flow_occ/000000_10.png"):
        KITTI2015(root3, task="flow", semantic=False)[0]
    root4 = _kitti_root(tmp_path / "d", n=1)
    _write(root4 / "training" / "semantic" / "000000_10.png", np.zeros((H, W - 1), np.uint8))
    with pytest.raises(DataError, match="semantic/000000_10.png"):
        KITTI2015(root4, semantic=True)[0]


def test_kitti_label_ids_above_255_and_stray_names(tmp_path):
    root = _kitti_root(tmp_path, n=1)
    _write(root / "training" / "semantic" / "000000_10.png", np.full((H, W), 300, np.uint16))
    with pytest.raises(DataError, match=r"label ids in \[0, 255\] in .*semantic/000000_10\.png, got ids in \[300, 300\]"):
        KITTI2015(root, semantic=True)[0]  # was an IndexError of the lookup table
    _write(root / "training" / "image_2" / "abc_10.png", np.zeros((H, W, 3), np.uint8))
    with pytest.raises(DataError, match=r"unexpected file name .*image_2/abc_10\.png"):
        KITTI2015(root)  # was "invalid literal for int()" without the file


def test_vkitti2_sizes_stray_names_and_string_scenes(tmp_path):
    root = _vkitti_root(tmp_path)
    base = root / "Scene01" / "clone" / "frames"
    _write(base / "depth" / "Camera_0" / "depth_00000.png", np.full((H + 2, W), 1000, np.uint16))
    with pytest.raises(DataError, match=r"depth_00000\.png is 8x8 .*rgb_00000\.jpg is 8x6"):
        VKITTI2(root, scenes=("Scene01",), semantic=False, split="all")[0]
    _write(base / "classSegmentation" / "Camera_0" / "classgt_00001.png", np.zeros((H, W + 2, 3), np.uint8))
    with pytest.raises(DataError, match="classgt_00001.png"):
        VKITTI2(root, scenes=("Scene01",), task="flow", split="all")[1]
    with pytest.raises(TypeError, match=r"VKITTI2 scenes: expected a tuple or list of names \(write \('Scene01',\)"):
        VKITTI2(root, scenes="Scene01")  # iterated 'S', 'c', 'e', ... before
    with pytest.raises(TypeError, match="VKITTI2 variations"):
        VKITTI2(root, scenes=("Scene01",), variations="clone")
    with pytest.raises(TypeError, match="DataConfig.options.scenes"):
        build_dataset(DataConfig(name="vkitti2", root=str(root), options={"scenes": "Scene01"}))
    _write(base / "rgb" / "Camera_0" / "rgb_abc.jpg", np.zeros((H, W, 3), np.uint8))
    with pytest.raises(DataError, match=r"unexpected file name .*rgb_abc\.jpg"):
        VKITTI2(root, scenes=("Scene01",))


def test_cityscapes_sizes_labels_names_and_camera_json(tmp_path):
    root = _cityscapes_root(tmp_path)
    stem = "aachen_000000_000019"
    ds = Cityscapes(root, geometry_labels=True, instances=True)
    assert ds[0]["meta"]["fx"] == pytest.approx(2262.52)  # the intact layout loads
    cam = root / "camera/train/aachen" / f"{stem}_camera.json"
    cam.write_text('{"extrinsic": {"baseline": 0.2}, "intrinsic": ')
    with pytest.raises(DataError, match=rf"{stem}_camera\.json is not valid JSON"):
        ds[0]
    cam.write_text('{"extrinsic": {"baseline": 0.2}, "intrinsic": {}}')
    with pytest.raises(DataError, match=rf"{stem}_camera\.json has no intrinsic\.fx"):
        ds[0]
    cam.write_text('{"extrinsic": {"baseline": "x"}, "intrinsic": {"fx": 1}}')
    with pytest.raises(DataError, match=r"extrinsic\.baseline must be a finite number, got 'x'"):
        ds[0]
    cam.write_text('{"extrinsic": {"baseline": 0.2}, "intrinsic": {"fx": 2000}}')
    _write(root / "gtFine/train/aachen" / f"{stem}_gtFine_labelIds.png", np.full((H, W), 1000, np.uint16))
    with pytest.raises(DataError, match=rf"label ids in \[0, 255\] in .*{stem}_gtFine_labelIds\.png"):
        ds[0]
    _write(root / "gtFine/train/aachen" / f"{stem}_gtFine_labelIds.png", np.full((H, W), 7, np.uint8))
    _write(root / "rightImg8bit/train/aachen" / f"{stem}_rightImg8bit.png", np.zeros((H + 1, W, 3), np.uint8))
    with pytest.raises(DataError, match=rf"{stem}_rightImg8bit\.png is 8x7"):
        ds[0]
    _write(root / "leftImg8bit/train/aachen" / "abc_leftImg8bit.png", np.zeros((H, W, 3), np.uint8))
    with pytest.raises(DataError, match=r"unexpected file name .*abc_leftImg8bit\.png"):
        Cityscapes(root)


def test_undecodable_and_truncated_images_name_the_file(tmp_path):
    root = _kitti_root(tmp_path, n=1)
    img = root / "training" / "image_2" / "000000_10.png"
    img.write_bytes(b"not a png at all")
    with pytest.raises(OSError, match=r"could not decode .*image_2/000000_10\.png"):
        KITTI2015(root)[0]
    lab = root / "training" / "semantic" / "000000_10.png"
    ok, buf = cv2.imencode(".png", np.random.default_rng(0).integers(0, 30, (64, 64), dtype=np.uint8))
    lab.write_bytes(buf.tobytes()[: len(buf) // 2])  # truncated: PIL raised a bare OSError before
    _write(img, np.zeros((H, W, 3), np.uint8))
    with pytest.raises(OSError, match=r"semantic/000000_10\.png"):
        KITTI2015(root, semantic=True)[0]


def test_data_opt_keys_and_sizes_are_checked():
    with pytest.raises(TwinsError, match=r"DataConfig.options: unknown key\(s\) \['colour'\] for 'synthetic'"):
        build_dataset(DataConfig(options={"colour": 1}))
    with pytest.raises(TwinsError, match=r"DataConfig.options.size: expected \[H, W\]"):
        build_dataset(DataConfig(options={"size": "big"}))
