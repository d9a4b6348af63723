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
``im0``; a stem that is ``.`` / ``..``, empty, too long or holds a separator is made safe by
:func:`twins_rt._files.safe_name`, and every path is checked to lie inside ``out_dir``),
in the field's formats, the kinds chosen by ``options.outputs`` (``--outputs``, see
:data:`OUTPUT_KINDS`; default PFM / .flo + the PNG picture). Every file is written whole
(temporary name, fsync, rename) after all of the pair's files are encoded; a pair that
fails leaves none of its files (nor a folder made for it):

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
- ``infer.json`` in ``out_dir``: the pairs, their sizes and seconds, the model's source and
  whether it was trained, and ``startup``: the seconds from the process's start to this call
  (``before_s``: interpreter and imports; Linux), of reading the weights and building the model
  (``model_s``) and of making the engine (``engine_s``); the first pair's seconds hold the
  first call's compile, cache load or package load.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from twins_rt._files import inside, make_dirs, remove_empty_dirs, safe_name, write_bytes_atomic
from twins_rt._limits import MAX_ITERS, MIN_ITERS
from twins_rt._state import check_state_fits, read_state_dict, state_checksum
from twins_rt.data import formats
from twins_rt.deploy.engine import DeferredModel, InferenceEngine, build_model, model_config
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
                           "here; use a CPU profile (the shipped one by name: cpu-tiny) or --device cpu")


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
                  model_overrides: dict | None = None, what: str = "--weights",
                  deferred: bool = False) -> tuple[DeployProfile, nn.Module | DeferredModel, LoadedWeights | None]:
    """(profile with the file's architecture, the model with its weights loaded, what was read).

    Without ``weights``: the profile's model, random init (a one-line warning). A file without a
    model configuration (bare state dict) must fit the profile's architecture. ``deferred``
    (with ``weights``): the model as a :class:`~twins_rt.deploy.engine.DeferredModel`, built
    (and the file checked against it) when the engine first needs it (D-74).
    """
    if weights is None:
        log.warning("warning: no %s given: the model is randomly initialised (untrained), its outputs are noise; "
                    "pass a `twins-rt train` checkpoint or a `twins-rt export` file", what)
        return profile, build_model(profile, **(model_overrides or {})), None
    loaded = load_model_file(weights, teacher=teacher)
    prof = profile_for_weights(profile, loaded)
    overrides = {**model_overrides_for(loaded), **(model_overrides or {})}

    def build() -> nn.Module:
        with torch.device("meta"):
            shapes = build_model(prof, **overrides)
        check_state_fits(shapes, loaded.state, f"{what} {weights}" + ("" if loaded.spec else
                         f" (a bare state dict, checked against profile {profile.name!r}'s architecture)"))
        model = build_model(prof, **overrides)
        model.load_state_dict(loaded.state)
        return model

    if deferred:
        return prof, DeferredModel(build, model_config(prof, **overrides), state_checksum(loaded.state)), loaded
    return prof, build(), loaded


#: the kinds of file ``infer`` can write per pair (``--outputs``), and what each holds
OUTPUT_KINDS: dict[str, str] = {
    "pfm": "disparity.pfm (stereo) / flow.flo (flow): the field's float format",
    "png": "disparity.png / flow.png: the colour picture with its colour bar / wheel",
    "kitti": "disparity_kitti.png / flow_kitti.png: KITTI's uint16 PNG",
    "npy": "disparity.npy / flow.npy: float32 arrays",
    "uncertainty": "uncertainty.npy and uncertainty.png",
    "seg": "semantic.png + semantic.json or instances.png + instances.json, and segmentation.png",
}
#: Decision: the default is the raw result in the field's format and one picture of it (2 files,
#: about 1/6 of the 11 files of every kind); ``--outputs all`` writes every kind.
DEFAULT_OUTPUTS = ("pfm", "png")


