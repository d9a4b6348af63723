"""``twins-rt infer``: one image pair through a deployment profile, written as PNGs and arrays.

Images are read as RGB, resized to the profile's input size (bilinear; the geometry is
rescaled back to the original resolution: disparity / flow values are multiplied by the
width / height ratio), and the outputs written to ``out_dir``:

- ``disparity.png`` / ``flow.png`` (colour-mapped), ``uncertainty.png``,
  ``segmentation.png`` (semantic overlay or instance overlay on the target image);
- ``outputs.npz``: ``geometry`` (D, H, W) float32 at the original size, ``uncertainty``
  (H, W), and ``semantic`` (H, W) int64 or ``masks`` / ``labels`` / ``scores``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from twins_rt._state import check_state_fits, read_state_dict
from twins_rt.deploy.engine import InferenceEngine, build_model
from twins_rt.deploy.profile import DeployProfile, ProfileError


def read_image(path: str | Path) -> torch.Tensor:
    """``(3, H, W)`` float32 RGB in [0, 1]."""
    from twins_rt.data._io import read_rgb

    return read_rgb(Path(path), "image")


def check_device(profile: DeployProfile, device: str | None) -> None:
    """ProfileError (one line) when the profile or ``--device`` asks for CUDA where torch sees none."""
    dev = torch.device(device or profile.device)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ProfileError(f"profile {profile.name!r}: device {str(dev)!r} (from "
                           f"{'--device' if device else 'the profile key device'}), but torch sees no CUDA device "
                           "here; use a CPU profile (profiles/cpu-tiny.toml) or --device cpu")


def check_weights(profile: DeployProfile, weights: str | Path) -> None:
    """CheckpointError naming ``weights`` and the first mismatching keys when the file does not fit the
    profile's model (another backbone, class count or task); checked against the model built on the
    meta device (no memory, no initialisation)."""
    with torch.device("meta"):
        shapes = build_model(profile)
    check_state_fits(shapes, read_state_dict(weights), f"--weights {weights}")


def infer_pair(profile: DeployProfile, target: str | Path, source: str | Path, out_dir: str | Path, *,
               weights: str | Path | None = None, device: str | None = None) -> dict[str, Path]:
    from twins_rt.eval import visualize as vis

    check_device(profile, device)
    t_img, s_img = read_image(target), read_image(source)
    if t_img.shape != s_img.shape:
        raise ValueError(f"source {source} must have the size of target {target} {tuple(t_img.shape[1:])}, "
                         f"got {tuple(s_img.shape[1:])}")
    h0, w0 = t_img.shape[1:]
    size = (profile.height, profile.width)
    prof = profile.replace(batch=1)
    if weights is not None:
        check_weights(prof, weights)
    engine = InferenceEngine(prof, weights=weights, device=device)
    batch = [F.interpolate(x[None], size=size, mode="bilinear", align_corners=False) for x in (t_img, s_img)]
    out = engine(*batch, clone=True)
    post = engine.model.postprocess(out)
    geo = out["geometry"][-1].float()
    scale = torch.tensor([w0 / size[1], h0 / size[0]][: geo.shape[1]], device=geo.device).view(1, -1, 1, 1)
    geo = F.interpolate(geo, size=(h0, w0), mode="bilinear", align_corners=False) * scale
    unc = F.interpolate(out["uncertainty"].float(), size=(h0, w0), mode="bilinear", align_corners=False)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    written: dict[str, Path] = {}
    geo_np = geo[0].cpu().numpy()
    if geo_np.shape[0] == 1:
        written["disparity"] = vis.write_png(out_dir / "disparity.png", vis.disparity_to_color(geo_np[0]))
    else:
        written["flow"] = vis.write_png(out_dir / "flow.png", vis.flow_to_color(geo_np))
    unc_np = unc[0, 0].cpu().numpy()
    written["uncertainty"] = vis.write_png(out_dir / "uncertainty.png", vis.uncertainty_to_color(unc_np))
    arrays: dict[str, np.ndarray] = {"geometry": geo_np.astype(np.float32), "uncertainty": unc_np.astype(np.float32)}
    if "semantic" in post:
        sem = F.interpolate(post["semantic"][:, None].float(), size=(h0, w0), mode="nearest")[0, 0].long()
        arrays["semantic"] = sem.cpu().numpy()
        written["segmentation"] = vis.write_png(out_dir / "segmentation.png", vis.segmentation_overlay(
            t_img, arrays["semantic"], num_classes=profile.num_classes))
    else:
        inst = post["instances"][0]
        masks = inst["masks"]
        if masks.numel():
            masks = F.interpolate(masks[:, None].float(), size=(h0, w0), mode="nearest")[:, 0] > 0.5
        else:
            masks = torch.zeros((0, h0, w0), dtype=torch.bool)
        arrays.update(masks=masks.cpu().numpy(), labels=inst["labels"].cpu().numpy(),
                      scores=inst["scores"].float().cpu().numpy())
        written["segmentation"] = vis.write_png(out_dir / "segmentation.png",
                                                vis.instance_overlay(t_img, arrays["masks"]))
    np.savez_compressed(out_dir / "outputs.npz", **arrays)
    written["arrays"] = out_dir / "outputs.npz"
    return written
