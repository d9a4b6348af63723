"""The library side of ``twins-rt demo`` (see :mod:`twins_rt.commands.demo`)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from twins_rt.errors import ConfigError


def motorcycle() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Middlebury's motorcycle pair (:func:`twins_rt.data.motorcycle.load_motorcycle`)."""
    from twins_rt.data.motorcycle import load_motorcycle

    return load_motorcycle()


def run_demo(out_dir: str | Path, *, weights: str | Path | None = None, profile: str | Path | None = None,
             iters: int | None = None, max_disp: float | None = None, device: str | None = None,
             sgbm: bool = True) -> dict:
    """Write the pair, run :func:`twins_rt.deploy.infer.infer_pair` on it (every output kind), score it
    as ``eval`` does (:class:`~twins_rt.metrics.GeometryMetric`: EPE px, bad-k in percent),
    SGBM beside it (``sgbm``; about a second on the CPU), and draw ``comparison.png``: the left
    image, the prediction, the ground truth, the error map and SGBM's disparity side by side, the
    disparities on one colour scale. Returns ``demo.json``'s dict."""
    import torch

    from twins_rt import imaging as vis
    from twins_rt.data import formats
    from twins_rt.deploy import load_profile
    from twins_rt.deploy.infer import OUTPUT_KINDS, InferOptions, infer_pair
    from twins_rt.metrics import GeometryMetric

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    left, right, gt = motorcycle()
    inputs = out / "input"
    for name, img in (("left.png", left), ("right.png", right)):
        vis.write_png(inputs / name, img)
    formats.write_pfm(inputs / "disp0GT.pfm", gt)
    valid = np.isfinite(gt) & (gt > 0)
    vmax = max_disp if max_disp is not None else float(gt[valid].max())
    options = InferOptions(iters=iters, max_disp=vmax, progress=False, outputs=frozenset(OUTPUT_KINDS))
    prof = load_profile(profile) if profile is not None else None
    files = infer_pair(prof, inputs / "left.png", inputs / "right.png", out, weights=weights, device=device,
                       options=options)
    if "disparity_pfm" not in files:
        raise ConfigError(f"twins-rt demo: {weights or 'the model'} is not a stereo model (it wrote {sorted(files)})")
    pred = formats.read_pfm(files["disparity_pfm"])
    if pred.shape != gt.shape:
        raise RuntimeError(f"demo: the prediction is {pred.shape}, the ground truth {gt.shape}")
    gt_t, valid_t = torch.from_numpy(np.where(valid, gt, 0.0).astype(np.float32))[None], torch.from_numpy(valid)[None]

    def score(disp: np.ndarray) -> dict:
        metric = GeometryMetric(thresholds=DEMO_THRESHOLDS)
        metric.update(torch.from_numpy(np.nan_to_num(disp, nan=0.0, posinf=0.0, neginf=0.0))[None, None],
                      gt_t[None], valid_t[None])
        return {k: v for k, v in metric.compute().items() if k != "pixels"}

    result = {"pair": "Middlebury 2014 motorcycle (scikit-image), 741x500", "dataset": "motorcycle", "num_samples": 1,
              "headline": ["epe", *(f"bad{t:.1f}" for t in DEMO_THRESHOLDS)],
              "weights": str(weights) if weights else None, "trained": weights is not None, **score(pred),
              "valid_share": float(valid.mean()), "gt_max_disparity": float(gt[valid].max())}
    panels = [("left image", left),
              ("prediction", vis.disparity_to_color(pred, max_disp=vmax)),
              ("ground truth", vis.disparity_to_color(gt, max_disp=vmax, valid=valid))]
    err = np.abs(pred - gt)
    err_max = 2.0 * DEMO_THRESHOLDS[-1]
    panels.append((f"|error| 0-{err_max:g} px", vis.error_to_color(err, valid=valid, vmax=err_max)))
    if sgbm:
        from twins_rt.sgbm import num_disparities_for, sgbm_disparity

        def to_t(a: np.ndarray) -> torch.Tensor:
            return torch.from_numpy(a).permute(2, 0, 1).float() / 255.0

        sg, _ = sgbm_disparity(to_t(left), to_t(right), num_disparities=num_disparities_for(
            left.shape[1], gt_max=float(gt[valid].max())))
        sg = sg[0].numpy()
        result["baselines"] = {"sgbm": score(sg)}
        panels.append(("SGBM (OpenCV)", vis.disparity_to_color(sg, max_disp=vmax)))
    picture = vis.titled_row(panels)
    picture = vis.add_colorbar(picture, 0.0, vmax, cmap="magma", label="disparity px")
    files["comparison"] = vis.write_png(out / "comparison.png", picture)
    result["files"] = {k: str(v) for k, v in files.items()}
    formats.write_json(out / "demo.json", result)
    return result


#: the error thresholds demo reports (Middlebury's bad-2.0 and bad-4.0), in percent as eval does
DEMO_THRESHOLDS = (2.0, 4.0)
