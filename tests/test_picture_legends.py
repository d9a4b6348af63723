"""The loss curve and the pseudo-label picture carry legends that say what they show."""

from __future__ import annotations

import json

import cv2
import numpy as np
import torch


def test_loss_curve_names_each_term_with_its_last_value(tmp_path, monkeypatch):
    import matplotlib.axes

    from twins_rt.train.logs import LOSS_LABELS, plot_loss_curve

    log = tmp_path / "log.jsonl"
    log.write_text("".join(json.dumps({"step": s, "loss": 3.0 / s, "loss_geometry": 2.0 / s, "loss_nll": None})
                           + "\n" for s in range(1, 6)))
    seen = {}
    real = matplotlib.axes.Axes.legend

    def spy(self, *args, **kwargs):
        seen["labels"] = [t for t in self.get_legend_handles_labels()[1]]
        seen["kwargs"] = kwargs
        return real(self, *args, **kwargs)

    monkeypatch.setattr(matplotlib.axes.Axes, "legend", spy)
    png = plot_loss_curve(log, tmp_path / "curve.png")
    assert seen["labels"] == [f"{LOSS_LABELS['loss']}: 0.6", f"{LOSS_LABELS['loss_geometry']}: 0.4"]
    assert seen["kwargs"]["bbox_to_anchor"][0] > 1.0 and seen["kwargs"]["fontsize"] >= 10  # outside the axes
    img = cv2.imread(str(png))
    assert img.shape[1] > 800 and not list(tmp_path.glob("*.part-*"))


def test_pseudo_label_picture_has_a_legend_with_shares():
    from twins_rt import imaging as viz

    img = torch.full((3, 40, 60), 0.5)
    mask = torch.zeros(40, 60, dtype=torch.bool)
    mask[:, :15] = True  # 25 % selected
    pic = viz.mask_to_image(mask, img, alpha=0.3)
    bare = viz.mask_to_image(mask, img, legend=False)
    assert bare.shape == (40, 60, 3) and pic.shape[0] >= 40 and pic.shape[1] > 60 + 60  # the panel on the right
    assert not np.array_equal(bare[0, 0], bare[0, 59])  # not selected is tinted, not only darker
    panel = pic[:, 64:].astype(int)
    tint = bare[0, 59].astype(int)  # not selected, over mid grey: the legend's swatch is that colour
    assert (np.abs(panel - tint).max(-1) <= 1).sum() >= 100  # a 10x10 swatch, not a stray text pixel
