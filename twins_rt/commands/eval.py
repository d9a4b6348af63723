"""``twins-rt eval``: metrics (EPE / D1, mIoU / mFSc, mAP / AP50) as JSON, plus pictures.

With ``--checkpoint`` the model settings come from the checkpoint's training config (flags
override them), or from the metadata of a ``twins-rt export`` safetensors file; without one
a randomly initialised model is evaluated (a smoke test of the pipeline). ``--teacher``
evaluates the EMA teacher of a semi-supervised checkpoint.

Data: the checkpoint's training data (``split = val``) unless ``--data`` names another
dataset (its options then start empty): the geometry benchmarks ``middlebury``,
``eth3d``, ``flyingthings3d``, ``sintel`` and ``folder`` (pairs with optional ground truth)
evaluate geometry only. A tqdm progress bar runs on stderr; the metrics are printed as JSON
on stdout and as a markdown table (the dataset's headline metrics in bold: D1 for KITTI,
bad-2.0 for Middlebury, bad-1.0 for ETH3D, Fl for flow) on stderr, and written to
``--out`` as ``metrics.json`` and ``metrics.md``.

``--baseline sgbm`` (stereo data) runs OpenCV's StereoSGBM with its documented settings on
the same pairs at their native size and puts it in the table beside the model (holes
counted as errors; :mod:`twins_rt.sgbm`). ``--data motorcycle`` is the Middlebury pair
that scikit-image ships (no ``--root``): ``twins-rt eval --checkpoint RUN/checkpoint_last.pt
--data motorcycle --baseline sgbm`` is the check a user makes on a real photograph.
"""

from __future__ import annotations

import argparse
import json
import logging
import math

from twins_rt.commands._args import MAX_BATCH, device_flag, min_int
from twins_rt.commands.train import add_data_arguments, add_model_arguments, data_overrides, merge, model_overrides
from twins_rt.errors import ConfigError

NAME = "eval"
HELP = "evaluate a checkpoint: EPE/D1, mIoU/mFSc, mAP/AP50 as JSON; colour maps, overlays, uncertainty and pseudo-label pictures"

log = logging.getLogger(__name__)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--weights", "--checkpoint", dest="checkpoint", help="checkpoint written by `twins-rt train`, or a bare state dict "
                   "(model.state_dict() saved with torch.save; the model settings then come from the flags), or a "
                   "`twins-rt export` .safetensors (default: none, a random model: a smoke test)")
    p.add_argument("--teacher", action="store_true", help="evaluate the checkpoint's EMA teacher (default: the student)")
    p.add_argument("--out", help="folder for metrics.json, metrics.md and pictures/ (default: none, metrics printed only)")
    p.add_argument("--pictures", type=int, default=4, help="number of images to draw (0: none)")
    p.add_argument("--batch-size", type=min_int(1, MAX_BATCH), default=1, metavar="N", help="images per forward")
    p.add_argument("--max-samples", type=int, help="evaluate the first N samples only (default: all)")
    p.add_argument("--alpha", type=float, default=0.5, help="alpha of the pseudo-label pictures")
    p.add_argument("--device", type=device_flag, help="cpu | cuda (default: cuda when available)")
    p.add_argument("--amp", action="store_true", help="autocast on GPU (default: float32)")
    p.add_argument("--score-threshold", type=float, default=0.5,
                   help="instance pictures: draw instances scoring at least this (default: 0.5)")
    p.add_argument("--no-progress", dest="progress", action="store_false", help="no progress bar (default: shown)")
    p.add_argument("--baseline", choices=("sgbm",), default=None,
                   help="stereo data: also score OpenCV StereoSGBM on the same pairs, a row beside the model "
                        "(default: none)")
    add_model_arguments(p)
    add_data_arguments(p)


