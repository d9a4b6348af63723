"""Typed training configuration (:class:`TrainConfig`), loadable from a TOML profile.

Defaults follow the paper (Sect. IV-B): AdamW lr 1e-4, eps 1e-8, weight decay 1e-5,
crops 512x256 (W x H), batch 2 in total. Decisions where the paper is silent:
- ``batch_size`` is per process (the paper: 2 GPUs x 1 = 2); ``steps`` counts optimiser steps.
- ``iters`` = 12 refinement iterations during training (the model's default K), sequence
  loss weights gamma = 0.9 as RAFT-Stereo; ``grad_clip`` = 1.0 (RAFT-Stereo's clip).
- ``schedule`` = ``"constant"`` (the paper fixes the learning rate); ``"onecycle"`` is
  RAFT-Stereo's linear one-cycle (1 % warm-up, linear decay) for comparison.
- ``ema_decay`` = 0.999 for the EMA teacher (semi-supervised mode only).
- ``alpha`` = 0.5: tau is the median of each uncertainty map (half the pixels kept); the
  paper tunes alpha in its supplement without giving the value here.
- Checkpoints: ``out_dir/checkpoint_last.pt`` every ``checkpoint_interval`` steps and at the
  end; with ``keep_every`` also ``out_dir/checkpoint_<step>.pt`` every ``keep_every`` steps.
- ``loss_options`` go to ``TwinsLoss`` (e.g. ``{"num_points": 1024}`` for small crops).
- ``max_minutes``: a wall-clock budget; when it is spent the run stops after the current
  step exactly as if ``steps`` had been reached (final log record, checkpoint, curve), and
  ``--resume`` continues it. ``None`` = no budget. Checked every step on one process; with
  several processes rank 0 decides and the others follow (one broadcast per log interval).
- ``amp`` applies on CUDA only, in bfloat16 unless ``amp_dtype = "float16"`` (then with a
  GradScaler); on CPU training runs in float32.
- SyntheticScenes are rendered at the crop size unless ``data.options`` gives a ``size``
  (issue 11: the paper's 256x512 crop is larger than the scenes' own 128x256 default, so
  ``twins-rt train`` with default settings stopped in RandomCrop). Rendered scenes have no
  natural size, the crop is the paper's for every dataset, so the scenes follow the crop
  (the random crop is then the whole scene); the size is written into ``data.options``, so
  checkpoints and ``twins-rt eval`` see it. An explicit ``size`` smaller than the crop is
  refused by ``validate`` naming both.
"""

from __future__ import annotations

import tomllib
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path

from twins_rt.data.registry import DataConfig

MODES = ("supervised", "semi")


@dataclass
class ModelConfig:
    """Arguments of :func:`twins_rt.create_model`; ``options`` holds any other TwinsConfig field
    (small-model knobs for tests: ``decoder_layers``, ``num_queries``, ``decoder_dim``, ...).
    ``num_classes = None`` takes the dataset's number of classes."""

    backbone: str = "tiny"
    geometry: str = "stereo"
    parsing: str = "semantic"
    num_classes: int | None = None
    backend: str | None = None
    iters: int = 12
    options: dict = field(default_factory=dict)


@dataclass
class TrainConfig:
    """Everything :func:`twins_rt.train.train` needs (see the module docstring for defaults)."""

    model: ModelConfig = field(default_factory=ModelConfig)
    data: DataConfig = field(default_factory=DataConfig)
    mode: str = "supervised"
    steps: int = 1000
    max_minutes: float | None = None
    batch_size: int = 1
    lr: float = 1e-4
    weight_decay: float = 1e-5
    eps: float = 1e-8
    schedule: str = "constant"
    grad_clip: float = 1.0
    crop: tuple[int, int] | None = (256, 512)
    alpha: float = 0.5
    ema_decay: float = 0.999
    amp: bool = True
    amp_dtype: str = "bfloat16"
    geometry_weight: float = 1.0
    uncertainty_weight: float = 1.0
    parsing_weight: float = 1.0
    loss_options: dict = field(default_factory=dict)
    out_dir: str = "runs/train"
    resume: str | None = None
    init: str | None = None
    log_interval: int = 10
    checkpoint_interval: int = 500
    keep_every: int | None = None
    seed: int = 0
    num_workers: int = 0
    device: str | None = None
    progress: bool = True
    find_unused_parameters: bool = True

    def __post_init__(self) -> None:
        if isinstance(self.model, dict):
            self.model = ModelConfig(**self.model)
        if isinstance(self.data, dict):
            self.data = DataConfig(**self.data)
        if self.crop is not None:
            self.crop = (int(self.crop[0]), int(self.crop[1]))
        if self.data.name == "synthetic" and self.crop is not None and "size" not in self.data.options:
            # rendered scenes follow the crop (module docstring); a copy, the caller's DataConfig is untouched
            self.data = replace(self.data, options={**self.data.options, "size": list(self.crop)})
        self.validate()

    def validate(self) -> None:
        def need(ok: bool, name: str, expected: str, got) -> None:
            if not ok:
                raise ValueError(f"TrainConfig.{name}: expected {expected}, got {got!r}")

        need(self.mode in MODES, "mode", f"one of {MODES}", self.mode)
        need(self.steps >= 0, "steps", ">= 0", self.steps)
        need(self.max_minutes is None or self.max_minutes > 0, "max_minutes", "None or > 0", self.max_minutes)
        need(self.batch_size >= 1, "batch_size", ">= 1", self.batch_size)
        need(self.lr > 0, "lr", "> 0", self.lr)
        need(self.schedule in ("constant", "onecycle"), "schedule", "'constant' or 'onecycle'", self.schedule)
        need(0.0 <= self.alpha < 1.0, "alpha", "a value in [0, 1)", self.alpha)
        need(0.0 <= self.ema_decay <= 1.0, "ema_decay", "a value in [0, 1]", self.ema_decay)
        need(self.amp_dtype in ("bfloat16", "float16"), "amp_dtype", "'bfloat16' or 'float16'", self.amp_dtype)
        need(self.log_interval >= 1, "log_interval", ">= 1", self.log_interval)
        need(self.checkpoint_interval >= 1, "checkpoint_interval", ">= 1", self.checkpoint_interval)
        need(self.model.iters >= 2, "model.iters", ">= 2 (the uncertainty compares iterations)", self.model.iters)
        need(self.crop is None or (self.crop[0] % 32 == 0 and self.crop[1] % 32 == 0), "crop",
             "(H, W) multiples of 32 or None", self.crop)
        if self.data.name == "synthetic" and self.crop is not None and "size" in self.data.options:
            size = tuple(self.data.options["size"])
            need(len(size) == 2 and self.crop[0] <= size[0] and self.crop[1] <= size[1], "crop",
                 f"(H, W) at most the synthetic scene size data.options.size = {size}", self.crop)
        need(self.model.geometry == self.data.task, "model.geometry", f"the data task {self.data.task!r}", self.model.geometry)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["crop"] = list(self.crop) if self.crop is not None else None
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "TrainConfig":
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"TrainConfig: unknown fields {unknown}; valid: {sorted(known)}")
        return cls(**d)

    @classmethod
    def from_toml(cls, path: str | Path) -> "TrainConfig":
        """Load a profile: top-level fields plus ``[model]``, ``[model.options]``, ``[data]`` tables."""
        with open(path, "rb") as f:
            return cls.from_dict(tomllib.load(f))
