"""``twins-rt infer``: image pairs through a model, at the images' own size, as raw files and pictures.

**The model** comes from the weights file when it says what it is (a ``twins-rt train``
checkpoint stores its config; a ``twins-rt export`` safetensors file stores it in its
metadata): backbone, task, classes and every other architecture field are the file's, and
the profile only supplies run-time knobs (precision, CUDA graph, backends, fused lookup,
device, iters). A bare state dict is checked against the profile's architecture instead.
Without weights the model is randomly initialised and a one-line warning says so.

**Size.** Each pair runs at its own resolution: both images are padded on the right and
bottom to a multiple of 32 by replicating the border (as RAFT-Stereo's ``InputPadder``
does, and as ``twins-rt eval`` does; replicate rather than zeros, so the padding does not
create strong edges and false matches) and every output is cropped back. ``size=(W, H)``
resizes instead (bilinear; disparity / flow rescaled by the width / height ratio back at
the input's size), for speed. Iterations: ``iters`` if given, else the profile's.

**Outputs** (``out_dir`` for one pair; ``out_dir/<name>/`` per pair for several, ``name``
the target's file stem, or its folder and stem where stems repeat, e.g. Middlebury's
``im0``), in the field's formats:

- stereo: ``disparity.pfm`` (Middlebury / SceneFlow, little endian), ``disparity_kitti.png``
  (KITTI uint16, ``d * 256``), ``disparity.npy`` (H, W) float32, ``disparity.png`` (colour
  map with a colour bar on ``[0, max_disp]``; without ``max_disp`` the range is the map's
  maximum, written on the bar);
- flow: ``flow.flo`` (Middlebury / Sintel), ``flow_kitti.png`` (KITTI uint16 RGB
  ``f * 64 + 2**15``, valid), ``flow.npy`` (2, H, W), ``flow.png`` (colour wheel legend);
- ``uncertainty.npy`` (H, W) sigma, ``uncertainty.png`` (scaled by its own robust range,
  2nd-98th percentile, stated on the colour bar);
- semantic: ``semantic.png`` (class ids, uint8; uint16 above 255 classes) and
  ``semantic.json`` (class id -> name, classes present); instance: ``instances.png``
  (uint16, 0 = none, k = the k-th entry of ``instances.json``: label, name, score, only
  instances scoring at least ``score_threshold``, best first);
- ``segmentation.png``: overlay on the target image with a legend (class names, or
  instance class and score);
- ``infer.json`` in ``out_dir``: the pairs, their sizes, the model's source and whether it
  was trained.
"""

from __future__ import annotations

import json
import logging
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from twins_rt._files import make_dirs, remove_empty_dirs
from twins_rt._limits import MIN_ITERS
from twins_rt._state import check_state_fits, read_state_dict
from twins_rt.deploy.engine import InferenceEngine, build_model
from twins_rt.deploy.profile import DeployProfile, ProfileError
from twins_rt.imaging import pad_to_multiple
from twins_rt.weights import LoadedWeights, load_model_file

log = logging.getLogger(__name__)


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


def check_weights(profile: DeployProfile, weights: str | Path, *, model_overrides: dict | None = None) -> None:
    """CheckpointError naming ``weights`` and the first mismatching keys when the file does not fit the
    profile's model (another backbone, class count or task); checked against the model built on the
    meta device (no memory, no initialisation)."""
    with torch.device("meta"):
        shapes = build_model(profile, **(model_overrides or {}))
    check_state_fits(shapes, read_state_dict(weights), f"--weights {weights}")


def default_profile(device: str | None = None) -> DeployProfile:
    """The profile of ``infer`` / ``eval`` without ``--profile``: fp32 eager on CUDA when available,
    without cuDNN's algorithm search (decision: their pairs come at their own sizes, and the
    search would run again for every new size; a deployment profile turns it on)."""
    return DeployProfile(name="default", device=device or ("cuda" if torch.cuda.is_available() else "cpu"),
                         cudnn_benchmark=False)


def profile_for_weights(profile: DeployProfile, loaded: LoadedWeights | None) -> DeployProfile:
    """``profile`` with the architecture of the weights file (its run-time knobs kept)."""
    if loaded is None or loaded.spec is None:
        return profile
    c = loaded.spec.config
    return profile.replace(backbone=c["backbone"], geometry=c["geometry"], parsing=c["parsing"],
                           num_classes=int(c["num_classes"]))