def run(args: argparse.Namespace) -> int:
    import torch

    from twins_rt._state import load_checkpoint, load_state_checked, model_state
    from twins_rt.data.registry import DataConfig, build_dataset
    from twins_rt.eval.runner import EvalConfig, evaluate
    from twins_rt.train.config import ModelConfig, validate_data_config
    from twins_rt.train.loop import build_model

    for name in ("batch_size", "pictures", "max_samples"):
        v = getattr(args, name)
        if v is not None and v < (0 if name == "pictures" else 1):
            raise ConfigError(f"--{name.replace('_', '-')}: expected an integer >= {0 if name == 'pictures' else 1}, got {v}")
    if not (math.isfinite(args.alpha) and 0.0 <= args.alpha < 1.0):
        raise ConfigError(f"--alpha: expected a value in [0, 1), got {args.alpha}")
    if args.device is not None and args.device.startswith("cuda") and not torch.cuda.is_available():
        raise ConfigError(f"--device {args.device}: torch sees no CUDA device here; use --device cpu")

    from twins_rt.data.registry import GEOMETRY_ONLY
    from twins_rt.weights import _num_classes_of, load_model_file

    state, model_d, data_d = None, ModelConfig().__dict__.copy(), DataConfig(split="val").__dict__.copy()
    exported = None
    if args.checkpoint and str(args.checkpoint).endswith(".safetensors"):
        exported = load_model_file(args.checkpoint, teacher=args.teacher)
        if exported.spec is None:
            raise ConfigError(f"--checkpoint {args.checkpoint}: safetensors without a twins-rt model config "
                              "(write it with `twins-rt export`)")
        c = exported.spec.config
        model_d = merge(model_d, {k: c[k] for k in ("backbone", "geometry", "parsing", "num_classes")})
        model_d["iters"] = exported.spec.iters
        model_d["options"] = {k: v for k, v in c.items()
                              if k not in ("backbone", "geometry", "parsing", "num_classes", "backend", "pretrained")}
        state = {"model": exported.state, "teacher": exported.state if args.teacher else None}
    elif args.checkpoint:
        state = load_checkpoint(args.checkpoint)
        saved = state.get("config") or {}
        model_d = merge(model_d, saved.get("model", {}))
        saved_data = saved.get("data", {})
        if args.data is None or args.data == saved_data.get("name"):
            data_d = merge(data_d, {k: v for k, v in saved_data.items() if k != "split"})
        model_d.get("options", {}).pop("pretrained", None)  # the weights come from the checkpoint
    model_d = merge(model_d, model_overrides(args))
    data_d = merge(data_d, data_overrides(args))
    if args.geometry is None:
        data_d["task"] = model_d["geometry"]
    if model_d["parsing"] == "instance" and data_d["name"] not in GEOMETRY_ONLY:
        data_d["instances"] = True
    if model_d.get("num_classes") is None and state is not None and data_d["name"] in GEOMETRY_ONLY:
        model_d["num_classes"] = _num_classes_of(model_state(state), args.checkpoint)
    for name, d, cls in (("model", model_d, ModelConfig), ("data", data_d, DataConfig)):
        unknown = sorted(set(d) - set(cls.__dataclass_fields__))
        if unknown:
            raise ConfigError(f"{name} settings{f' of {args.checkpoint}' if args.checkpoint else ''}: unknown key(s) {unknown}")
    mc, dc = ModelConfig(**model_d), DataConfig(**data_d)
    mc.validate("model")
    validate_data_config(dc, "data")
    if args.baseline is not None and dc.task != "stereo":
        raise ConfigError(f"--baseline {args.baseline}: a stereo baseline; the data task is {dc.task!r}")
    dataset = build_dataset(dc)
    model = build_model(mc, dataset)
    if state is not None:
        if args.teacher:
            if state.get("teacher") is None:
                raise ConfigError(f"--teacher: {args.checkpoint} has no EMA teacher (not a semi-supervised checkpoint)")
            load_state_checked(model, state["teacher"], f"--checkpoint {args.checkpoint} (teacher)")
        else:
            load_state_checked(model, model_state(state), f"--checkpoint {args.checkpoint}")
    else:
        log.warning("no --checkpoint: evaluating a randomly initialised model")
    device = args.device or ("cuda" if torch.cuda.is_available() else "cpu")
    cfg = EvalConfig(iters=mc.iters, batch_size=args.batch_size, device=device, amp=args.amp, out_dir=args.out,
                     num_pictures=args.pictures, alpha=args.alpha, max_samples=args.max_samples,
                     progress=args.progress, score_threshold=args.score_threshold, baseline=args.baseline)
    metrics = evaluate(model, dataset, cfg)
    clean = {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in metrics.items() if k not in ("iou", "fsc")}
    print(json.dumps(clean, indent=2))
    import sys

    from twins_rt.eval.runner import metrics_table

    print(metrics_table([metrics]), file=sys.stderr)
    return 0
