"""The model a weights file describes (:class:`ModelSpec`, :func:`load_model_file`), and export.

A ``twins-rt train`` checkpoint stores its TrainConfig, a ``twins-rt export`` safetensors
file stores the resolved TwinsConfig in its metadata, so the commands that run a model
(infer, eval, profile, tune) build the architecture the weights were trained as, and a
deployment profile only adds run-time knobs (precision, graphs, backends, size, iters).

Files are read by :mod:`twins_rt._state` (the one reader of weights and checkpoint files);
this module turns what it read into models, so it sits above ``models`` and ``data``
(docs/architecture.md). Every failure that comes from the file raises
:class:`~twins_rt.errors.CheckpointError` naming the file.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path

import torch
from torch import nn

from twins_rt._files import write_atomic
from twins_rt._state import (SHA256_META_KEY, _first_line, check_state_fits, load_checkpoint, load_state_checked,
                             read_state_dict, state_checksum)
from twins_rt.errors import CheckpointError
from twins_rt.models import create_model
from twins_rt.models.config import TwinsConfig

#: safetensors metadata key holding the model's configuration (JSON), written by ``twins-rt export``
MODEL_META_KEY = "twins_rt.model"
EXPORT_FORMAT = "twins-rt-weights/1"
_RUNTIME_FIELDS = ("backend", "pretrained")  # chosen where the model runs, not part of what the weights are


@dataclass(frozen=True)
class ModelSpec:
    """What a weights file says the model is: the :class:`~twins_rt.models.TwinsConfig` fields
    (``config``, without ``backend`` / ``pretrained``: run-time choices) and the refinement
    iterations it was trained with (``iters``). ``source`` names the file it came from."""

    config: dict
    iters: int = 12
    source: str = ""

    def create_kwargs(self, **runtime) -> dict:
        """Keyword arguments of :func:`twins_rt.create_model` (``runtime``: e.g. ``corr_impl``, ``backend``)."""
        kw = {k: v for k, v in self.config.items() if k not in _RUNTIME_FIELDS}
        kw.update(runtime)
        return kw

    def build(self, **runtime) -> nn.Module:
        return create_model(**self.create_kwargs(**runtime))

    def to_json(self) -> str:
        return json.dumps({"config": self.config, "iters": self.iters}, sort_keys=True)


@dataclass
class LoadedWeights:
    """A weights file read by :func:`load_model_file`: the state dict, and the model spec when the
    file carries one (a ``twins-rt train`` checkpoint or a ``twins-rt export`` file)."""

    state: dict
    spec: ModelSpec | None
    path: Path
    kind: str  # "training checkpoint" | "export" | "state dict"
    meta: dict = field(default_factory=dict)

    def build_model(self, **runtime) -> nn.Module:
        """The model of ``spec`` with these weights loaded (strict, mismatches named in one line)."""
        if self.spec is None:
            raise CheckpointError(f"{self.path}: a bare state dict carries no model configuration; use a checkpoint "
                                  "written by `twins-rt train` or a file written by `twins-rt export` (or give the "
                                  "architecture in a profile)")
        model = self.spec.build(**runtime)
        load_state_checked(model, self.state, str(self.path))
        return model


def _num_classes_of(state: dict, source: Path) -> int:
    w = state.get("decoder.class_embed.bias")
    if not torch.is_tensor(w) or w.ndim != 1 or w.shape[0] < 2:
        raise CheckpointError(f"{source}: config has num_classes = None (the dataset's) and the weights have no "
                              "decoder.class_embed.bias to read it from")
    return int(w.shape[0]) - 1


def spec_from_train_config(saved: dict, state: dict, source: str | Path) -> ModelSpec:
    """The model spec of a ``twins-rt train`` checkpoint's ``config`` (a TrainConfig as a dict).

    ``num_classes = None`` (the dataset's) is read from the class head's shape; instance models
    without explicit ``thing_classes`` get the training dataset's (what training built).
    """
    source = Path(source)
    model = saved.get("model") if isinstance(saved, dict) else None
    if not isinstance(model, dict):
        raise CheckpointError(f"{source}: expected a training config with a 'model' table, got {type(model).__name__}")
    fields_ = set(TwinsConfig.field_names())
    cfg = {k: model[k] for k in ("backbone", "geometry", "parsing", "num_classes") if k in model}
    opts = model.get("options") or {}
    if not isinstance(opts, dict):
        raise CheckpointError(f"{source}: config model.options: expected a table, got {type(opts).__name__}")
    unknown = sorted(set(opts) - fields_)
    if unknown:
        raise CheckpointError(f"{source}: config model.options: unknown create_model argument(s) {unknown}")
    cfg.update(opts)
    if cfg.get("num_classes") is None:
        cfg["num_classes"] = _num_classes_of(state, source)
    if cfg.get("parsing") == "instance" and cfg.get("thing_classes") is None:
        data_name = (saved.get("data") or {}).get("name", "synthetic")
        cfg["thing_classes"] = _dataset_thing_classes(data_name)
    full = TwinsConfig(**{k: v for k, v in cfg.items() if k not in _RUNTIME_FIELDS})
    resolved = {k: (list(v) if isinstance(v, tuple) else v) for k, v in dataclasses.asdict(full).items()
                if k not in _RUNTIME_FIELDS}
    iters = model.get("iters", 12)
    return ModelSpec(config=resolved, iters=int(iters) if isinstance(iters, int) else 12, source=str(source))


def _dataset_thing_classes(name: str):
    from twins_rt.data import Cityscapes, KITTI2015, SyntheticScenes, VKITTI2

    cls = {"synthetic": SyntheticScenes, "vkitti2": VKITTI2, "cityscapes": Cityscapes, "kitti2015": KITTI2015}.get(name)
    tc = getattr(cls, "thing_classes", None)
    return [int(c) for c in tc] if tc is not None else None


def spec_from_metadata(meta: dict, source: str | Path) -> ModelSpec | None:
    """The spec a ``twins-rt export`` safetensors file stores in its metadata (None when absent)."""
    text = (meta or {}).get(MODEL_META_KEY)
    if text is None:
        return None
    try:
        d = json.loads(text)
    except json.JSONDecodeError as exc:
        raise CheckpointError(f"{source}: metadata {MODEL_META_KEY}: not valid JSON: {exc}") from exc
    cfg = d.get("config") if isinstance(d, dict) else None
    if not isinstance(cfg, dict):
        raise CheckpointError(f"{source}: metadata {MODEL_META_KEY}: expected {{'config': {{...}}, 'iters': N}}, got {text[:80]!r}")
    unknown = sorted(set(cfg) - set(TwinsConfig.field_names()))
    if unknown:
        raise CheckpointError(f"{source}: metadata {MODEL_META_KEY}.config: unknown TwinsConfig field(s) {unknown} "
                              "(written by a newer twins_rt?)")
    _check_config_fields(cfg, f"{source}: metadata {MODEL_META_KEY}.config")
    iters = d.get("iters", 12)
    if isinstance(iters, bool) or not isinstance(iters, int) or iters < 1:
        raise CheckpointError(f"{source}: metadata {MODEL_META_KEY}.iters: expected an integer >= 1, got {iters!r}")
    for key, allowed in (("weights", ("model", "teacher")), ("dtype", ("float32", "float16"))):
        if key in meta and meta[key] not in allowed:
            raise CheckpointError(f"{source}: metadata {key}: expected one of {list(allowed)}, got {meta[key]!r}")
    if "step" in meta and not str(meta["step"]).isdigit():
        raise CheckpointError(f"{source}: metadata step: expected a non-negative integer, got {meta['step']!r}")
    return ModelSpec(config=cfg, iters=iters, source=str(source))


def _check_config_fields(cfg: dict, where: str) -> None:
    """CheckpointError naming ``where`` and the field when a stored TwinsConfig field has the wrong
    type (each field's type is its default's: an int field holds an int, not ``"abc"``) or a value
    TwinsConfig refuses. Decision: checked here, before anything uses the value, so a tampered
    file gives this line, not ``invalid literal for int()`` from deep inside."""
    defaults = {f.name: f.default for f in dataclasses.fields(TwinsConfig)}
    for key, value in cfg.items():
        default = defaults.get(key)
        if isinstance(default, bool):
            ok = isinstance(value, bool)
        elif isinstance(default, int):
            ok = isinstance(value, int) and not isinstance(value, bool)
        elif isinstance(default, float):
            ok = isinstance(value, (int, float)) and not isinstance(value, bool)
        elif isinstance(default, str):
            ok = isinstance(value, str)
        elif key == "thing_classes":
            ok = value is None or (isinstance(value, list) and all(isinstance(v, int) and not isinstance(v, bool)
                                                                    for v in value))
        else:
            ok = value is None or isinstance(value, str)
        if not ok:
            raise CheckpointError(f"{where}.{key}: expected {type(default).__name__ if default is not None else 'a value'}"
                                  f" like the default {default!r}, got {value!r}")
    try:
        TwinsConfig(**{k: (tuple(v) if isinstance(v, list) else v) for k, v in cfg.items() if k not in _RUNTIME_FIELDS})
    except (TypeError, ValueError) as exc:
        raise CheckpointError(f"{where}: {_first_line(exc)}") from exc


def load_model_file(path: str | Path, *, teacher: bool = False) -> LoadedWeights:
    """Read weights and, where the file has it, the model's configuration.

    - ``.safetensors`` from ``twins-rt export``: the spec from its metadata; other
      safetensors files: a bare state dict (``spec = None``).
    - a ``twins-rt train`` checkpoint: ``model`` (or the EMA ``teacher`` with ``teacher=True``)
      and the spec from its ``config``; checksum verified.
    - a bare torch state dict (``weights_only=True``): ``spec = None``.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"weights file {path} does not exist")
    if path.suffix == ".safetensors":
        from safetensors import SafetensorError, safe_open

        try:
            with safe_open(str(path), framework="pt") as f:
                meta = dict(f.metadata() or {})
        except (SafetensorError, OSError) as exc:
            raise CheckpointError(f"weights {path}: not a readable safetensors file (truncated or corrupt?): "
                                  f"{_first_line(exc)}") from exc
        if teacher and meta.get("weights") not in (None, "teacher"):
            raise CheckpointError(f"--teacher: {path} holds the {meta.get('weights')!r} weights; export with --teacher")
        state = read_state_dict(path)
        spec = spec_from_metadata(meta, path)
        return LoadedWeights(state, spec, path, "export" if spec is not None else "state dict", meta)
    ckpt = load_checkpoint(path)
    if teacher:
        if ckpt.get("teacher") is None:
            raise CheckpointError(f"--teacher: {path} has no EMA teacher (not a semi-supervised checkpoint)")
        state = ckpt["teacher"]
    else:
        state = ckpt["model"]
    saved = ckpt.get("config")
    if not saved:
        return LoadedWeights(state, None, path, "state dict")
    meta = {"step": str(ckpt.get("step", "")), "weights": "teacher" if teacher else "model"}
    return LoadedWeights(state, spec_from_train_config(saved, state, path), path, "training checkpoint", meta)


