"""Evaluation: metrics (EPE / D1, mIoU / mFSc, mask mAP / AP50), pictures and the evaluation loop."""

from twins_rt.metrics import GeometryMetric, SegmentationMetric, epe_d1, mask_ap
from twins_rt.eval.runner import EvalConfig, evaluate

__all__ = ["epe_d1", "SegmentationMetric", "GeometryMetric", "mask_ap", "evaluate", "EvalConfig"]