def model_overrides_for(loaded: LoadedWeights | None) -> dict:
    """TwinsConfig fields of the weights file beyond a profile's (the profile's fused_lookup decides corr_impl)."""
    if loaded is None or loaded.spec is None:
        return {}
    own = {"backbone", "geometry", "parsing", "num_classes", "corr_impl"}
    return {k: v for k, v in loaded.spec.create_kwargs().items() if k not in own}


def resolve_model(profile: DeployProfile, weights: str | Path | None, *, teacher: bool = False,
                  model_overrides: dict | None = None, what: str = "--weights") -> tuple[DeployProfile, nn.Module, LoadedWeights | None]:
    """(profile with the file's architecture, the model with its weights loaded, what was read).

    Without ``weights``: the profile's model, random init (a one-line warning). A file without a
    model configuration (bare state dict) must fit the profile's architecture.
    """
    if weights is None:
        log.warning("warning: no %s given: the model is randomly initialised (untrained), its outputs are noise; "
                    "pass a `twins-rt train` checkpoint or a `twins-rt export` file", what)
        return profile, build_model(profile, **(model_overrides or {})), None
    loaded = load_model_file(weights, teacher=teacher)
    prof = profile_for_weights(profile, loaded)
    overrides = {**model_overrides_for(loaded), **(model_overrides or {})}
    with torch.device("meta"):
        shapes = build_model(prof, **overrides)
    check_state_fits(shapes, loaded.state, f"{what} {weights}" + ("" if loaded.spec else
                     f" (a bare state dict, checked against profile {profile.name!r}'s architecture)"))
    model = build_model(prof, **overrides)
    model.load_state_dict(loaded.state)
    return prof, model, loaded


@dataclass
class InferOptions:
    """Run-time choices of :func:`infer_pairs` (see the module docstring)."""

    iters: int | None = None
    size: tuple[int, int] | None = None  # (width, height): resize instead of running at the images' size
    max_disp: float | None = None
    score_threshold: float = 0.5
    multiple: int = 32
    progress: bool = True
    teacher: bool = False

    def validate(self) -> None:
        from twins_rt.errors import ConfigError

        if self.iters is not None and (not isinstance(self.iters, int) or self.iters < MIN_ITERS):
            raise ConfigError(f"--iters: expected an integer >= {MIN_ITERS} (the uncertainty compares iterations), got {self.iters}")
        if self.size is not None and not (len(self.size) == 2 and all(isinstance(v, int) and v >= 32 for v in self.size)):
            raise ConfigError(f"--size: expected WIDTHxHEIGHT with both >= 32, got {self.size}")
        if self.max_disp is not None and not (math.isfinite(self.max_disp) and self.max_disp > 0):
            raise ConfigError(f"--max-disp: expected a finite value > 0, got {self.max_disp}")
        if not (math.isfinite(self.score_threshold) and 0.0 <= self.score_threshold <= 1.0):
            raise ConfigError(f"--score-threshold: expected a value in [0, 1], got {self.score_threshold}")


def _names(pairs: list[tuple[Path, Path]]) -> list[str]:
    stems = [p[0].stem for p in pairs]
    if len(set(stems)) == len(stems):
        return stems
    names = [f"{p[0].parent.name}_{p[0].stem}" for p in pairs]
    return names if len(set(names)) == len(names) else [f"{i:05d}_{s}" for i, s in enumerate(stems)]


