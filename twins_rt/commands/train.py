"""``twins-rt train``: supervised pre-training or semi-supervised training (see :mod:`twins_rt.train.loop`).

Settings come from an optional TOML profile (``--config``) and the flags, which win. Multi-GPU:
``torchrun --nproc_per_node N -m twins_rt.cli train ...`` (one process per GPU, DDP).

Resume (decision): ``--resume CKPT`` starts from the configuration stored in the checkpoint,
not from the defaults: the architecture (backbone, geometry, parsing, classes, model options)
is the checkpoint's, and a flag or ``--config`` value that disagrees with it is one error
naming the flag and both values. Everything else (steps, lr, crop, data, intervals, workers,
device, ...) may be given again and wins; ``--out`` defaults to the checkpoint's folder.
"""

from __future__ import annotations

import argparse
import json
import logging

from twins_rt._files import read_toml
from twins_rt._limits import MAX_NUM_CLASSES
from twins_rt._names import GEOMETRIES
from twins_rt.commands._args import MAX_BATCH, MAX_ITERS, MIN_ITERS, CropAction, backend_name, device_flag, min_int
from twins_rt.errors import ConfigError

NAME = "train"
HELP = "train TwInS (supervised or semi-supervised with an EMA teacher); synthetic data by default"

log = logging.getLogger(__name__)

# -- argument helpers shared with the ``eval`` command (argparse stays in twins_rt.commands) --


def parse_kv(items: list[str] | None, flag: str) -> dict:
    """``["a=1", "b=[2, 3]", "c=text"]`` -> ``{"a": 1, "b": [2, 3], "c": "text"}`` (JSON values, else strings)."""
    out = {}
    for item in items or []:
        if "=" not in item:
            raise ConfigError(f"{flag}: expected KEY=VALUE, got {item!r}")
        if not item.split("=", 1)[0].strip():
            raise ConfigError(f"{flag}: expected a KEY before '=', got {item!r}")
        k, v = item.split("=", 1)
        try:
            out[k] = json.loads(v)
        except json.JSONDecodeError:
            out[k] = v
    return out


