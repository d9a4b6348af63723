"""Run a model over a dataset: metrics as JSON, pictures as PNG.

The model follows ``spec/model.md``: ``model(target, source, iters=K)`` returns
``geometry`` (list of K full-resolution maps), ``uncertainty``, ``pred_logits``,
``pred_masks``; ``model.postprocess(out)`` gives ``{"semantic": (B,H,W)}`` or
``{"instances": [...]}``.

Decisions: inputs are padded (replicate) on the right and bottom to multiples of 32 and
every output is cropped back, so datasets of any size evaluate at full resolution; the
geometry metric uses the LAST iteration; pictures (``num_pictures`` first images) are the
target image, geometry prediction and ground truth (colour maps on a shared scale, with
a colour bar), uncertainty (scaled by its own robust range, stated on its colour bar), the
pseudo-label mask at ``alpha`` and the segmentation / instance overlay (instances above
``score_threshold``, with a legend). A tqdm progress bar counts the samples (stderr;
``progress=False`` turns it off).

Headline metrics per dataset (:func:`headline_metrics`; the dataset's ``metrics``
attribute wins): KITTI EPE / D1, Middlebury EPE / bad-2.0, ETH3D EPE / bad-1.0,
FlyingThings3D EPE / D1, flow EPE / Fl (Fl is D1 on flow, the KITTI definition);
:func:`metrics_table` formats them as a markdown table, one row per dataset.

``baseline = "sgbm"``: OpenCV's StereoSGBM (:mod:`twins_rt.sgbm`) runs on the same
unpadded pairs and is scored by the same metric code; its numbers go under
``metrics["baselines"]["sgbm"]``, a row beside the model's in the table and
``<name>_disparity_sgbm.png`` beside the model's picture.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass
from pathlib import Path

import torch

from twins_rt import imaging as viz
from twins_rt._files import write_text_atomic
from twins_rt.data import formats
from twins_rt.data.augment import collate
from twins_rt.metrics import GeometryMetric, SegmentationMetric, mask_ap
from twins_rt.imaging import pad_to_multiple  # also importable from here, the name's old home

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
    progress: bool = True
    score_threshold: float = 0.5
    baseline: str | None = None  # "sgbm": OpenCV StereoSGBM on the same pairs (twins_rt.sgbm)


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
    from tqdm import tqdm

    key = "flow" if getattr(dataset, "task", "stereo") == "flow" else "disparity"
    from twins_rt.sgbm import make_baseline

    base = make_baseline(config.baseline)
    if base is not None and key != "disparity":
        raise ValueError(f"EvalConfig.baseline: {config.baseline!r} is a stereo baseline; {dataset_name(dataset)} is a flow dataset")
    bar = tqdm(total=n, desc=f"eval {dataset_name(dataset)}", unit="sample", disable=None if config.progress else True,  # None: only on a terminal
               dynamic_ncols=True)
    no_gt = 0
    for start in range(0, n, config.batch_size):
        batch = collate([dataset[i] for i in range(start, min(start + config.batch_size, n))])
        h, w = batch["target"].shape[-2:]
        tgt = pad_to_multiple(batch["target"].to(device), config.multiple)
        src = pad_to_multiple(batch["source"].to(device), config.multiple)
        with torch.autocast(device_type=device.type, enabled=config.amp and device.type == "cuda"):
            out = model(tgt, src, iters=config.iters)
            post = model.postprocess(out)
        pred = out["geometry"][-1][..., :h, :w].float().cpu()
        unc = out["uncertainty"][..., :h, :w].float().cpu()
        key = "disparity" if "disparity" in batch else "flow"
        geo.update(pred, batch[key], batch["valid"])
        no_gt += int((~(batch["valid"].flatten(1) != 0).any(1)).sum())  # samples without one valid pixel
        base_pred = base.update(batch) if base is not None else None  # native size, unpadded pair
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
                    viz.write_png(pic / f"{name}_disparity.png", viz.disparity_to_color(pred[b], max_disp=vmax, colorbar=True))
                    if valid.any():
                        viz.write_png(pic / f"{name}_disparity_gt.png", viz.disparity_to_color(gt, max_disp=vmax, valid=valid, colorbar=True))
                    if base_pred is not None:  # same colour scale as the model's; holes (0 px) dark
                        viz.write_png(pic / f"{name}_disparity_{base.name}.png", viz.disparity_to_color(base_pred[b], max_disp=vmax, colorbar=True))
                else:
                    fmax = float(max(gt.norm(dim=0)[valid[0]].max() if valid.any() else 0.0, pred[b].norm(dim=0).max(), 1e-6))
                    viz.write_png(pic / f"{name}_flow.png", viz.flow_to_color(pred[b], max_flow=fmax, legend=True))
                    if valid.any():
                        viz.write_png(pic / f"{name}_flow_gt.png", viz.flow_to_color(gt, max_flow=fmax, valid=valid, legend=True))
                viz.write_png(pic / f"{name}_uncertainty.png", viz.uncertainty_to_color(unc[b], colorbar=True))
                viz.write_png(pic / f"{name}_pseudo_mask.png", viz.mask_to_image(mask[b], batch["target"][b], alpha=config.alpha))
                if sem_pred is not None:
                    viz.write_png(pic / f"{name}_semantic.png", viz.segmentation_overlay(batch["target"][b], sem_pred[b], num_classes=num_classes,
                                                                                            class_names=getattr(dataset, "class_names", None)))
                if inst_pred is not None:
                    viz.write_png(pic / f"{name}_instances.png", viz.instance_overlay(
                        batch["target"][b], inst_pred[b]["masks"], labels=inst_pred[b]["labels"],
                        scores=inst_pred[b]["scores"], score_threshold=config.score_threshold,
                        class_names=getattr(dataset, "class_names", None)))
                pictures += 1
        bar.update(pred.shape[0])
        if geo.count:
            bar.set_postfix(epe=f"{geo.err_sum / geo.count:.3f}")
    bar.close()
    metrics: dict = {"dataset": dataset_name(dataset), "num_samples": n}
    g = geo.compute()
    if no_gt:  # e.g. a disparity PFM holding only inf (Middlebury's "unknown"): say so, not a silent gap
        log.warning("warning: %d of %d samples have no valid ground-truth pixel (all NaN / inf / masked)%s",
                    no_gt, n, "; no geometry metric is reported" if not g["pixels"] else
                    "; the geometry metrics cover the others")
        metrics["samples_without_valid_ground_truth"] = no_gt
    if g["pixels"]:
        metrics.update({k: v for k, v in g.items() if k != "pixels"})
        if key == "flow":
            metrics["fl"] = g["d1"]
    metrics["headline"] = list(headline_metrics(dataset, key))
    if base is not None:
        metrics["baselines"] = {base.name: base.compute()}
    if has_sem:
        metrics.update(seg.compute())
    if has_inst:
        metrics.update(mask_ap(preds_inst, tgts_inst))
    metrics["seconds"] = time.perf_counter() - t0
    if out_dir is not None:
        out_dir.mkdir(parents=True, exist_ok=True)
        formats.write_json(out_dir / "metrics.json", metrics)  # non-finite values as null
        write_text_atomic(out_dir / "metrics.md", metrics_table([metrics]) + "\n")
    return metrics


def dataset_name(dataset) -> str:
    """``dataset.dataset`` (the benchmarks), else the class name in lower case."""
    return str(getattr(dataset, "dataset", None) or type(dataset).__name__.lower())


def headline_metrics(dataset, key: str = "disparity") -> tuple[str, ...]:
    """The metrics a dataset's community reports first (its ``metrics`` attribute, else EPE / D1 or EPE / Fl)."""
    own = getattr(dataset, "metrics", None)
    if own:
        return tuple(own)
    return ("epe", "fl") if key == "flow" else ("epe", "d1")


