"""The library side of ``twins-rt demo`` (see :mod:`twins_rt.commands.demo`)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from twins_rt.errors import ConfigError


def motorcycle() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Middlebury's motorcycle pair (:func:`twins_rt.data.motorcycle.load_motorcycle`)."""
    from twins_rt.data.motorcycle import load_motorcycle

    return load_motorcycle()


def run_demo(out_dir: str | Path, *, weights: str | Path | None = None, profile: str | Path | None = None,
             iters: int | None = None, max_disp: float | None = None, device: str | None = None) -> dict:
    """Write the pair, run :func:`twins_rt.deploy.infer.infer_pair` on it, score it; returns ``demo.json``'s dict."""
    import cv2

    from twins_rt.data import formats
    from twins_rt.deploy import load_profile
    from twins_rt.deploy.infer import InferOptions, infer_pair

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    left, right, gt = motorcycle()
    inputs = out / "input"
    inputs.mkdir(exist_ok=True)
    for name, img in (("left.png", left), ("right.png", right)):
        if not cv2.imwrite(str(inputs / name), cv2.cvtColor(img, cv2.COLOR_RGB2BGR)):
            raise OSError(f"could not write {inputs / name}")
    formats.write_pfm(inputs / "disp0GT.pfm", gt)
    valid = np.isfinite(gt) & (gt > 0)
    options = InferOptions(iters=iters, max_disp=max_disp if max_disp is not None else float(gt[valid].max()),
                           progress=False)
    prof = load_profile(profile) if profile is not None else None
    files = infer_pair(prof, inputs / "left.png", inputs / "right.png", out, weights=weights, device=device,
                       options=options)
    if "disparity_pfm" not in files:
        raise ConfigError(f"twins-rt demo: {weights or 'the model'} is not a stereo model (it wrote {sorted(files)})")
    pred = formats.read_pfm(files["disparity_pfm"])
    if pred.shape != gt.shape:
        raise RuntimeError(f"demo: the prediction is {pred.shape}, the ground truth {gt.shape}")
    err = np.abs(pred - gt)[valid]
    result = {"pair": "Middlebury 2014 motorcycle (scikit-image), 741x500", "weights": str(weights) if weights else None,
              "trained": weights is not None, "epe": float(err.mean()), "bad2": float((err > 2.0).mean()),
              "bad4": float((err > 4.0).mean()), "valid_share": float(valid.mean()),
              "gt_max_disparity": float(gt[valid].max()), "files": {k: str(v) for k, v in files.items()}}
    (out / "demo.json").write_text(json.dumps(result, indent=2) + "\n")
    return result