def add_model_arguments(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("model")
    g.add_argument("--backbone", help="tiny | small | base | large (or atto | femto | pico | nano; see "
                   "`twins-rt models`); default: the profile's or checkpoint's, else tiny")
    g.add_argument("--geometry", choices=GEOMETRIES,
                   help="geometry task (also the data task); default: the profile's or checkpoint's, else stereo")
    g.add_argument("--parsing", choices=("semantic", "instance"),
                   help="parsing task; default: the profile's or checkpoint's, else semantic")
    g.add_argument("--num-classes", type=min_int(1, MAX_NUM_CLASSES), help="parsing classes (default: the dataset's)")
    g.add_argument("--backend", type=backend_name, help="twins_rt.ops backend: auto, torch, warp or opencl (default: auto)")
    g.add_argument("--iters", type=min_int(MIN_ITERS, MAX_ITERS), help="refinement iterations (default: the profile's or checkpoint's, else 12)")
    g.add_argument("--model-opt", action="append", metavar="KEY=VALUE",
                   help="any other create_model argument (repeatable; default: none)")


def add_data_arguments(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("data")
    g.add_argument("--data", help="synthetic (default) | vkitti2 | cityscapes | kitti2015 (eval also: middlebury | "
                   "eth3d | flyingthings3d | sintel | folder)")
    g.add_argument("--root", help="dataset root folder (real datasets; default: none)")
    g.add_argument("--split", help="train | val | all (| test for Cityscapes); default: train for train, val for eval")
    g.add_argument("--instances", action="store_true", default=None, help="read instance labels")
    g.add_argument("--geometry-labels", dest="geometry_labels", action="store_true", default=None,
                   help="read optional geometry labels (Cityscapes SGM disparity; KITTI reads them by default)")
    g.add_argument("--no-geometry-labels", dest="geometry_labels", action="store_false",
                   help="do not read optional geometry labels")
    g.add_argument("--data-opt", action="append", metavar="KEY=VALUE",
                   help="dataset keyword argument (repeatable; default: none), e.g. num_samples=8 or the "
                        "synthetic scenes' size=[128,256] (H, W)")


def model_overrides(args: argparse.Namespace) -> dict:
    d = {k: getattr(args, k) for k in ("backbone", "geometry", "parsing", "num_classes", "backend", "iters")
         if getattr(args, k) is not None}
    if d.get("backend") == "auto":  # explicit auto: overrides a saved backend (None = each op chooses)
        d["backend"] = None
    opts = parse_kv(args.model_opt, "--model-opt")
    if opts:
        d["options"] = opts
    return d


def data_overrides(args: argparse.Namespace) -> dict:
    d = {}
    if args.data is not None:
        d["name"] = args.data
    for k in ("root", "split", "instances", "geometry_labels"):
        if getattr(args, k) is not None:
            d[k] = getattr(args, k)
    if args.geometry is not None:
        d["task"] = args.geometry
    if args.parsing == "instance":
        d["instances"] = True
    opts = parse_kv(args.data_opt, "--data-opt")
    if opts:
        d["options"] = opts
    return d


def merge(base: dict, over: dict) -> dict:
    """Recursive dict merge (``over`` wins; nested ``options`` dicts merge key by key)."""
    out = dict(base)
    for k, v in over.items():
        out[k] = merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out

_SCALARS = {
    "mode": "mode", "steps": "steps", "batch_size": "batch_size", "lr": "lr", "weight_decay": "weight_decay",
    "alpha": "alpha", "ema_decay": "ema_decay", "out": "out_dir", "resume": "resume", "init": "init",
    "log_interval": "log_interval", "checkpoint_interval": "checkpoint_interval", "keep_every": "keep_every",
    "seed": "seed", "workers": "num_workers", "device": "device", "grad_clip": "grad_clip", "schedule": "schedule",
    "amp": "amp", "progress": "progress", "max_minutes": "max_minutes", "overwrite": "overwrite",
    "init_from": "init_from", "ema_schedule": "ema_schedule", "ema_decay_final": "ema_decay_final",
    "semi_uncertainty": "semi_uncertainty", "compile": "compile",
}


def _d(value: str) -> str:
    """Help suffix for a flag that a --config profile may also set."""
    return f"default: the --config profile's, else {value}"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", help="TOML profile (TrainConfig fields, [model], [data] tables; its crop = [H, W]), "
                   "a path or the name of a shipped one (quickstart_cpu, flyingshapes_stereo_cpu, ...); "
                   "flags win over it (default: none)")
    p.add_argument("--mode", choices=("supervised", "semi"), help=f"training mode ({_d('supervised')})")
    p.add_argument("--steps", type=int, help=f"optimiser steps ({_d('1000')})")
    p.add_argument("--max-minutes", type=float,
                   help=f"wall-clock budget: stop cleanly (checkpoint, curve) when spent ({_d('none')})")
    p.add_argument("--batch-size", type=min_int(1, MAX_BATCH), metavar="N", help=f"images per step per process ({_d('1')})")
    p.add_argument("--lr", type=float, help=f"AdamW learning rate ({_d('1e-4')})")
    p.add_argument("--weight-decay", type=float, help=f"AdamW weight decay ({_d('1e-5')})")
    p.add_argument("--schedule", choices=("constant", "onecycle"), help=f"learning-rate schedule ({_d('constant')})")
    p.add_argument("--grad-clip", type=float, help=f"gradient-norm clip ({_d('1.0')})")
    p.add_argument("--crop", action=CropAction, metavar="WxH",
                   help="random training crop WIDTHxHEIGHT, multiples of 32, e.g. 512x256 (the old form --crop H W "
                        f"still works in this release, with a deprecation warning) ({_d('512x256, the paper')})")
    p.add_argument("--no-crop", action="store_true", help="train on full images")
    p.add_argument("--alpha", type=float, help=f"pseudo-label confidence percentile (semi mode; {_d('0.5')})")
    p.add_argument("--ema-decay", type=float,
                   help=f"EMA teacher momentum (semi mode; the start value with --ema-schedule cosine; {_d('0.999')})")
    p.add_argument("--ema-schedule", choices=("constant", "cosine"),
                   help="constant or DINOv2's cosine from --ema-decay to --ema-decay-final over --steps "
                        f"({_d('constant')})")
    p.add_argument("--ema-decay-final", type=float, help=f"the cosine schedule's last momentum ({_d('1.0')})")
    p.add_argument("--semi-uncertainty", action="store_true", default=None,
                   help="semi mode: also train the student's uncertainty on the pseudo labels (default: frozen)")
    p.add_argument("--compile", action="store_true", default=None,
                   help="torch.compile the student's forward and backward; the first step compiles (default: eager)")
    p.add_argument("--no-amp", dest="amp", action="store_false", default=None,
                   help="float32 on GPU (default: bfloat16 autocast on GPU)")
    p.add_argument("--out", help="output folder (checkpoints, log.jsonl, loss_curve.png); one that holds a run "
                   f"is refused unless --resume or --overwrite is given ({_d('runs/train')})")
    p.add_argument("--overwrite", action="store_true", default=None,
                   help="replace the run in --out (its checkpoint_last.pt and log.jsonl) instead of refusing")
    p.add_argument("--resume", help="checkpoint to resume (same state: model, optimiser, scaler, teacher, step, RNG); "
                   "--lr / --weight-decay given with it win over the checkpoint's (default: none, a fresh run)")
    p.add_argument("--init", help="weights to start from; --mode semi needs it (or --resume): the supervised "
                   "run's checkpoint, whose weights start the teacher and the student (default: none)")
    p.add_argument("--init-from", choices=("teacher", "student"),
                   help="an --init checkpoint written in semi mode holds an EMA teacher and a student: which one "
                   "to start from (default teacher, e.g. Cityscapes -> KITTI 2015); others give their model")
    p.add_argument("--log-interval", type=int, help=f"steps between log.jsonl records ({_d('10')})")
    p.add_argument("--checkpoint-interval", type=int, help=f"steps between checkpoint_last.pt saves ({_d('500')})")
    p.add_argument("--keep-every", type=int, help=f"also keep checkpoint_<step>.pt every N steps ({_d('none')})")
    p.add_argument("--seed", type=int, help=f"random seed ({_d('0')})")
    p.add_argument("--workers", type=int,
                   help=f"data-loader workers ({_d('auto: 0 on the CPU, min(8, cores - 1) on CUDA')})")
    p.add_argument("--device", type=device_flag, help="cpu | cuda | cuda:N (default: cuda when available)")
    p.add_argument("--no-progress", dest="progress", action="store_false", default=None,
                   help="no progress bar (default: shown)")
    p.add_argument("--loss-opt", action="append", metavar="KEY=VALUE",
                   help="TwinsLoss keyword argument (repeatable; default: none)")
    add_model_arguments(p)
    add_data_arguments(p)


def build_config(args: argparse.Namespace):
    """Turn the namespace into a :class:`TrainConfig` (profile first, flags on top)."""
    from twins_rt.train.config import TrainConfig

    saved = _resume_base(args.resume) if args.resume else None
    base = TrainConfig().to_dict() if saved is None else saved
    # the scene size TrainConfig derives for its default synthetic data is not a setting: derived again below
    # for the final crop (and a real dataset given by a flag or profile must not inherit it)
    # (a resumed run's saved size is kept only where it was not the one derived from its crop)
    if saved is None or list(base["data"]["options"].get("size") or []) == list(base.get("crop") or []):
        base["data"]["options"].pop("size", None)
    if args.config:
        from twins_rt.train.config import resolve_train_profile

        args.config = str(resolve_train_profile(args.config))
        profile = read_toml(args.config, label=f"--config {args.config}", error=ConfigError)
        if not profile:  # an empty file would silently train the defaults (a Tiny model, 1000 steps)
            raise ConfigError(f"--config {args.config}: the file holds no settings; name a training profile "
                              "(twins_rt/train/profiles) or write the keys to change")
        for key in ("model", "data"):
            if key in profile and not isinstance(profile[key], dict):
                raise ConfigError(f"--config {args.config}: [{key}] must be a table, got {profile[key]!r}")
        base = merge(base, profile)
    over = {field: getattr(args, attr) for attr, field in _SCALARS.items() if getattr(args, attr) is not None}
    if args.crop is not None:
        over["crop"] = list(args.crop)
    if args.no_crop:
        over["crop"] = None
    loss_opts = parse_kv(args.loss_opt, "--loss-opt")
    if loss_opts:
        over["loss_options"] = loss_opts
    over["model"] = model_overrides(args)
    over["data"] = data_overrides(args)
    d = merge(base, over)
    if "geometry" in d["model"] and "task" not in over["data"] and args.config is None:
        d["data"]["task"] = d["model"]["geometry"]
    if saved is not None:
        _check_architecture(saved["model"], d["model"], args.resume)
    try:
        return TrainConfig.from_dict(d)
    except ConfigError as exc:
        if args.config:  # the field may come from the profile or a flag: name both sources
            raise ConfigError(f"{exc} (settings from --config {args.config} and the flags)") from exc
        raise


#: model fields a resumed run takes from its checkpoint (a change would not fit the saved weights)
ARCHITECTURE = {"backbone": "--backbone", "geometry": "--geometry", "parsing": "--parsing",
                "num_classes": "--num-classes"}


def _resume_base(path: str) -> dict:
    """The TrainConfig dict a ``--resume`` run starts from: the checkpoint's own, with the run
    folder defaulting to the checkpoint's and nothing of its start (``init``, ``overwrite``) kept."""
    from pathlib import Path

    from twins_rt._state import load_checkpoint

    state = load_checkpoint(path, require_training=True)
    cfg = state.get("config")
    if not isinstance(cfg, dict) or not isinstance(cfg.get("model"), dict) or not isinstance(cfg.get("data"), dict):
        raise ConfigError(f"--resume {path}: the checkpoint holds no training configuration (written by an "
                          "older release?); start a new run with --init " f"{path} instead")
    cfg = merge({}, cfg)  # a copy
    cfg.update(resume=str(path), init=None, overwrite=False, out_dir=str(Path(path).parent))
    return cfg


def _check_architecture(saved: dict, wanted: dict, path: str) -> None:
    """One error naming the flag when a resumed run's model differs from its checkpoint's."""
    for key, flag in ARCHITECTURE.items():
        if saved.get(key) != wanted.get(key):
            raise ConfigError(f"{flag}: --resume {path} was trained with {key} = {saved.get(key)!r}, got "
                              f"{wanted.get(key)!r}; resume takes the checkpoint's architecture (drop {flag}), "
                              f"or start a new run from its weights with --init {path}")
    old, new = saved.get("options") or {}, wanted.get("options") or {}
    for key in sorted(set(old) | set(new)):
        if old.get(key) != new.get(key):
            raise ConfigError(f"--model-opt {key}: --resume {path} was trained with {key} = {old.get(key)!r}, got "
                              f"{new.get(key)!r}; resume takes the checkpoint's architecture, or start a new run "
                              f"from its weights with --init {path}")


def run(args: argparse.Namespace) -> int:
    from twins_rt.train.loop import train

    config = build_config(args)
    config.check_semi_start()  # before anything is logged or built (Trainer checks it again)
    log.info("training %s for %d steps on %s (%s) -> %s", config.mode, config.steps, config.data.name, config.data.task, config.out_dir)
    result = train(config)
    log.info("done: %d steps, last %s", result.steps, {k: round(v, 4) for k, v in result.last.items() if isinstance(v, float)})
    if result.checkpoint is not None:
        log.info("checkpoint %s, log %s, curve %s", result.checkpoint, result.log, result.curve)
    if result.interrupted is not None:  # the shell's convention: 128 + the signal's number
        import signal

        return 128 + int(signal.Signals[result.interrupted])
    return 0


__all__ = ["NAME", "HELP", "add_arguments", "run", "build_config", "add_model_arguments", "add_data_arguments",
           "model_overrides", "data_overrides", "merge", "parse_kv"]
