"""Metrics against hand-computed cases; pictures are written."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from twins_rt.eval import SegmentationMetric, epe_d1, mask_ap
from twins_rt.eval import visualize as viz
from twins_rt.metrics import GeometryMetric


def test_epe_d1_disparity():
    gt = torch.tensor([[10.0, 100.0, 1.0, 50.0]]).view(1, 1, 1, 4)
    pred = torch.tensor([[14.0, 104.0, 1.5, 0.0]]).view(1, 1, 1, 4)
    valid = torch.tensor([[True, True, True, False]]).view(1, 1, 1, 4)
    # errors 4 (outlier: > 3 and > 0.5), 4 (not: 4 < 5 % of 100), 0.5 (not); the last is invalid
    r = epe_d1(pred, gt, valid)
    assert r["epe"] == pytest.approx(8.5 / 3) and r["d1"] == pytest.approx(100 / 3)
    assert math.isnan(epe_d1(pred, gt, torch.zeros_like(valid))["epe"])


def test_epe_d1_flow_and_accumulation():
    gt = torch.zeros(2, 2, 1, 2)
    gt[0, :, 0, 0] = torch.tensor([3.0, 4.0])  # |gt| = 5
    gt[1, :, 0, :] = 100.0
    pred = gt.clone()
    pred[0, :, 0, 0] = 0.0  # error 5: outlier
    pred[1, 0, 0, 1] += 6.0  # error 6 < 5 % of 141: not
    valid = torch.ones(2, 1, 1, 2, dtype=torch.bool)
    r = epe_d1(pred, gt, valid)
    assert r["epe"] == pytest.approx(11 / 4) and r["d1"] == pytest.approx(25.0)
    acc = GeometryMetric()
    acc.update(pred[:1], gt[:1], valid[:1])
    acc.update(pred[1:], gt[1:], valid[1:])
    assert acc.compute()["epe"] == pytest.approx(11 / 4) and acc.compute()["d1"] == pytest.approx(25.0)
    with pytest.raises(ValueError, match="valid"):
        epe_d1(pred, gt, valid[:, :, :, :1])


def test_segmentation_metric():
    m = SegmentationMetric(3)
    gt = torch.tensor([[0, 0, 1, 1, 255, 2]])
    pred = torch.tensor([[0, 1, 1, 1, 0, 1]])
    m.update(pred[None], gt[None])
    # class 0: TP 1, FP 0, FN 1 -> IoU 1/2, F1 2/3; class 1: TP 2, FP 2, FN 0 -> 1/2, 2/3;
    # class 2: TP 0, FN 1 -> IoU 0, F1 NaN (P = 0/0, as mmsegmentation), left out of mFSc
    r = m.compute()
    assert r["iou"] == pytest.approx([50.0, 50.0, 0.0])
    assert r["fsc"][:2] == pytest.approx([200 / 3, 200 / 3]) and math.isnan(r["fsc"][2])
    assert r["miou"] == pytest.approx(100 / 3) and r["mfsc"] == pytest.approx(200 / 3)
    # accumulation over the split, and classes absent everywhere are left out (nanmean)
    m2 = SegmentationMetric(4)
    m2.update(torch.tensor([[[0, 1]]]), torch.tensor([[[0, 1]]]))
    m2.update(torch.tensor([[[1, 1]]]), torch.tensor([[[0, 1]]]))
    r2 = m2.compute()
    assert math.isnan(r2["iou"][3]) and r2["iou"][:2] == pytest.approx([50.0, 200 / 3])
    assert r2["miou"] == pytest.approx((50 + 200 / 3) / 2)
    with pytest.raises(ValueError, match="gt"):
        m2.update(torch.tensor([[[0]]]), torch.tensor([[[7]]]))


def _box(h0, h1, w0, w1, size=(20, 20)):
    m = torch.zeros(size, dtype=torch.bool)
    m[h0:h1, w0:w1] = True
    return m


def test_mask_ap():
    gt = {"masks": torch.stack([_box(0, 10, 0, 10), _box(12, 18, 12, 18)]), "labels": torch.tensor([0, 1])}
    perfect = {"masks": gt["masks"].clone(), "labels": gt["labels"].clone(), "scores": torch.tensor([0.9, 0.8])}
    r = mask_ap([perfect], [gt])
    assert r["map"] == pytest.approx(100.0) and r["ap50"] == pytest.approx(100.0)
    # one instance, IoU 0.62 -> matched at thresholds .50, .55, .60 of ten; an extra low-score
    # false positive ranked after the hit leaves the precision at recall 1 unchanged.
    one = {"masks": _box(0, 10, 0, 10)[None], "labels": torch.tensor([3])}
    part = _box(0, 6, 0, 10)
    part[6, :2] = True  # 62 of the 100 gt pixels
    pred = {"masks": torch.stack([part, _box(15, 20, 15, 20)]), "labels": torch.tensor([3, 3]), "scores": torch.tensor([0.9, 0.1])}
    r = mask_ap([pred], [one])
    assert r["ap50"] == pytest.approx(100.0) and r["map"] == pytest.approx(30.0)
    empty = {"masks": torch.zeros(0, 20, 20, dtype=torch.bool), "labels": torch.zeros(0), "scores": torch.zeros(0)}
    assert mask_ap([empty], [one]) == {"map": 0.0, "ap50": 0.0}
    assert math.isnan(mask_ap([pred], [{"masks": torch.zeros(0, 20, 20, dtype=torch.bool), "labels": torch.zeros(0)}])["map"])
    with pytest.raises(ValueError, match="predictions"):
        mask_ap([pred, pred], [one])


def test_pictures(tmp_path):
    img = torch.rand(3, 16, 24)
    d = torch.rand(1, 16, 24) * 10
    f = torch.randn(2, 16, 24)
    assert viz.disparity_to_color(d, valid=d > 5).shape == (16, 24, 3)
    fc = viz.flow_to_color(f)
    assert fc.dtype == np.uint8 and fc.shape == (16, 24, 3)
    assert (viz.flow_to_color(torch.zeros(2, 4, 4)) == 255).all()  # zero flow is white
    sem = torch.randint(0, 19, (16, 24))
    sem[0] = 255
    ov = viz.segmentation_overlay(img, sem, num_classes=19)
    assert np.array_equal(ov[0], viz.image_to_uint8(img)[0])
    for name, pic in {
        "seg": ov, "unc": viz.uncertainty_to_color(d), "mask": viz.mask_to_image(d > 5, img),
        "inst": viz.instance_overlay(img, torch.stack([d[0] > 5])), "flow": fc,
    }.items():
        assert viz.write_png(tmp_path / f"{name}.png", pic).stat().st_size > 0


def test_mfsc_matches_mmsegmentation_formula():
    # the reviewer's case: gt [0,0,1,1], pred [0,0,0,2]; mmseg: class 0 P 2/3 R 1 -> F1 0.8,
    # class 1 never predicted -> NaN, class 2 never in gt -> P 0 R NaN -> NaN; mFSc 80
    m = SegmentationMetric(3)
    m.update(torch.tensor([[[0, 0, 0, 2]]]), torch.tensor([[[0, 0, 1, 1]]]))
    r = m.compute()
    assert r["mfsc"] == pytest.approx(80.0)
    assert math.isnan(r["fsc"][1]) and math.isnan(r["fsc"][2])


def test_mask_ap_and_threshold_edge_cases():
    from twins_rt.eval import mask_ap
    from twins_rt.train import quantile_threshold

    empty = {"masks": [], "labels": [], "scores": []}
    gt = {"masks": _box(2, 8, 2, 8)[None], "labels": torch.tensor([1])}
    det = {"masks": _box(2, 8, 2, 8)[None], "labels": torch.tensor([1]), "scores": torch.tensor([0.9])}
    r = mask_ap([empty, det], [{"masks": [], "labels": []}, gt])  # an image with nothing at all is skipped
    assert r["map"] == pytest.approx(100.0)
    with pytest.raises(ValueError, match="u: expected at least one pixel"):
        quantile_threshold(torch.zeros(2, 1, 0, 4), 0.5)
