"""Run a model over a dataset: metrics as JSON, pictures as PNG.

The model follows ``spec/model.md``: ``model(target, source, iters=K)`` returns
``geometry`` (list of K full-resolution maps), ``uncertainty``, ``pred_logits``,
``pred_masks``; ``model.postprocess(out)`` gives ``{"semantic": (B,H,W)}`` or
``{"instances": [...]}``.

Decisions: inputs are padded (replicate) on the right and bottom to multiples of 32 and
every output is cropped back, so datasets of any size evaluate at full resolution; the
geometry metric uses the LAST iteration; pictures (``num_pictures`` first images) are the
target image, geometry prediction and ground truth (colour maps on a shared scale),
uncertainty, the pseudo-label mask at ``alpha`` and the segmentation / instance overlay.
"""

from __future__ import annotations

import json
import logging
import math
import time
from dataclasses import dataclass
from pathlib import Path

import torch
import torch.nn.functional as F

from twins_rt.data.augment import collate
from twins_rt.eval import visualize as viz
from twins_rt.eval.metrics import GeometryMetric, SegmentationMetric, mask_ap

log = logging.getLogger(__name__)


@dataclass
class EvalConfig:
    """Settings of :func:`evaluate`."""

    iters: int = 12
    batch_size: int = 1
    device: str = "cpu"
    amp: bool = False
    out_dir: str | None = None
    num_pictures: int = 4
    alpha: float = 0.5
    max_samples: int | None = None
    multiple: int = 32


def _pad(x: torch.Tensor, multiple: int) -> torch.Tensor:
    h, w = x.shape[-2:]
    ph, pw = (-h) % multiple, (-w) % multiple
    return F.pad(x, (0, pw, 0, ph), mode="replicate") if ph or pw else x


def _json_safe(obj):
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_json_safe(v) for v in obj]
    return obj


@torch.no_grad()
def evaluate(model: torch.nn.Module, dataset, config: EvalConfig = EvalConfig()) -> dict:
    """Evaluate ``model`` on ``dataset``; returns the metrics dict (also ``metrics.json`` in ``out_dir``).

    Keys: ``epe``, ``d1`` (geometry, when the dataset has valid pixels), ``miou``, ``mfsc``,
    ``iou``, ``fsc`` (semantic), ``map``, ``ap50`` (instance), ``num_samples``, ``seconds``.
    """
    from twins_rt.train.pseudo import pseudo_label_mask

    device = torch.device(config.device)
    model = model.to(device).eval()
    n = len(dataset) if config.max_samples is None else min(config.max_samples, len(dataset))
    num_classes = getattr(dataset, "num_classes", None)
    geo = GeometryMetric()
    seg = SegmentationMetric(num_classes) if num_classes else None
    preds_inst, tgts_inst = [], []
    out_dir = Path(config.out_dir) if config.out_dir else None
    pictures = 0
    t0 = time.perf_counter()
    has_sem = has_inst = False
    for start in range(0, n, config.batch_size):
        batch = collate([dataset[i] for i in range(start, min(start + config.batch_size, n))])
        h, w = batch["target"].shape[-2:]
        tgt = _pad(batch["target"].to(device), config.multiple)
        src = _pad(batch["source"].to(device), config.multiple)
        with torch.autocast(device_type=device.type, enabled=config.amp and device.type == "cuda"):
            out = model(tgt, src, iters=config.iters)
            post = model.postprocess(out)
        pred = out["geometry"][-1][..., :h, :w].float().cpu()
        unc = out["uncertainty"][..., :h, :w].float().cpu()
        key = "disparity" if "disparity" in batch else "flow"
        geo.update(pred, batch[key], batch["valid"])
        sem_pred = None
        if "semantic" in post and "semantic" in batch and seg is not None:
            has_sem = True
            sem_pred = post["semantic"][..., :h, :w].cpu()
            seg.update(sem_pred, batch["semantic"])
        inst_pred = None
        if "instances" in post and "instances" in batch:
            has_inst = True
            inst_pred = [{k: (v[:, :h, :w] if k == "masks" else v).cpu() for k, v in p.items()} for p in post["instances"]]
            preds_inst.extend(inst_pred)
            tgts_inst.extend(batch["instances"])
        if out_dir is not None:
            mask = pseudo_label_mask(unc, config.alpha)
            for b in range(pred.shape[0]):
                if pictures >= config.num_pictures:
                    break
                name = f"{start + b:05d}"
                pic = out_dir / "pictures"
                viz.write_png(pic / f"{name}_image.png", viz.image_to_uint8(batch["target"][b]))
                gt, valid = batch[key][b], batch["valid"][b]
                if key == "disparity":
                    vmax = float(max(gt[valid].max() if valid.any() else 0.0, pred[b].max(), 1e-6))
                    viz.write_png(pic / f"{name}_disparity.png", viz.disparity_to_color(pred[b], max_disp=vmax))
                    if valid.any():
                        viz.write_png(pic / f"{name}_disparity_gt.png", viz.disparity_to_color(gt, max_disp=vmax, valid=valid))
                else:
                    fmax = float(max(gt.norm(dim=0)[valid[0]].max() if valid.any() else 0.0, pred[b].norm(dim=0).max(), 1e-6))
                    viz.write_png(pic / f"{name}_flow.png", viz.flow_to_color(pred[b], max_flow=fmax))
                    if valid.any():
                        viz.write_png(pic / f"{name}_flow_gt.png", viz.flow_to_color(gt, max_flow=fmax, valid=valid))
                viz.write_png(pic / f"{name}_uncertainty.png", viz.uncertainty_to_color(unc[b]))
                viz.write_png(pic / f"{name}_pseudo_mask.png", viz.mask_to_image(mask[b], batch["target"][b]))
                if sem_pred is not None:
                    viz.write_png(pic / f"{name}_semantic.png", viz.segmentation_overlay(batch["target"][b], sem_pred[b], num_classes=num_classes))
                if inst_pred is not None:
                    keep = inst_pred[b]["scores"] > 0.5
                    viz.write_png(pic / f"{name}_instances.png", viz.instance_overlay(batch["target"][b], inst_pred[b]["masks"][keep]))
                pictures += 1
    metrics: dict = {"num_samples": n}
    g = geo.compute()
    if g["pixels"]:
        metrics.update(epe=g["epe"], d1=g["d1"])
    if has_sem:
        metrics.update(seg.compute())
    if has_inst:
        metrics.update(mask_ap(preds_inst, tgts_inst))
    metrics["seconds"] = time.perf_counter() - t0
    if out_dir is not None:
        out_dir.mkdir(parents=True, exist_ok=True)
        (out_dir / "metrics.json").write_text(json.dumps(_json_safe(metrics), indent=2) + "\n")
    return metrics