def infer_pairs(profile: DeployProfile | None, pairs: list[tuple[str | Path, str | Path]], out_dir: str | Path, *,
                weights: str | Path | None = None, device: str | None = None,
                options: InferOptions | None = None, model_overrides: dict | None = None,
                require_geometry: str | None = None) -> list[dict[str, Path]]:
    """Run every ``(target, source)`` pair; returns, per pair, the files written (see the module docstring).

    ``require_geometry``: refuse a model of the other task (consecutive frames need a flow model).
    """
    from tqdm import tqdm

    options = options or InferOptions()
    options.validate()
    explicit_profile = profile is not None
    profile = profile or default_profile(device)
    check_device(profile, device)
    if not pairs:
        raise ValueError("infer: no image pairs to run")
    prof, model, loaded = resolve_model(profile, weights, teacher=options.teacher, model_overrides=model_overrides)
    if require_geometry is not None and prof.geometry != require_geometry:
        from twins_rt.errors import ConfigError

        raise ConfigError(f"--source: without it the pairs are consecutive frames, which needs a flow model; "
                          f"{weights or f'profile {prof.name!r}'} is a {prof.geometry} model (give --source)")
    iters = options.iters or (prof.iters if explicit_profile or loaded is None or loaded.spec is None
                              else loaded.spec.iters)
    prof = prof.replace(batch=1, iters=iters)
    engine = InferenceEngine(prof, model=model, device=device)
    out_dir = Path(out_dir)
    created = make_dirs(out_dir)  # here: a folder that cannot be made fails before any work
    names = _names([(Path(a), Path(b)) for a, b in pairs])
    written, summary = [], []
    bar = tqdm(list(zip(pairs, names)), desc="infer", unit="pair", disable=None if options.progress else True, dynamic_ncols=True)  # None: only on a terminal
    try:
        for (target, source), name in bar:
            folder = out_dir if len(pairs) == 1 else out_dir / name
            files, info = _infer_one(engine, prof, Path(target), Path(source), folder, options)
            written.append(files)
            summary.append({"name": name, "target": str(target), "source": str(source), **info,
                            "files": {k: str(v) for k, v in files.items()}})
    except BaseException:
        remove_empty_dirs(created)  # a failed first pair leaves none of the folders it made behind
        raise
    (out_dir / "infer.json").write_text(json.dumps({
        "model": str(weights) if weights is not None else None, "trained": weights is not None,
        "model_kind": loaded.kind if loaded is not None else "random init",
        "backbone": prof.backbone, "geometry": prof.geometry, "parsing": prof.parsing,
        "num_classes": prof.num_classes, "iters": iters, "precision": prof.precision,
        "padding": f"replicate, right/bottom, to a multiple of {options.multiple}", "pairs": summary}, indent=2) + "\n")
    return written


def infer_pair(profile: DeployProfile | None, target: str | Path, source: str | Path, out_dir: str | Path, *,
               weights: str | Path | None = None, device: str | None = None,
               options: InferOptions | None = None) -> dict[str, Path]:
    """One pair, files written straight into ``out_dir`` (see :func:`infer_pairs`)."""
    return infer_pairs(profile, [(target, source)], out_dir, weights=weights, device=device, options=options)[0]