def parse_outputs(text: str) -> frozenset[str]:
    """``--outputs``: comma-separated kinds of :data:`OUTPUT_KINDS` (``flo`` = ``pfm``), or ``all``."""
    from twins_rt.errors import ConfigError

    kinds = {k.strip().lower() for k in text.split(",") if k.strip()}
    if "all" in kinds:
        return frozenset(OUTPUT_KINDS)
    kinds = {"pfm" if k == "flo" else k for k in kinds}
    unknown = sorted(kinds - set(OUTPUT_KINDS))
    if unknown or not kinds:
        raise ConfigError(f"--outputs {text!r}: expected a comma-separated list of {', '.join(OUTPUT_KINDS)} "
                          f"(or all), got {', '.join(unknown) or 'nothing'}")
    return frozenset(kinds)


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
    outputs: frozenset[str] = frozenset(DEFAULT_OUTPUTS)  # kinds of file per pair (OUTPUT_KINDS)

    def validate(self) -> None:
        from twins_rt.errors import ConfigError

        if self.iters is not None and (not isinstance(self.iters, int) or not MIN_ITERS <= self.iters <= MAX_ITERS):
            raise ConfigError(f"--iters: expected an integer in [{MIN_ITERS}, {MAX_ITERS}] (the uncertainty compares "
                              f"iterations), got {self.iters}")
        if self.size is not None and not (len(self.size) == 2 and all(isinstance(v, int) and v >= 32 for v in self.size)):
            raise ConfigError(f"--size: expected WIDTHxHEIGHT with both >= 32, got {self.size}")
        if self.max_disp is not None and not (math.isfinite(self.max_disp) and self.max_disp > 0):
            raise ConfigError(f"--max-disp: expected a finite value > 0, got {self.max_disp}")
        unknown = sorted(set(self.outputs) - set(OUTPUT_KINDS))
        if unknown or not self.outputs:
            raise ConfigError(f"--outputs: expected some of {', '.join(OUTPUT_KINDS)} (or all), got "
                              f"{', '.join(sorted(self.outputs)) or 'none'}")
        if not (math.isfinite(self.score_threshold) and 0.0 <= self.score_threshold <= 1.0):
            raise ConfigError(f"--score-threshold: expected a value in [0, 1], got {self.score_threshold}")


#: names a pair's folder may not take: the run's own files in ``out_dir``
_RESERVED = frozenset({"infer.json"})


def process_age() -> float | None:
    """Seconds since this process started (``/proc/self/stat``'s start time against
    ``/proc/uptime``, 10 ms steps; ``None`` off Linux): what came before :func:`infer_pairs` of a
    start (the interpreter, the imports) in ``infer.json``'s ``startup``."""
    import os

    try:
        stat = Path("/proc/self/stat").read_text()
        uptime = float(Path("/proc/uptime").read_text().split()[0])
    except OSError:
        return None
    # the fields after the command name (which may hold spaces, in parentheses); start time is
    # field 22 of the whole line, so the 20th after it
    start_ticks = int(stat.rsplit(")", 1)[1].split()[19])
    return max(0.0, uptime - start_ticks / os.sysconf("SC_CLK_TCK"))


def _names(pairs: list[tuple[Path, Path]]) -> list[str]:
    """One folder name per pair, from the target's stem (its folder and stem where stems
    repeat, an index in front where those repeat too), each through :func:`safe_name`: an
    image called ``...png`` (stem ``..``) or a stem with a separator never names a folder
    outside ``out_dir``."""
    def safe(names: list[str]) -> list[str]:
        return [safe_name(n, reserved=_RESERVED) for n in names]

    stems = safe([p[0].stem for p in pairs])
    if len(set(stems)) == len(stems):
        return stems
    names = safe([f"{p[0].resolve().parent.name}_{p[0].stem}" for p in pairs])
    return names if len(set(names)) == len(names) else safe([f"{i:05d}_{p[0].stem}" for i, p in enumerate(pairs)])


