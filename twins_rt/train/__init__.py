"""Training: pseudo-label selection, EMA teacher, checkpoints, logs and the training loop.

The loss functions live in :mod:`twins_rt.train.losses` (re-exported lazily below, so
importing this package does not import scipy).
"""

from __future__ import annotations

from twins_rt.train.checkpoint import load_checkpoint, save_checkpoint
from twins_rt.train.config import ModelConfig, TrainConfig
from twins_rt.train.ema import EMATeacher
from twins_rt.train.pseudo import pseudo_label_mask, quantile_threshold, selected_share

_LAZY = {
    "Trainer": "twins_rt.train.loop", "build_model": "twins_rt.train.loop", "TrainResult": "twins_rt.train.loop", "train": "twins_rt.train.loop",
    "Objective": "twins_rt.train.objective", "losses": "twins_rt.train.losses",
    "TwinsLoss": "twins_rt.train.losses", "SetCriterion": "twins_rt.train.losses",
    "sequence_l1_loss": "twins_rt.train.losses", "uncertainty_loss": "twins_rt.train.losses",
}


def __getattr__(name: str):
    if name in _LAZY:
        import importlib

        mod = importlib.import_module(_LAZY[name])
        return mod if name == "losses" else getattr(mod, name)
    raise AttributeError(f"module 'twins_rt.train' has no attribute {name!r}")


__all__ = [
    "quantile_threshold", "pseudo_label_mask", "selected_share", "EMATeacher", "TrainConfig", "ModelConfig",
    "save_checkpoint", "load_checkpoint", *_LAZY,
]
