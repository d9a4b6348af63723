"""Metrics: EPE / D1 for geometry, mIoU / mFSc for semantic and mAP / AP50 for instance segmentation.

Decisions where the spec is silent:
- EPE and D1 accumulated over a split (:class:`GeometryMetric`) are pixel-weighted: the sum
  over every valid pixel of every image divided by the number of valid pixels (KITTI's D1-all
  over a benchmark); ``epe_d1`` on one batch is the same over the batch.
- F1 per class is ``2PR / (P + R)`` with ``P = TP / predicted``, ``R = TP / ground truth``,
  exactly as mmsegmentation's IoUMetric (data.md asks for it): NaN where ``P + R`` is 0 or
  undefined, i.e. for a class never hit (present or not), and left out of mFSc by nanmean.
  IoU is 0 for a present class never hit and NaN only for a class absent from both.
"""

from __future__ import annotations

import contextlib
import io
import math

import numpy as np
import torch


def _check_geometry(pred: torch.Tensor, gt: torch.Tensor, valid: torch.Tensor) -> None:
    if pred.ndim != 4 or pred.shape[1] not in (1, 2):
        raise ValueError(f"pred: expected (B,D,H,W) with D = 1 or 2, got {tuple(pred.shape)}")
    if gt.shape != pred.shape:
        raise ValueError(f"gt: expected the shape of pred {tuple(pred.shape)}, got {tuple(gt.shape)}")
    if valid.shape != (pred.shape[0], 1, *pred.shape[2:]):
        raise ValueError(f"valid: expected {(pred.shape[0], 1, *pred.shape[2:])}, got {tuple(valid.shape)}")