def infer_pairs(profile: DeployProfile | None, pairs: list[tuple[str | Path, str | Path]], out_dir: str | Path, *,
                weights: str | Path | None = None, device: str | None = None,
                options: InferOptions | None = None, model_overrides: dict | None = None,
                require_geometry: str | None = None, report: Callable[[str], None] | None = None,
                compile_cache: str | Path | None = None,
                aot_package: str | Path | None = None) -> list[dict[str, Path]]:
    """Run every ``(target, source)`` pair; returns, per pair, the files written (see the module docstring).

    ``compile_cache``: a compiled profile's artefact folder (:mod:`twins_rt.deploy.compile_cache`).
    ``aot_package``: a compiled profile's AOTInductor package folder (:mod:`twins_rt.deploy.aot_package`).
    ``require_geometry``: refuse a model of the other task (consecutive frames need a flow model).
    ``report``: called with one line per pair (its name and seconds) and one for the total.
    """
    from tqdm import tqdm

    startup = {"before_s": process_age()}  # this process's start to here (interpreter, imports)
    t_call = time.perf_counter()
    options = options or InferOptions()
    options.validate()
    explicit_profile = profile is not None
    profile = profile or default_profile(device)
    check_device(profile, device)
    if not pairs:
        raise ValueError("infer: no image pairs to run")
    # with an AOT package the model is built only if a package must be (D-74)
    prof, model, loaded = resolve_model(profile, weights, teacher=options.teacher, model_overrides=model_overrides,
                                        deferred=aot_package is not None and weights is not None)
    startup["model_s"] = time.perf_counter() - t_call  # the weights read and the model built
    if require_geometry is not None and prof.geometry != require_geometry:
        from twins_rt.errors import ConfigError

        raise ConfigError(f"--source: without it the pairs are consecutive frames, which needs a flow model; "
                          f"{weights or f'profile {prof.name!r}'} is a {prof.geometry} model (give --source)")
    iters = options.iters or (prof.iters if explicit_profile or loaded is None or loaded.spec is None
                              else loaded.spec.iters)
    prof = prof.replace(batch=1, iters=iters)
    t_engine = time.perf_counter()
    engine = InferenceEngine(prof, model=model, device=device, compile_cache=compile_cache, aot_package=aot_package)
    startup["engine_s"] = time.perf_counter() - t_engine  # on the device, cast, a compile cache or package key
    out_dir = Path(out_dir)
    created = make_dirs(out_dir)  # here: a folder that cannot be made fails before any work
    names = _names([(Path(a), Path(b)) for a, b in pairs])
    written, summary = [], []
    bar = tqdm(list(zip(pairs, names)), desc="infer", unit="pair", disable=None if options.progress else True, dynamic_ncols=True)  # None: only on a terminal
    t_start = time.perf_counter()
    try:
        for index, ((target, source), name) in enumerate(bar, start=1):
            t0 = time.perf_counter()
            folder = out_dir if len(pairs) == 1 else out_dir / name
            pending, info = _infer_one(engine, prof, Path(target), Path(source), folder, options)
            files = _write_pair(pending, out_dir, folder)
            seconds = time.perf_counter() - t0
            written.append(files)
            summary.append({"name": name, "target": str(target), "source": str(source), **info,
                            "seconds": round(seconds, 4), "files": {k: str(v) for k, v in files.items()}})
            if report is not None:
                report(f"pair {index}/{len(pairs)} {name}: {seconds:.2f} s")
    except BaseException:
        remove_empty_dirs(created)  # a failed first pair leaves none of the folders it made behind
        raise
    total = time.perf_counter() - t_start
    if report is not None:
        report(f"total: {total:.2f} s for {len(pairs)} pair(s) ({total / len(pairs):.2f} s a pair, model load excluded)")
    formats.write_json(out_dir / "infer.json", {
        "model": str(weights) if weights is not None else None, "trained": weights is not None,
        "model_kind": loaded.kind if loaded is not None else "random init",
        "backbone": prof.backbone, "geometry": prof.geometry, "parsing": prof.parsing,
        "num_classes": prof.num_classes, "iters": iters, "precision": prof.precision,
        "padding": f"replicate, right/bottom, to a multiple of {options.multiple}",
        "outputs": sorted(options.outputs), "seconds": round(total, 4),
        "startup": {k: None if v is None else round(v, 4) for k, v in startup.items()},
        "model_built": engine.model_built, "pairs": summary})  # False: an AOT package stood for it (D-74)
    return written


def infer_pair(profile: DeployProfile | None, target: str | Path, source: str | Path, out_dir: str | Path, *,
               weights: str | Path | None = None, device: str | None = None,
               options: InferOptions | None = None) -> dict[str, Path]:
    """One pair, files written straight into ``out_dir`` (see :func:`infer_pairs`)."""
    return infer_pairs(profile, [(target, source)], out_dir, weights=weights, device=device, options=options)[0]


