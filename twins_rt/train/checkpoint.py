"""Atomic, resumable checkpoints.

A checkpoint is one ``torch.save`` dict holding only tensors and plain Python values (so it
loads with ``torch.load(..., weights_only=True)``): ``model``, ``optimizer``, ``scaler``,
``scheduler``, ``teacher`` (or None), ``step`` (optimiser steps done), ``rng`` (torch CPU
and CUDA generator states, numpy and Python ``random`` states), ``config`` (the TrainConfig
as a dict) and ``format`` (version). It is written to ``<path>.tmp`` and moved into place
with ``os.replace`` so a crash never leaves a half-written file under the final name.
"""

from __future__ import annotations

import os
import random
from pathlib import Path

import numpy as np
import torch

FORMAT = 1


def rng_state() -> dict:
    """All generator states a training step may consume."""
    np_state = np.random.get_state()
    return {
        "torch": torch.get_rng_state(),
        "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else [],
        "numpy": {"keys": torch.from_numpy(np_state[1].astype(np.int64)), "pos": int(np_state[2]),
                  "has_gauss": int(np_state[3]), "cached": float(np_state[4])},
        "python": random.getstate(),
    }


def set_rng_state(state: dict) -> None:
    torch.set_rng_state(state["torch"])
    if state["cuda"] and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])
    n = state["numpy"]
    np.random.set_state(("MT19937", n["keys"].numpy().astype(np.uint32), n["pos"], n["has_gauss"], n["cached"]))
    py = state["python"]
    random.setstate((py[0], tuple(py[1]), py[2]))


def save_checkpoint(path: str | Path, state: dict) -> Path:
    """Write ``state`` to ``path`` atomically (tmp file in the same folder + ``os.replace``)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    torch.save({"format": FORMAT, **state}, tmp)
    os.replace(tmp, path)
    return path


def load_checkpoint(path: str | Path, *, map_location: str | torch.device = "cpu") -> dict:
    """Load a checkpoint written by :func:`save_checkpoint` (``weights_only=True``: untrusted files are safe)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint: file not found: {path}")
    state = torch.load(path, map_location=map_location, weights_only=True)
    if not isinstance(state, dict) or "model" not in state:
        raise ValueError(f"checkpoint: expected a dict with a 'model' entry in {path}, got {type(state).__name__}")
    return state


def model_state(state: dict) -> dict:
    """The model weights of a loaded checkpoint (a training checkpoint or a bare state dict)."""
    return state["model"] if "model" in state and isinstance(state["model"], dict) else state