@torch.no_grad()
def _infer_one(engine: InferenceEngine, prof: DeployProfile, target: Path, source: Path, folder: Path,
               options: InferOptions) -> tuple[dict[str, Path], dict]:
    from twins_rt.data import formats
    from twins_rt import imaging as vis

    t_img, s_img = read_image(target), read_image(source)
    if t_img.shape != s_img.shape:
        raise ValueError(f"source {source} must have the size of target {target} "
                         f"{t_img.shape[2]}x{t_img.shape[1]} (WxH), got {s_img.shape[2]}x{s_img.shape[1]}")
    h0, w0 = t_img.shape[1:]
    t, s = t_img[None], s_img[None]
    if options.size is not None:
        w1, h1 = options.size
        t, s = (F.interpolate(x, size=(h1, w1), mode="bilinear", align_corners=False) for x in (t, s))
    h, w = t.shape[-2:]
    tp, sp = pad_to_multiple(t, options.multiple), pad_to_multiple(s, options.multiple)
    out = engine(tp, sp, clone=True)
    post = engine.model.postprocess(out)
    hp, wp = tp.shape[-2:]
    geo = out["geometry"][-1].float()[..., :h, :w]
    unc = out["uncertainty"].float()[..., :h, :w]
    if (h, w) != (h0, w0):
        scale = torch.tensor([w0 / w, h0 / h][: geo.shape[1]], device=geo.device).view(1, -1, 1, 1)
        geo = F.interpolate(geo, size=(h0, w0), mode="bilinear", align_corners=False) * scale
        unc = F.interpolate(unc, size=(h0, w0), mode="bilinear", align_corners=False)

    def to_input_size(maps: torch.Tensor) -> torch.Tensor:  # (N, H', W') labels / masks -> (N, h0, w0)
        maps = maps.float()
        if maps.numel() == 0:
            return torch.zeros((maps.shape[0], h0, w0))
        if tuple(maps.shape[-2:]) != (hp, wp):
            maps = F.interpolate(maps[:, None], size=(hp, wp), mode="nearest")[:, 0]
        maps = maps[..., :h, :w]
        if (h, w) != (h0, w0):
            maps = F.interpolate(maps[:, None], size=(h0, w0), mode="nearest")[:, 0]
        return maps

    folder.mkdir(parents=True, exist_ok=True)
    files: dict[str, Path] = {}
    geo_np = geo[0].cpu().numpy().astype(np.float32)
    info: dict = {"size": [int(w0), int(h0)], "run_size": [int(w), int(h)], "padded_size": [int(wp), int(hp)]}
    if geo_np.shape[0] == 1:
        d = geo_np[0]
        files["disparity_pfm"] = formats.write_pfm(folder / "disparity.pfm", d)
        files["disparity_kitti"] = formats.write_kitti_disparity(folder / "disparity_kitti.png", d)
        np.save(folder / "disparity.npy", d)
        files["disparity_npy"] = folder / "disparity.npy"
        vmax = options.max_disp if options.max_disp is not None else max(float(d.max()), 1e-6)
        label = "disparity px" if options.max_disp is not None else "disparity px (0-max)"
        files["disparity"] = vis.write_png(folder / "disparity.png",
                                           vis.disparity_to_color(d, max_disp=vmax, colorbar=True, label=label))
        info["disparity_range"] = [0.0, vmax]
    else:
        files["flow_flo"] = formats.write_flo(folder / "flow.flo", geo_np)
        files["flow_kitti"] = formats.write_kitti_flow(folder / "flow_kitti.png", geo_np)
        np.save(folder / "flow.npy", geo_np)
        files["flow_npy"] = folder / "flow.npy"
        files["flow"] = vis.write_png(folder / "flow.png", vis.flow_to_color(geo_np, legend=True))
    unc_np = unc[0, 0].cpu().numpy().astype(np.float32)
    np.save(folder / "uncertainty.npy", unc_np)
    files["uncertainty_npy"] = folder / "uncertainty.npy"
    files["uncertainty"] = vis.write_png(folder / "uncertainty.png", vis.uncertainty_to_color(unc_np, colorbar=True))
    info["uncertainty_range_p2_p98"] = list(vis.robust_range(unc_np))
    names = vis.default_class_names(prof.num_classes)
    if "semantic" in post:
        sem = to_input_size(post["semantic"][:1])[0].long().cpu().numpy()
        dtype = np.uint8 if prof.num_classes <= 255 else np.uint16
        files["semantic"] = _write_labels(folder / "semantic.png", sem.astype(dtype))
        present = sorted(int(k) for k in np.unique(sem))
        (folder / "semantic.json").write_text(json.dumps({
            "num_classes": prof.num_classes, "present": present,
            "classes": {str(k): vis.class_name(names, k) for k in range(prof.num_classes)}}, indent=2) + "\n")
        files["semantic_json"] = folder / "semantic.json"
        files["segmentation"] = vis.write_png(folder / "segmentation.png", vis.segmentation_overlay(
            t_img, sem, num_classes=prof.num_classes, class_names=names or tuple(f"class {k}" for k in range(prof.num_classes))))
    else:
        inst = post["instances"][0]
        masks = to_input_size(inst["masks"]) > 0.5
        labels = inst["labels"].cpu().numpy().astype(np.int64)
        scores = inst["scores"].float().cpu().numpy()
        keep = [int(i) for i in np.argsort(-scores, kind="stable") if scores[i] >= options.score_threshold]
        ids = np.zeros((h0, w0), np.uint16)
        for rank, i in reversed(list(enumerate(keep, start=1))):  # the best instance wins where masks overlap
            ids[masks[i].cpu().numpy()] = rank
        files["instances"] = _write_labels(folder / "instances.png", ids)
        (folder / "instances.json").write_text(json.dumps({
            "score_threshold": options.score_threshold, "detections": len(scores),
            "instances": [{"id": r, "label": int(labels[i]), "name": vis.class_name(names, int(labels[i])),
                           "score": float(scores[i]), "pixels": int(masks[i].sum())} for r, i in enumerate(keep, start=1)]},
            indent=2) + "\n")
        files["instances_json"] = folder / "instances.json"
        files["segmentation"] = vis.write_png(folder / "segmentation.png", vis.instance_overlay(
            t_img, masks.cpu().numpy(), labels=labels, scores=scores, score_threshold=options.score_threshold,
            class_names=names))
        info["instances_kept"] = len(keep)
    return files, info


def _write_labels(path: Path, ids: np.ndarray) -> Path:
    import cv2

    if not cv2.imwrite(str(path), ids):
        raise OSError(f"OpenCV could not write {path}")
    return path
