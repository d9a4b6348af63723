"""Virtual KITTI 2: stereo pairs, forward flow, class and instance segmentation.

Layout: ``<root>/SceneXX/<variation>/frames/<modality>/Camera_{0,1}/`` with
``rgb/rgb_%05d.jpg``, ``depth/depth_%05d.png``, ``classSegmentation/classgt_%05d.png``,
``instanceSegmentation/instancegt_%05d.png``, ``forwardFlow/flow_%05d.png``.

Decisions where the spec is silent:
- Train ids are the 14 defined classes in the order of ``VKITTI2_CLASSES``; ``Undefined``
  (0,0,0) and any colour not in the table map to 255.
- Depth at the far plane (65535 cm, the sky) has no finite disparity: ``valid`` is False there.
- A collection is a frame t of Camera_0 whose next frame t+1 exists (stereo pair + next left
  frame), so stereo and flow use the same collections. The split is per scene and variation:
  the first ``train_fraction`` of the collections (in frame order) are ``train``, the rest
  ``val`` (contiguous blocks, so neighbouring frames never straddle the split); the default
  5/7 is the paper's 500 / 200 ratio.
- Instance classes: Truck, Car, Van; an instance's label is the train id of the class that
  covers most of its pixels in ``classgt``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from twins_rt.data._io import (check_task, frame_number, instances_from_ids, names_tuple, read_indexed, read_rgb,
                               read_unchanged, require_dir, same_size)

VKITTI2_CLASSES: tuple[str, ...] = (
    "Terrain", "Sky", "Tree", "Vegetation", "Building", "Road", "GuardRail", "TrafficSign",
    "TrafficLight", "Pole", "Misc", "Truck", "Car", "Van",
)
VKITTI2_COLORS: tuple[tuple[int, int, int], ...] = (
    (210, 0, 200), (90, 200, 255), (0, 199, 0), (90, 240, 0), (140, 140, 140), (100, 60, 100),
    (250, 100, 255), (255, 255, 0), (200, 200, 0), (255, 130, 0), (80, 80, 80), (160, 60, 60),
    (255, 127, 80), (0, 139, 139),
)
VKITTI2_THING_TRAIN_IDS: tuple[int, ...] = (11, 12, 13)
VKITTI2_SCENES: tuple[str, ...] = ("Scene01", "Scene02", "Scene06", "Scene18", "Scene20")
VKITTI2_VARIATIONS: tuple[str, ...] = (
    "clone", "fog", "morning", "overcast", "rain", "sunset",
    "15-deg-left", "15-deg-right", "30-deg-left", "30-deg-right",
)
FX = 725.0087
BASELINE_CM = 53.2725
FAR_PLANE_CM = 65535


def colors_to_train_ids(rgb: np.ndarray) -> np.ndarray:
    """Map an ``(H,W,3)`` uint8 RGB class image to ``(H,W)`` int64 train ids (255 elsewhere)."""
    code = (rgb[..., 0].astype(np.int64) << 16) | (rgb[..., 1].astype(np.int64) << 8) | rgb[..., 2].astype(np.int64)
    out = np.full(code.shape, 255, dtype=np.int64)
    for train_id, (r, g, b) in enumerate(VKITTI2_COLORS):
        out[code == ((r << 16) | (g << 8) | b)] = train_id
    return out


def decode_depth(depth_cm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """uint16 depth in cm -> (disparity px float32, valid bool): ``fx * baseline_cm / depth_cm``."""
    d = depth_cm.astype(np.float32)
    valid = (depth_cm > 0) & (depth_cm < FAR_PLANE_CM)
    disp = np.where(valid, FX * BASELINE_CM / np.maximum(d, 1.0), 0.0).astype(np.float32)
    return disp, valid


def decode_flow(bgr: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """vKITTI2 16-bit flow PNG as OpenCV reads it (BGR) -> (flow (2,H,W) float32 px, valid (H,W)).

    ``u = (2 R / 65535 - 1) (W - 1)``, ``v = (2 G / 65535 - 1) (H - 1)``, invalid where B == 0.
    """
    h, w = bgr.shape[:2]
    valid = bgr[..., 0] != 0
    u = (2.0 * bgr[..., 2].astype(np.float32) / 65535.0 - 1.0) * (w - 1)
    v = (2.0 * bgr[..., 1].astype(np.float32) / 65535.0 - 1.0) * (h - 1)
    flow = np.stack([u, v]).astype(np.float32)
    flow[:, ~valid] = 0.0
    return flow, valid


class VKITTI2(torch.utils.data.Dataset):
    """Virtual KITTI 2 collections (left t, right t, left t+1) as stereo or flow samples.

    Args:
        root: dataset root holding ``SceneXX/<variation>/frames/...``.
        task: ``"stereo"`` (Camera_0 / Camera_1 at t, disparity from Camera_0 depth) or
            ``"flow"`` (Camera_0 at t and t+1, Camera_0 forward flow).
        split: ``"train"``, ``"val"`` or ``"all"`` (see the module docstring).
        scenes, variations: which scenes / variations to list (missing ones raise).
        train_fraction: share of each scene's collections in ``train``.
        frame_step: keep every ``frame_step``-th collection (the paper uses 700 collections).
        semantic, instances: also read class / instance segmentation of Camera_0 at t.
        max_samples: keep the first ``max_samples`` collections.
    """

    num_classes = len(VKITTI2_CLASSES)
    class_names = VKITTI2_CLASSES
    thing_classes = VKITTI2_THING_TRAIN_IDS

    def __init__(
        self,
        root: str | Path,
        *,
        task: str = "stereo",
        split: str = "train",
        scenes: tuple[str, ...] = VKITTI2_SCENES,
        variations: tuple[str, ...] = ("clone",),
        train_fraction: float = 5 / 7,
        frame_step: int = 1,
        semantic: bool = True,
        instances: bool = False,
        max_samples: int | None = None,
    ) -> None:
        self.root = Path(root)
        self.task = check_task(task)
        if split not in ("train", "val", "all"):
            raise ValueError(f"split: expected 'train', 'val' or 'all', got {split!r}")
        if not 0.0 <= train_fraction <= 1.0:
            raise ValueError(f"train_fraction: expected a value in [0, 1], got {train_fraction}")
        if frame_step < 1:
            raise ValueError(f"frame_step: expected >= 1, got {frame_step}")
        scenes = names_tuple(scenes, "VKITTI2 scenes")
        variations = names_tuple(variations, "VKITTI2 variations")
        self.semantic = semantic
        self.instances = instances
        self.items: list[tuple[Path, int]] = []
        for scene in scenes:
            for var in variations:
                frames = require_dir(self.root / scene / var / "frames", "VKITTI2 frames")
                rgb_dir = require_dir(frames / "rgb" / "Camera_0", "VKITTI2 rgb")
                ids = sorted(frame_number(f, r"rgb_(\d{5})\.jpg", "VKITTI2 rgb") for f in rgb_dir.glob("rgb_*.jpg"))
                present = set(ids)
                coll = [i for i in ids if i + 1 in present][::frame_step]
                n_train = int(round(train_fraction * len(coll)))
                if split == "train":
                    coll = coll[:n_train]
                elif split == "val":
                    coll = coll[n_train:]
                self.items.extend((frames, i) for i in coll)
        if max_samples is not None:
            self.items = self.items[:max_samples]

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, index: int) -> dict:
        frames, i = self.items[index]
        cam0 = lambda mod, name: frames / mod / "Camera_0" / name  # noqa: E731
        ref = cam0("rgb", f"rgb_{i:05d}.jpg")
        target = read_rgb(ref, "VKITTI2 rgb")
        hw = tuple(target.shape[1:])

        def check(path: Path, arr) -> None:
            same_size("VKITTI2", ref, hw, path, tuple(arr.shape[-2:]) if torch.is_tensor(arr) else arr.shape[:2])

        sample: dict = {"target": target, "meta": {"dataset": "vkitti2", "name": f"{frames.parent}/{i:05d}"}}
        if self.task == "stereo":
            src = frames / "rgb" / "Camera_1" / f"rgb_{i:05d}.jpg"
            sample["source"] = read_rgb(src, "VKITTI2 rgb (Camera_1)")
            check(src, sample["source"])
            path = cam0("depth", f"depth_{i:05d}.png")
            depth = read_unchanged(path, "VKITTI2 depth", dtype=np.uint16, channels=1)
            check(path, depth)
            disp, valid = decode_depth(depth)
            sample["disparity"] = torch.from_numpy(disp)[None]
        else:
            src = cam0("rgb", f"rgb_{i + 1:05d}.jpg")
            sample["source"] = read_rgb(src, "VKITTI2 rgb (next frame)")
            check(src, sample["source"])
            path = cam0("forwardFlow", f"flow_{i:05d}.png")
            bgr = read_unchanged(path, "VKITTI2 forwardFlow", dtype=np.uint16, channels=3)
            check(path, bgr)
            flow, valid = decode_flow(bgr)
            sample["flow"] = torch.from_numpy(flow)
        sample["valid"] = torch.from_numpy(valid)[None]
        if self.semantic or self.instances:
            path = cam0("classSegmentation", f"classgt_{i:05d}.png")
            bgr = read_unchanged(path, "VKITTI2 classgt", dtype=np.uint8, channels=3)
            check(path, bgr)
            sem = colors_to_train_ids(bgr[..., ::-1])
            if self.semantic:
                sample["semantic"] = torch.from_numpy(sem)
            if self.instances:
                path = cam0("instanceSegmentation", f"instancegt_{i:05d}.png")
                ids = read_indexed(path, "VKITTI2 instancegt")
                check(path, ids)
                inst = instances_from_ids(ids, sem)
                keep = torch.tensor([int(l) in VKITTI2_THING_TRAIN_IDS for l in inst["labels"]], dtype=torch.bool)
                sample["instances"] = {"masks": inst["masks"][keep], "labels": inst["labels"][keep]}
        return sample