@torch.no_grad()
def _infer_one(engine: InferenceEngine, prof: DeployProfile, target: Path, source: Path, folder: Path,
               options: InferOptions) -> tuple[dict[str, tuple[Path, bytes]], dict]:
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
    post = engine.postprocess(out)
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

    # Decision: every file of the pair is encoded in memory first and written only once all
    # encoded, each whole (temporary name, fsync, rename); so an encoding failure writes nothing,
    # and a write failure removes what this pair wrote (see _write_pair).
    outputs = options.outputs
    pending: dict[str, tuple[Path, bytes]] = {}

    def add(key: str, name: str, data: bytes) -> None:
        pending[key] = (folder / name, data)

    geo_np = geo[0].cpu().numpy().astype(np.float32)
    info: dict = {"size": [int(w0), int(h0)], "run_size": [int(w), int(h)], "padded_size": [int(wp), int(hp)]}
    bad = int((~np.isfinite(geo_np)).any(0).sum())
    if bad:
        # Decision: non-finite predictions (NaN weights, overflow) are written as the formats
        # allow (PFM / .flo / .npy keep NaN, the KITTI PNGs mark those pixels invalid), drawn in
        # imaging.NONFINITE_RGB, counted in infer.json, and warned about; not a crash.
        log.warning("warning: %s: %d of %d predicted pixels are not finite (NaN / inf): written as such, "
                    "drawn in cyan; are the weights broken?", target, bad, h0 * w0)
    info["non_finite_pixels"] = bad
    if geo_np.shape[0] == 1:
        d = geo_np[0]
        if "pfm" in outputs:
            add("disparity_pfm", "disparity.pfm", formats.encode_pfm(d))
        if "kitti" in outputs:
            add("disparity_kitti", "disparity_kitti.png", formats.encode_png(folder / "disparity_kitti.png",
                                                                             formats.kitti_disparity_array(d)))
        if "npy" in outputs:
            add("disparity_npy", "disparity.npy", formats.encode_npy(d))
        vmax = options.max_disp if options.max_disp is not None else max(vis.finite_max(d), 1e-6)
        if "png" in outputs:
            label = "disparity px" if options.max_disp is not None else "disparity px (0-max)"
            label += ", cyan: NaN" if bad else ""
            add("disparity", "disparity.png", vis.encode_png(folder / "disparity.png", vis.disparity_to_color(
                d, max_disp=vmax, colorbar=True, label=label)))
        info["disparity_range"] = [0.0, vmax]
    else:
        if "pfm" in outputs:
            add("flow_flo", "flow.flo", formats.encode_flo(geo_np))
        if "kitti" in outputs:
            add("flow_kitti", "flow_kitti.png", formats.encode_png(folder / "flow_kitti.png",
                                                                   formats.kitti_flow_array(geo_np)))
        if "npy" in outputs:
            add("flow_npy", "flow.npy", formats.encode_npy(geo_np))
        if "png" in outputs:
            add("flow", "flow.png", vis.encode_png(folder / "flow.png", vis.flow_to_color(geo_np, legend=True)))
    unc_np = unc[0, 0].cpu().numpy().astype(np.float32)
    if "uncertainty" in outputs:
        add("uncertainty_npy", "uncertainty.npy", formats.encode_npy(unc_np))
        add("uncertainty", "uncertainty.png", vis.encode_png(folder / "uncertainty.png",
                                                             vis.uncertainty_to_color(unc_np, colorbar=True)))
    info["uncertainty_range_p2_p98"] = list(vis.robust_range(unc_np))
    names = vis.default_class_names(prof.num_classes)
    if "seg" in outputs and "semantic" in post:
        sem = to_input_size(post["semantic"][:1])[0].long().cpu().numpy()
        dtype = np.uint8 if prof.num_classes <= 255 else np.uint16
        add("semantic", "semantic.png", formats.encode_png(folder / "semantic.png", sem.astype(dtype)))
        present = sorted(int(k) for k in np.unique(sem))
        add("semantic_json", "semantic.json", formats.encode_json({
            "num_classes": prof.num_classes, "present": present,
            "classes": {str(k): vis.class_name(names, k) for k in range(prof.num_classes)}}))
        add("segmentation", "segmentation.png", vis.encode_png(folder / "segmentation.png", vis.segmentation_overlay(
            t_img, sem, num_classes=prof.num_classes, class_names=names or tuple(f"class {k}" for k in range(prof.num_classes)))))
    elif "seg" in outputs:
        inst = post["instances"][0]
        masks = to_input_size(inst["masks"]) > 0.5
        labels = inst["labels"].cpu().numpy().astype(np.int64)
        scores = inst["scores"].float().cpu().numpy()
        keep = [int(i) for i in np.argsort(-scores, kind="stable") if scores[i] >= options.score_threshold]
        ids = np.zeros((h0, w0), np.uint16)
        for rank, i in reversed(list(enumerate(keep, start=1))):  # the best instance wins where masks overlap
            ids[masks[i].cpu().numpy()] = rank
        add("instances", "instances.png", formats.encode_png(folder / "instances.png", ids))
        add("instances_json", "instances.json", formats.encode_json({
            "score_threshold": options.score_threshold, "detections": len(scores),
            "instances": [{"id": r, "label": int(labels[i]), "name": vis.class_name(names, int(labels[i])),
                           "score": float(scores[i]), "pixels": int(masks[i].sum())} for r, i in enumerate(keep, start=1)]}))
        add("segmentation", "segmentation.png", vis.encode_png(folder / "segmentation.png", vis.instance_overlay(
            t_img, masks.cpu().numpy(), labels=labels, scores=scores, score_threshold=options.score_threshold,
            class_names=names)))
        info["instances_kept"] = len(keep)
    return pending, info


def _write_pair(pending: dict[str, tuple[Path, bytes]], out_dir: Path, folder: Path) -> dict[str, Path]:
    """Write one pair's encoded files, each whole, every path checked to lie inside ``out_dir``;
    on any failure the files written so far and the folders made for them are removed (a
    folder that held something before stays), and the error names the file."""
    created = make_dirs(inside(out_dir, folder))
    done: list[Path] = []
    try:
        for path, data in pending.values():
            write_bytes_atomic(inside(out_dir, path), data)
            done.append(path)
    except BaseException:
        for path in done:
            path.unlink(missing_ok=True)
        remove_empty_dirs(created)
        raise
    return {key: path for key, (path, _) in pending.items()}