_LABELS = {"epe": "EPE px", "d1": "D1 %", "fl": "Fl %", "bad1.0": "bad-1.0 %", "bad2.0": "bad-2.0 %",
           "bad3.0": "bad-3.0 %", "bad4.0": "bad-4.0 %", "miou": "mIoU %", "mfsc": "mFSc %", "map": "mAP %", "ap50": "AP50 %",
           "holes": "holes %"}


def metrics_table(results: list[dict]) -> str:
    """Markdown table, one row per dataset: its headline metrics first, then the other metrics it has.

    A result with ``baselines`` (``--baseline sgbm``) gets one more row per baseline right
    below it, and the table a ``method`` column (``model`` / the baseline's name)."""
    if any(m.get("baselines") for m in results):
        rows_in = []
        for m in results:
            rows_in.append({**m, "method": "model"})
            for bname, b in (m.get("baselines") or {}).items():
                rows_in.append({**b, "method": bname, "dataset": m.get("dataset"), "num_samples": m.get("num_samples"),
                                "headline": m.get("headline", [])})
        body = _table(rows_in).split("\n")
        head = body[0].replace("| dataset |", "| dataset | method |", 1)
        sep = body[1].replace("|---|", "|---|---|", 1)
        rows = [r.replace(f"| {m.get('dataset', '?')} |", f"| {m.get('dataset', '?')} | {m['method']} |", 1)
                for r, m in zip(body[2:], rows_in)]
        return "\n".join([head, sep, *rows])
    return _table(results)


def _table(results: list[dict]) -> str:
    order = []
    for m in results:
        for k in list(m.get("headline", [])) + [k for k in _LABELS if k in m]:
            if k not in order and k in m:
                order.append(k)
    head = "| dataset | samples | " + " | ".join(_LABELS.get(k, k) for k in order) + " |"
    sep = "|---|---:|" + "---:|" * len(order)
    rows = []
    for m in results:
        cells = []
        for k in order:
            v = m.get(k)
            if v is None or (isinstance(v, float) and not math.isfinite(v)):
                cells.append("-")
            else:
                txt = f"{v:.3f}" if k == "epe" else f"{v:.2f}"
                cells.append(f"**{txt}**" if k in m.get("headline", []) else txt)
        rows.append(f"| {m.get('dataset', '?')} | {m.get('num_samples', '?')} | " + " | ".join(cells) + " |")
    return "\n".join([head, sep, *rows])