def export_weights(checkpoint: str | Path, out: str | Path, *, fp16: bool = False, teacher: bool = False) -> Path:
    """Write the weights of ``checkpoint`` (a ``twins-rt train`` checkpoint or export) as safetensors,
    the model spec in its metadata (``twins_rt.model``); floating tensors in fp16 with ``fp16``.

    No optimiser, scheduler, RNG or teacher state: a fraction of the training checkpoint.
    The model is built from the spec and the weights checked against it before writing.
    """
    from safetensors import SafetensorError
    from safetensors.torch import save_file

    out = Path(out)
    if out.suffix != ".safetensors":
        raise ValueError(f"--out {out}: expected a .safetensors file name")
    loaded = load_model_file(checkpoint, teacher=teacher)
    if loaded.spec is None:
        raise CheckpointError(f"{checkpoint}: a bare state dict has no model configuration to export; expected a "
                              "checkpoint written by `twins-rt train`")
    with torch.device("meta"):
        shapes = loaded.spec.build()
    check_state_fits(shapes, loaded.state, str(checkpoint))
    tensors = {}
    for k, v in loaded.state.items():
        v = v.detach().cpu()
        if fp16 and v.is_floating_point():
            v = v.to(torch.float16)
        tensors[k] = v.contiguous().clone()  # safetensors refuses shared storage
    meta = {MODEL_META_KEY: loaded.spec.to_json(), "format": EXPORT_FORMAT, SHA256_META_KEY: state_checksum(tensors),
            "weights": "teacher" if teacher else "model", "dtype": "float16" if fp16 else "float32",
            "source": Path(checkpoint).name, **({"step": loaded.meta["step"]} if loaded.meta.get("step") else {})}
    out.parent.mkdir(parents=True, exist_ok=True)
    try:
        write_atomic(out, lambda tmp: save_file(tensors, str(tmp), metadata=meta))
    except SafetensorError as exc:  # safetensors' own error for a failed write (a full disk among them)
        raise OSError(f"could not write {out}: {_first_line(exc)}") from exc
    return out
