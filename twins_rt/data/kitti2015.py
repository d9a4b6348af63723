"""KITTI 2015 scene flow training set (200 frames) with the KITTI semantic-benchmark labels.

``training/image_2``, ``image_3`` (``%06d_10.png``; ``%06d_11.png`` is the next frame),
``disp_occ_0`` (uint16, ``d = I / 256``, 0 = invalid), ``flow_occ`` (uint16 RGB = (u, v, valid),
``u = (I - 2**15) / 64``), ``semantic`` (uint8 Cityscapes label ids), ``instance``
(uint16, ``label = v // 256``, ``instance = v % 256``, 0 = none).

Decisions where the spec is silent: the split takes the first ``num_train`` frames (sorted,
default 140 as in the paper) as ``train`` and the rest as ``val``; ``semantic`` /
``instances`` default to "read when the folder exists" (the semantic labels are a separate
download).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from twins_rt.data._io import (check_task, frame_number, instances_from_ids, label_ids, read_indexed, read_rgb,
                               read_unchanged, require_dir, same_size, split_indices)
from twins_rt.data.cityscapes import CITYSCAPES_CLASSES, CITYSCAPES_THING_TRAIN_IDS, LABEL_TO_TRAIN, keep_instance_classes


def decode_disparity(img: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """uint16 ``disp_occ`` PNG -> (disparity px float32, valid bool)."""
    return (img.astype(np.float32) / 256.0), img > 0


def decode_flow(bgr: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """uint16 ``flow_occ`` PNG as OpenCV reads it (BGR) -> (flow (2,H,W) float32, valid (H,W))."""
    rgb = bgr[..., ::-1].astype(np.float32)
    valid = rgb[..., 2] > 0
    flow = ((rgb[..., :2] - 2.0**15) / 64.0).transpose(2, 0, 1).copy()
    flow[:, ~valid] = 0.0
    return flow.astype(np.float32), valid


def decode_instance(v: np.ndarray) -> tuple[np.ndarray, dict[int, int]]:
    """KITTI ``instance`` map -> (id map with 0 for none, instance id -> train id of instance classes)."""
    v = v.astype(np.int64)
    return keep_instance_classes(np.where(v % 256 > 0, v, 0), 256)


class KITTI2015(torch.utils.data.Dataset):
    """KITTI 2015 stereo / flow collections with sparse geometry ground truth.

    Args:
        root: folder holding ``training/``.
        task: ``"stereo"`` (image_2 / image_3 at _10, ``disp_occ_0``) or ``"flow"``
            (image_2 at _10 / _11, ``flow_occ``).
        split: ``"train"``, ``"val"`` or ``"all"``; ``num_train`` frames go to ``train``.
        geometry_labels: read the geometry ground truth (False: zeros, ``valid`` all False).
        semantic, instances: read the semantic-benchmark labels; None = when the folder exists.
    """

    num_classes = 19
    class_names = CITYSCAPES_CLASSES
    thing_classes = CITYSCAPES_THING_TRAIN_IDS

    def __init__(
        self,
        root: str | Path,
        *,
        task: str = "stereo",
        split: str = "train",
        num_train: int = 140,
        geometry_labels: bool = True,
        semantic: bool | None = None,
        instances: bool | None = None,
        max_samples: int | None = None,
    ) -> None:
        self.root = Path(root) / "training"
        self.task = check_task(task)
        self.geometry_labels = geometry_labels
        left = require_dir(self.root / "image_2", "KITTI2015 image_2")
        frames = sorted(frame_number(f, r"(\d{6})_10\.png", "KITTI2015 image_2") for f in left.glob("*_10.png"))
        if not frames:
            raise FileNotFoundError(f"KITTI2015: no *_10.png frames in {left}")
        self.frames = [frames[i] for i in split_indices(len(frames), split, num_train)][:max_samples]
        self.semantic = (self.root / "semantic").is_dir() if semantic is None else semantic
        self.instances = (self.root / "instance").is_dir() if instances is None else instances

    def __len__(self) -> int:
        return len(self.frames)

    def __getitem__(self, index: int) -> dict:
        i = self.frames[index]
        name = f"{i:06d}_10.png"
        ref = self.root / "image_2" / name
        target = read_rgb(ref, "KITTI2015 image_2")
        _, h, w = target.shape

        def check(path: Path, arr) -> None:
            same_size("KITTI2015", ref, (h, w), path, tuple(arr.shape[-2:]) if torch.is_tensor(arr) else arr.shape[:2])
        sample: dict = {"target": target, "meta": {"dataset": "kitti2015", "name": f"{i:06d}"}}
        if self.task == "stereo":
            src = self.root / "image_3" / name
            sample["source"] = read_rgb(src, "KITTI2015 image_3")
            check(src, sample["source"])
            if self.geometry_labels:
                path = self.root / "disp_occ_0" / name
                img = read_unchanged(path, "KITTI2015 disp_occ_0", dtype=np.uint16, channels=1)
                check(path, img)
                disp, valid = decode_disparity(img)
            else:
                disp, valid = np.zeros((h, w), np.float32), np.zeros((h, w), bool)
            sample["disparity"] = torch.from_numpy(disp)[None]
        else:
            src = self.root / "image_2" / f"{i:06d}_11.png"
            sample["source"] = read_rgb(src, "KITTI2015 image_2 (next frame)")
            check(src, sample["source"])
            if self.geometry_labels:
                path = self.root / "flow_occ" / name
                img = read_unchanged(path, "KITTI2015 flow_occ", dtype=np.uint16, channels=3)
                check(path, img)
                flow, valid = decode_flow(img)
            else:
                flow, valid = np.zeros((2, h, w), np.float32), np.zeros((h, w), bool)
            sample["flow"] = torch.from_numpy(flow)
        sample["valid"] = torch.from_numpy(valid)[None]
        sem = None
        if self.semantic or self.instances:
            path = self.root / "semantic" / name
            ids = label_ids(read_indexed(path, "KITTI2015 semantic"), path, "KITTI2015 semantic")
            check(path, ids)
            sem = LABEL_TO_TRAIN[ids].astype(np.int64)
            if self.semantic:
                sample["semantic"] = torch.from_numpy(sem)
        if self.instances:
            path = self.root / "instance" / name
            raw = read_unchanged(path, "KITTI2015 instance", dtype=np.uint16, channels=1)
            check(path, raw)
            ids, labels = decode_instance(raw)
            sample["instances"] = instances_from_ids(ids, sem, labels=labels)
        return sample
