"""Cityscapes (stereo pairs, next left frame from ``leftImg8bit_sequence``, gtFine labels).

Layout: ``<root>/<type>/<split>/<city>/<city>_<seq>_<frame>_<type><ext>`` with types
``leftImg8bit``, ``rightImg8bit``, ``disparity``, ``camera`` (json) and ``gtFine``
(``_gtFine_labelIds.png``, ``_gtFine_instanceIds.png``); the next frame is
``leftImg8bit_sequence/<split>/<city>/<city>_<seq>_<frame+1>_leftImg8bit.png``.

Decisions where the spec is silent:
- Cityscapes has no correspondence ground truth (its ``disparity`` maps come from SGM), so
  by default samples carry a zero geometry map with ``valid`` all False, as the paper uses
  Cityscapes for semi-supervised training. ``geometry_labels=True`` reads the SGM
  disparity (``d = (p - 1) / 256`` for ``p > 0``) and the camera json (fx, baseline in
  ``sample["meta"]``); there is never a flow label.
- The next frame is only read for ``task="flow"``; with ``task="stereo"`` and
  ``require_next=True`` the collection is still only listed when the next frame exists,
  so stereo and flow see the same collections (the paper's image collections).
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import torch

from twins_rt.data._io import (check_task, instances_from_ids, label_ids, read_indexed, read_json, read_rgb, read_unchanged,
                               require_dir, same_size)
from twins_rt.errors import DataError

# (name, labelId, trainId) for the 19 evaluated classes; every other label id maps to 255.
CITYSCAPES_CLASSES: tuple[str, ...] = (
    "road", "sidewalk", "building", "wall", "fence", "pole", "traffic light", "traffic sign",
    "vegetation", "terrain", "sky", "person", "rider", "car", "truck", "bus", "train",
    "motorcycle", "bicycle",
)
_LABEL_IDS = (7, 8, 11, 12, 13, 17, 19, 20, 21, 22, 23, 24, 25, 26, 27, 28, 31, 32, 33)
#: instance classes (label ids): person, rider, car, truck, bus, train, motorcycle, bicycle
CITYSCAPES_INSTANCE_LABEL_IDS: tuple[int, ...] = (24, 25, 26, 27, 28, 31, 32, 33)
#: train ids of the 8 instance classes (11..18)
CITYSCAPES_THING_TRAIN_IDS: tuple[int, ...] = tuple(range(11, 19))


def label_id_to_train_id_lut() -> np.ndarray:
    """Lookup table (256,) uint8: Cityscapes label id -> train id, 255 for ignored ids."""
    lut = np.full(256, 255, dtype=np.uint8)
    for train_id, label_id in enumerate(_LABEL_IDS):
        lut[label_id] = train_id
    return lut


LABEL_TO_TRAIN = label_id_to_train_id_lut()


def decode_instance_ids(inst: np.ndarray) -> tuple[np.ndarray, dict[int, int]]:
    """Cityscapes ``instanceIds``: ``labelId * 1000 + k`` for instances, the plain label id below 1000.

    Returns the id map with non-instances set to 0 and a dict instance id -> train id (only
    instance classes are kept).
    """
    inst = inst.astype(np.int64)
    return keep_instance_classes(np.where(inst >= 1000, inst, 0), 1000)


def keep_instance_classes(ids: np.ndarray, divisor: int) -> tuple[np.ndarray, dict[int, int]]:
    """``ids`` (0 = none, label id = ``id // divisor``) -> (ids with non-instance classes set
    to 0, instance id -> train id). Shared by the Cityscapes and KITTI instance encodings."""
    labels = {}
    for v in np.unique(ids):
        if v == 0:
            continue
        label_id = int(v) // divisor
        if label_id in CITYSCAPES_INSTANCE_LABEL_IDS:
            labels[int(v)] = int(LABEL_TO_TRAIN[label_id])
        else:
            ids[ids == v] = 0
    return ids, labels


class Cityscapes(torch.utils.data.Dataset):
    """Cityscapes stereo / flow collections with gtFine semantic and instance labels.

    Args:
        root: dataset root holding ``leftImg8bit/``, ``rightImg8bit/``, ``gtFine/`` ...
        split: ``"train"``, ``"val"`` or ``"test"`` (a folder name under each type).
        task: ``"stereo"`` (target left, source right) or ``"flow"`` (left t, left t+1).
        geometry_labels: read SGM disparity + camera json as geometry labels (stereo only).
        semantic, instances: read ``gtFine_labelIds`` / ``gtFine_instanceIds``.
        require_next: list only collections whose next left frame exists.
        max_samples: keep the first ``max_samples`` collections (sorted by name).
    """

    num_classes = 19
    class_names = CITYSCAPES_CLASSES
    thing_classes = CITYSCAPES_THING_TRAIN_IDS

    def __init__(
        self,
        root: str | Path,
        *,
        split: str = "train",
        task: str = "stereo",
        geometry_labels: bool = False,
        semantic: bool = True,
        instances: bool = False,
        require_next: bool = True,
        max_samples: int | None = None,
    ) -> None:
        self.root = Path(root)
        self.split = split
        self.task = check_task(task)
        if geometry_labels and task == "flow":
            raise ValueError("geometry_labels: Cityscapes has no flow labels; expected False for task='flow', got True")
        self.geometry_labels = geometry_labels
        self.semantic = semantic
        self.instances = instances
        left_dir = require_dir(self.root / "leftImg8bit" / split, "Cityscapes left images")
        stems = []
        for f in sorted(left_dir.glob("*/*_leftImg8bit.png")):
            stem = f.name[: -len("_leftImg8bit.png")]
            if re.fullmatch(r"[^_/]+_\d+_\d+", stem) is None:
                raise DataError(f"Cityscapes left images: unexpected file name {f} (expected "
                                "<city>_<seq>_<frame>_leftImg8bit.png); move stray files out of the dataset folder")
            if require_next or task == "flow":
                if not self._path("leftImg8bit_sequence", self._next_stem(stem), "leftImg8bit.png").is_file():
                    continue
            stems.append(stem)
        if not stems:
            raise FileNotFoundError(
                f"Cityscapes: no collections under {left_dir}"
                + (" with a next frame in leftImg8bit_sequence/" if require_next or task == "flow" else "")
            )
        self.stems = stems[:max_samples] if max_samples is not None else stems

    @staticmethod
    def _next_stem(stem: str) -> str:
        city, seq, frame = stem.rsplit("_", 2)
        return f"{city}_{seq}_{int(frame) + 1:0{len(frame)}d}"

    def _path(self, kind: str, stem: str, suffix: str) -> Path:
        city = stem.rsplit("_", 2)[0]
        return self.root / kind / self.split / city / f"{stem}_{suffix}"

    def __len__(self) -> int:
        return len(self.stems)

    def __getitem__(self, index: int) -> dict:
        stem = self.stems[index]
        ref = self._path("leftImg8bit", stem, "leftImg8bit.png")
        target = read_rgb(ref, "Cityscapes leftImg8bit")
        if self.task == "stereo":
            src = self._path("rightImg8bit", stem, "rightImg8bit.png")
            source = read_rgb(src, "Cityscapes rightImg8bit")
        else:
            src = self._path("leftImg8bit_sequence", self._next_stem(stem), "leftImg8bit.png")
            source = read_rgb(src, "Cityscapes next frame")
        _, h, w = target.shape

        def check(path: Path, arr) -> None:
            same_size("Cityscapes", ref, (h, w), path, tuple(arr.shape[-2:]) if torch.is_tensor(arr) else arr.shape[:2])

        check(src, source)
        sample: dict = {"target": target, "source": source, "meta": {"dataset": "cityscapes", "name": stem}}
        key, dims = ("disparity", 1) if self.task == "stereo" else ("flow", 2)
        if self.geometry_labels:
            path = self._path("disparity", stem, "disparity.png")
            p = read_unchanged(path, "Cityscapes disparity", dtype=np.uint16, channels=1)
            check(path, p)
            p = p.astype(np.float32)
            sample["disparity"] = torch.from_numpy(np.where(p > 0, (p - 1.0) / 256.0, 0.0).astype(np.float32))[None]
            sample["valid"] = torch.from_numpy(p > 0)[None]
            cam = read_json(self._path("camera", stem, "camera.json"), "Cityscapes camera",
                            (("intrinsic", "fx"), ("extrinsic", "baseline")))
            sample["meta"].update(fx=cam["fx"], baseline=cam["baseline"])
        else:
            sample[key] = torch.zeros(dims, h, w)
            sample["valid"] = torch.zeros(1, h, w, dtype=torch.bool)
        sem = None
        if self.semantic or self.instances:
            path = self._path("gtFine", stem, "gtFine_labelIds.png")
            ids = label_ids(read_indexed(path, "Cityscapes gtFine_labelIds"), path, "Cityscapes gtFine_labelIds")
            check(path, ids)
            sem = LABEL_TO_TRAIN[ids]
            if self.semantic:
                sample["semantic"] = torch.from_numpy(sem.astype(np.int64))
        if self.instances:
            path = self._path("gtFine", stem, "gtFine_instanceIds.png")
            raw = read_indexed(path, "Cityscapes gtFine_instanceIds")
            check(path, raw)
            ids, labels = decode_instance_ids(raw)
            sample["instances"] = instances_from_ids(ids, sem, labels=labels)
        return sample
