"""OpenCV ``StereoSGBM`` as a baseline beside the model in ``twins-rt eval`` (``--baseline sgbm``).

Settings (:class:`SGBMSettings`), from OpenCV's documentation of ``cv::StereoSGBM``
(https://docs.opencv.org/4.x/d2/d85/classcv_1_1StereoSGBM.html) and its sample
``samples/cpp/stereo_match.cpp``:
- ``mode = MODE_SGBM_3WAY`` (the sample's ``sgbm3way``; the docs' faster variant of the
  5-direction SGBM), ``blockSize = 3`` (the sample's default for SGBM; the docs: odd,
  "normally in the 3..11 range"), colour input (``cn = 3``);
- ``P1 = 8 * cn * blockSize**2``, ``P2 = 32 * cn * blockSize**2``: the docs' "reasonably good" values;
- ``uniquenessRatio = 10`` (docs: "5-15 range is usually good enough"), ``speckleWindowSize = 100``
  (docs: "50-200"), ``speckleRange = 2`` (docs: "1 or 2 is good enough"; OpenCV multiplies it by 16),
  ``disp12MaxDiff = 1`` (the sample's left-right check), ``preFilterCap = 63`` (the sample's);
- ``minDisparity = 0``; ``numDisparities`` a multiple of 16 covering the pair's range: the
  dataset's ``ndisp`` (Middlebury's calib.txt, given to every method), else the smallest
  multiple of 16 above the largest valid ground-truth disparity (the bound Middlebury
  states as ndisp), else the sample's rule ``(W / 8 + 15) & -16``.

Decisions:
- Native size, no resizing: SGBM runs on the pair as it is. The images are padded on the
  LEFT by ``numDisparities`` columns (replicated border) and the result cropped back,
  because SGBM leaves the first ``minDisparity + numDisparities`` columns of its input
  without a disparity; padded, those columns get SGBM's own estimate instead of a band of holes.
- Holes (pixels SGBM marks invalid: uniqueness, left-right check, speckle filter) count as
  errors: they are scored as a prediction of 0 px ("no disparity"), so their error is the
  ground-truth disparity itself, through the same :class:`~twins_rt.metrics.GeometryMetric`
  as the model (EPE, D1, bad-k). Where the ground truth exceeds 3 px (every valid pixel of
  the motorcycle pair: 7.2-59.9 px) a hole is an outlier of D1 and of bad-2.0 by construction.
  ``holes`` reports their share of the valid pixels (percent).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from twins_rt.metrics import GeometryMetric

BASELINES = ("sgbm",)


@dataclass
class SGBMSettings:
    """``cv2.StereoSGBM_create`` arguments (see the module docstring for where each comes from)."""

    block_size: int = 3
    uniqueness_ratio: int = 10
    speckle_window_size: int = 100
    speckle_range: int = 2
    disp12_max_diff: int = 1
    pre_filter_cap: int = 63
    num_disparities: int | None = None  # None: from the dataset / ground truth (module docstring)

    def __post_init__(self) -> None:
        if self.block_size < 1 or self.block_size % 2 == 0:
            raise ValueError(f"SGBMSettings.block_size: expected an odd integer >= 1, got {self.block_size}")
        if self.num_disparities is not None and (self.num_disparities < 16 or self.num_disparities % 16):
            raise ValueError(f"SGBMSettings.num_disparities: expected a positive multiple of 16, got {self.num_disparities}")


def num_disparities_for(width: int, *, gt_max: float | None = None, ndisp: int | None = None) -> int:
    """The search range (multiple of 16): ``ndisp`` rounded up, else above ``gt_max``, else ``(W / 8 + 15) & -16``."""
    if ndisp is not None and ndisp > 0:
        return int(math.ceil(ndisp / 16.0) * 16)
    if gt_max is not None and math.isfinite(gt_max) and gt_max > 0:
        return int(math.floor(gt_max / 16.0) * 16 + 16)
    return max(16, ((width // 8) + 15) & -16)


def _to_uint8(img: torch.Tensor) -> np.ndarray:
    """``(3, H, W)`` float RGB in [0, 1] -> ``(H, W, 3)`` uint8 BGR (OpenCV's order)."""
    rgb = (img.detach().float().clamp(0, 1) * 255.0 + 0.5).to(torch.uint8).permute(1, 2, 0).cpu().numpy()
    return np.ascontiguousarray(rgb[..., ::-1])


def sgbm_disparity(left: torch.Tensor, right: torch.Tensor, *, num_disparities: int,
                   settings: SGBMSettings = SGBMSettings()) -> tuple[torch.Tensor, torch.Tensor]:
    """SGBM on one pair ``(3, H, W)`` at its own size: disparity ``(1, H, W)`` px (0 at holes) and holes ``(1, H, W)`` bool."""
    import cv2

    if left.shape != right.shape or left.ndim != 3 or left.shape[0] != 3:
        raise ValueError(f"sgbm_disparity: left / right: expected two (3, H, W) images, got {tuple(left.shape)} "
                         f"and {tuple(right.shape)}")
    if num_disparities < 16 or num_disparities % 16:
        raise ValueError(f"sgbm_disparity: num_disparities: expected a positive multiple of 16, got {num_disparities}")
    cn, bs = 3, settings.block_size
    matcher = cv2.StereoSGBM_create(
        minDisparity=0, numDisparities=num_disparities, blockSize=bs, P1=8 * cn * bs * bs, P2=32 * cn * bs * bs,
        disp12MaxDiff=settings.disp12_max_diff, preFilterCap=settings.pre_filter_cap,
        uniquenessRatio=settings.uniqueness_ratio, speckleWindowSize=settings.speckle_window_size,
        speckleRange=settings.speckle_range, mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY)
    pad = num_disparities
    l8 = cv2.copyMakeBorder(_to_uint8(left), 0, 0, pad, 0, cv2.BORDER_REPLICATE)
    r8 = cv2.copyMakeBorder(_to_uint8(right), 0, 0, pad, 0, cv2.BORDER_REPLICATE)
    raw = matcher.compute(l8, r8)[:, pad:]  # int16, 16 x disparity; (minDisparity - 1) * 16 = -16 at holes
    holes = raw < 0
    disp = np.where(holes, 0.0, raw.astype(np.float32) / 16.0).astype(np.float32)
    return torch.from_numpy(disp)[None], torch.from_numpy(holes)[None]


class SGBMBaseline:
    """Accumulate SGBM's EPE / D1 / bad-k over a split, on the pairs the model sees (see the module docstring)."""

    name = "sgbm"

    def __init__(self, settings: SGBMSettings = SGBMSettings(), *, ndisp: int | None = None) -> None:
        self.settings = settings
        self.ndisp = ndisp
        self.metric = GeometryMetric()
        self.hole_sum = 0
        self.last: torch.Tensor | None = None  # the last batch's predictions (B, 1, H, W), for pictures

    def update(self, batch: dict) -> torch.Tensor:
        """Run SGBM on every pair of a collated stereo batch, score it; returns the predictions ``(B, 1, H, W)``."""
        if "disparity" not in batch:
            raise ValueError("--baseline sgbm: expected a stereo dataset (disparity ground truth), got a flow dataset")
        preds = []
        for b in range(batch["target"].shape[0]):
            gt, valid = batch["disparity"][b], batch["valid"][b]
            meta = batch.get("meta", [{}] * (b + 1))[b] or {}
            nd = self.settings.num_disparities or num_disparities_for(
                batch["target"].shape[-1], gt_max=float(gt[valid].max()) if valid.any() else None,
                ndisp=meta.get("ndisp", self.ndisp))
            pred, holes = sgbm_disparity(batch["target"][b], batch["source"][b], num_disparities=nd,
                                         settings=self.settings)
            self.metric.update(pred[None], gt[None], valid[None])
            self.hole_sum += int((holes & valid.bool()).sum())
            preds.append(pred)
        self.last = torch.stack(preds)
        return self.last

    def compute(self) -> dict:
        g = self.metric.compute()
        out = {k: v for k, v in g.items() if k != "pixels"}
        out["holes"] = 100.0 * self.hole_sum / g["pixels"] if g["pixels"] else math.nan
        out["settings"] = {k: getattr(self.settings, k) for k in self.settings.__dataclass_fields__}
        return out


def make_baseline(name: str | None) -> SGBMBaseline | None:
    """The baseline ``name`` names (None: none); an unknown name raises naming the choices."""
    if name is None:
        return None
    if name not in BASELINES:
        raise ValueError(f"baseline: expected one of {BASELINES}, got {name!r}")
    return SGBMBaseline()