def _geometry_errors(pred: torch.Tensor, gt: torch.Tensor, valid: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    _check_geometry(pred, gt, valid)
    err = (pred.double() - gt.double()).norm(dim=1, keepdim=True)
    mag = gt.double().norm(dim=1, keepdim=True)
    outlier = (err > 3.0) & (err > 0.05 * mag)
    v = valid.bool()
    return err[v], outlier[v]


def epe_d1(pred: torch.Tensor, gt: torch.Tensor, valid: torch.Tensor) -> dict[str, float]:
    """End-point error and D1 (percent of valid pixels with error > 3 px AND > 5 % of |gt|).

    ``pred``, ``gt``: ``(B,D,H,W)`` (D = 1 disparity, 2 flow); ``valid``: ``(B,1,H,W)`` bool.
    Both are NaN when no pixel is valid.
    """
    err, out = _geometry_errors(pred, gt, valid)
    if err.numel() == 0:
        return {"epe": math.nan, "d1": math.nan}
    return {"epe": float(err.mean()), "d1": 100.0 * float(out.double().mean())}


class GeometryMetric:
    """Accumulate EPE / D1 and bad-k over a split (pixel-weighted, see the module docstring).

    ``bad{k}`` (e.g. ``bad2.0``, Middlebury's headline; ``bad1.0`` ETH3D's) is the percent of
    valid pixels whose end-point error exceeds ``k`` px, for every ``k`` in ``thresholds``.
    """

    def __init__(self, thresholds: tuple[float, ...] = (1.0, 2.0, 3.0)) -> None:
        self.thresholds = tuple(float(t) for t in thresholds)
        self.err_sum = 0.0
        self.out_sum = 0
        self.bad_sum = [0] * len(self.thresholds)
        self.count = 0

    def update(self, pred: torch.Tensor, gt: torch.Tensor, valid: torch.Tensor) -> None:
        err, out = _geometry_errors(pred, gt, valid)
        self.err_sum += float(err.sum())
        self.out_sum += int(out.sum())
        for i, t in enumerate(self.thresholds):
            self.bad_sum[i] += int((err > t).sum())
        self.count += int(err.numel())

    def compute(self) -> dict[str, float]:
        bad = {f"bad{t:.1f}": (100.0 * b / self.count if self.count else math.nan)
               for t, b in zip(self.thresholds, self.bad_sum)}
        if self.count == 0:
            return {"epe": math.nan, "d1": math.nan, **bad, "pixels": 0}
        return {"epe": self.err_sum / self.count, "d1": 100.0 * self.out_sum / self.count, **bad, "pixels": self.count}


class SegmentationMetric:
    """Confusion matrix over a split; mIoU and mFSc in percent (mmsegmentation's IoUMetric).

    ``update(pred, gt)`` takes ``(B,H,W)`` integer tensors; pixels where ``gt == ignore_index``
    are skipped; predictions outside ``[0, num_classes)`` count as wrong for the gt class.
    """

    def __init__(self, num_classes: int, ignore_index: int = 255) -> None:
        if num_classes < 1:
            raise ValueError(f"num_classes: expected >= 1, got {num_classes}")
        self.num_classes = num_classes
        self.ignore_index = ignore_index
        self.confusion = torch.zeros(num_classes, num_classes, dtype=torch.int64)  # rows gt, cols pred
        self.out_of_range = torch.zeros(num_classes, dtype=torch.int64)  # per gt class: predictions outside [0, n)

    def update(self, pred: torch.Tensor, gt: torch.Tensor) -> None:
        if pred.shape != gt.shape:
            raise ValueError(f"pred: expected the shape of gt {tuple(gt.shape)}, got {tuple(pred.shape)}")
        if pred.is_floating_point() or gt.is_floating_point():
            raise ValueError(f"pred, gt: expected integer tensors, got {pred.dtype} and {gt.dtype}")
        n = self.num_classes
        gt = gt.detach().reshape(-1).cpu().long()
        pred = pred.detach().reshape(-1).cpu().long()
        keep = gt != self.ignore_index
        gt, pred = gt[keep], pred[keep]
        if ((gt < 0) | (gt >= n)).any():
            raise ValueError(f"gt: expected ids in [0, {n}) or {self.ignore_index}, got {sorted(set(gt[(gt < 0) | (gt >= n)].tolist()))[:5]}")
        in_range = (pred >= 0) & (pred < n)
        self.confusion += torch.bincount(gt[in_range] * n + pred[in_range], minlength=n * n).reshape(n, n)
        # out-of-range predictions: false negatives of the gt class only
        self.out_of_range += torch.bincount(gt[~in_range], minlength=n)

    def reset(self) -> None:
        self.confusion.zero_()
        self.out_of_range.zero_()

    def compute(self) -> dict:
        cm = self.confusion.double()
        tp = cm.diag()
        fp = cm.sum(0) - tp
        fn = cm.sum(1) - tp + self.out_of_range.double()
        with np.errstate(invalid="ignore", divide="ignore"):
            iou = (tp / (tp + fp + fn)).numpy()
            # as mmsegmentation's IoUMetric: P = TP / predicted area, R = TP / gt area,
            # F1 = 2PR / (P + R): NaN where P + R = 0 (e.g. a present class never hit), and
            # nanmean leaves those out of mFSc
            precision = tp / (tp + fp)
            recall = tp / (tp + fn)
            fsc = (2 * precision * recall / (precision + recall)).numpy()
        present = ~np.isnan(iou)
        miou = 100.0 * float(np.nanmean(iou)) if present.any() else math.nan
        # NaN (no warning) when every present class has P + R = 0: no F1 is defined
        mfsc = 100.0 * float(np.nanmean(fsc)) if (~np.isnan(fsc)).any() else math.nan
        return {
            "miou": miou,
            "mfsc": mfsc,
            "iou": [100.0 * float(x) for x in iou],
            "fsc": [100.0 * float(x) for x in fsc],
        }


def _rle(mask: np.ndarray) -> dict:
    from pycocotools import mask as mask_utils

    return mask_utils.encode(np.asfortranarray(mask.astype(np.uint8)))


def _as_np(x) -> np.ndarray:
    return x.detach().cpu().numpy() if torch.is_tensor(x) else np.asarray(x)


def mask_ap(predictions: list[dict], targets: list[dict], *, max_dets: int = 100) -> dict[str, float]:
    """COCO mask AP@[.5:.95] and AP@.5 (percent) through pycocotools (``iouType="segm"``).

    ``predictions``: per image ``dict(masks (N,H,W) bool, labels (N,), scores (N,))``;
    ``targets``: per image ``dict(masks (M,H,W) bool, labels (M,))``. Masks are RLE-encoded
    with ``pycocotools.mask.encode``. Returns NaN when there is no ground-truth instance and
    0 when there are instances but no predictions. ``max_dets`` is the per-image detection
    limit of the AP (COCO's 100).
    """
    from pycocotools import mask as mask_utils
    from pycocotools.coco import COCO
    from pycocotools.cocoeval import COCOeval

    if len(predictions) != len(targets):
        raise ValueError(f"predictions: expected one entry per target image ({len(targets)}), got {len(predictions)}")
    images, gt_anns, dt_anns, cats = [], [], [], set()
    for img_id, (pred, tgt) in enumerate(zip(predictions, targets), start=1):
        tmasks, tlabels = _as_np(tgt["masks"]).astype(bool), _as_np(tgt["labels"]).astype(np.int64)
        pm = _as_np(pred["masks"])
        if tmasks.ndim == 3:
            h, w = tmasks.shape[-2:]
        elif pm.ndim == 3:
            h, w = pm.shape[-2:]
        elif len(tmasks) == 0 and len(pm) == 0:
            continue  # an image with neither instances nor detections adds nothing to AP
        else:
            raise ValueError(f"targets[{img_id - 1}]['masks']: expected (N, H, W) masks, got shape {tmasks.shape}")
        images.append({"id": img_id, "height": int(h), "width": int(w)})
        for m, lab in zip(tmasks, tlabels):
            rle = _rle(m)
            gt_anns.append({
                "id": len(gt_anns) + 1, "image_id": img_id, "category_id": int(lab) + 1, "segmentation": rle,
                "area": float(mask_utils.area(rle)), "bbox": mask_utils.toBbox(rle).tolist(), "iscrowd": 0,
            })
            cats.add(int(lab) + 1)
        pmasks, plabels, pscores = (_as_np(pred[k]) for k in ("masks", "labels", "scores"))
        if not (len(pmasks) == len(plabels) == len(pscores)):
            raise ValueError(f"predictions[{img_id - 1}]: masks, labels, scores differ in length: {len(pmasks)}, {len(plabels)}, {len(pscores)}")
        for m, lab, sc in zip(pmasks.astype(bool), plabels.astype(np.int64), pscores.astype(np.float64)):
            dt_anns.append({"image_id": img_id, "category_id": int(lab) + 1, "segmentation": _rle(m), "score": float(sc)})
            cats.add(int(lab) + 1)
    if not gt_anns:
        return {"map": math.nan, "ap50": math.nan}
    if not dt_anns:
        return {"map": 0.0, "ap50": 0.0}
    coco_gt = COCO()
    coco_gt.dataset = {"info": {}, "images": images, "annotations": gt_anns, "categories": [{"id": c, "name": str(c)} for c in sorted(cats)]}
    with contextlib.redirect_stdout(io.StringIO()):
        coco_gt.createIndex()
        coco_dt = coco_gt.loadRes(dt_anns)
        ev = COCOeval(coco_gt, coco_dt, iouType="segm")
        ev.params.maxDets = [1, 10, max_dets]
        ev.evaluate()
        ev.accumulate()
        ev.summarize()
    ap, ap50 = float(ev.stats[0]), float(ev.stats[1])
    return {"map": 100.0 * max(ap, 0.0), "ap50": 100.0 * max(ap50, 0.0)}
