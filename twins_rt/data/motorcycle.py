"""The Middlebury 2014 motorcycle pair that scikit-image ships, as a one-sample geometry benchmark.

``skimage.data.stereo_motorcycle()`` gives the left and right images (741 x 500, RGB uint8)
and the left disparity (float32, ``inf`` where unknown: 7.3 % of the pixels; 7.2-59.9 px
elsewhere). This is the pair ``twins-rt demo`` scores; here it is a dataset, so
``twins-rt eval --data motorcycle`` scores it at its native size through the same
padding and metric code as every dataset (and ``--baseline sgbm`` beside it).

It is the test pair: :class:`~twins_rt.data.scenes3d.FlyingShapes` never uses it as a
texture, and no training config may name it.

Valid pixels: finite ground truth (> 0). Headline: EPE, D1, bad-2.0 (D1 as the KITTI
definition; bad-2.0 is Middlebury's).
"""

from __future__ import annotations

import numpy as np
import torch

from twins_rt.data._io import check_task
from twins_rt.errors import ConfigError


def load_motorcycle() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Left, right ``(H, W, 3)`` uint8 RGB and disparity ``(H, W)`` float32 (inf = unknown), from
    scikit-image's data: the one reader of the pair (``twins-rt demo`` and ``eval --data motorcycle``)."""
    try:
        from skimage import data
    except ImportError as exc:
        raise ConfigError("the Middlebury motorcycle pair comes with scikit-image's data: "
                          "pip install scikit-image") from exc
    left, right, disp = data.stereo_motorcycle()
    return np.asarray(left), np.asarray(right), np.asarray(disp, dtype=np.float32)


class Motorcycle(torch.utils.data.Dataset):
    """One sample: the motorcycle pair at its native 741 x 500 (see the module docstring)."""

    dataset = "motorcycle"
    metrics = ("epe", "d1", "bad2.0")

    def __init__(self, root: str | None = None, *, task: str = "stereo", split: str = "all",
                 geometry_labels: bool = True) -> None:
        if check_task(task) != "stereo":
            raise ValueError("Motorcycle: task: expected 'stereo' (a stereo pair), got 'flow'")
        if root is not None:
            raise ValueError(f"Motorcycle: root: expected None (the pair comes from scikit-image), got {root!r}")
        self.task = "stereo"
        self.geometry_labels = geometry_labels

    def __len__(self) -> int:
        return 1

    def __getitem__(self, index: int) -> dict:
        if index != 0:
            raise IndexError(f"Motorcycle: index: expected 0 (one pair), got {index}")
        left, right, disp = load_motorcycle()
        valid = np.isfinite(disp) & (disp > 0) & self.geometry_labels
        to = lambda img: torch.from_numpy(np.ascontiguousarray(img)).permute(2, 0, 1).float().div_(255.0)  # noqa: E731
        return {"target": to(left), "source": to(right),
                "disparity": torch.from_numpy(np.where(valid, disp, 0.0).astype(np.float32)[None]),
                "valid": torch.from_numpy(valid[None]), "meta": {"dataset": self.dataset, "name": "motorcycle"}}
