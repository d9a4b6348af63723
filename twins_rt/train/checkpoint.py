"""Atomic, resumable, checksummed checkpoints.

A checkpoint is one ``torch.save`` dict holding only tensors and plain Python values (so it
loads with ``torch.load(..., weights_only=True)``): ``model``, ``optimizer``, ``scaler``,
``scheduler``, ``teacher`` (or None), ``step`` (optimiser steps done), ``rng`` (torch CPU
and CUDA generator states, numpy and Python ``random`` states), ``config`` (the TrainConfig
as a dict), ``format`` (version) and ``checksum``.

Writing: to ``<path>.<pid>-<random>.tmp`` (a name unique to the writer), flushed and fsynced, then moved into place with ``os.replace``
(and the folder fsynced), so a crash never leaves a half-written file under the final name.
A failed write (a full disk, a read-only folder) removes the temporary file and raises ``OSError``
naming the path ("disk full" for ENOSPC).

``checksum`` (format 2) is the SHA-256 of every other entry, walked in a canonical order
(dict keys sorted; tensors by dtype, shape and bytes; plain values by ``repr``). Loading
verifies it, so flipped bytes in a tensor are reported instead of training on them; a
file whose zip structure is damaged already fails in ``torch.load`` and is reported the
same way (:class:`~twins_rt.errors.CheckpointError`). Files without a checksum (format 1,
bare state dicts) load unverified.
"""

from __future__ import annotations

import errno
import hashlib
import logging
import os
import secrets
import random
from pathlib import Path

import numpy as np
import torch

from twins_rt._state import torch_load
from twins_rt.errors import CheckpointError

FORMAT = 2

log = logging.getLogger(__name__)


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
    # RNG states are CPU byte tensors; a checkpoint loaded with map_location="cuda" moved them
    torch.set_rng_state(state["torch"].cpu())
    if state["cuda"] and torch.cuda.is_available():
        # one state per GPU the saving process saw; a machine with fewer GPUs restores those it has
        for i, s in enumerate(state["cuda"][:torch.cuda.device_count()]):
            torch.cuda.set_rng_state(s.cpu(), i)
    n = state["numpy"]
    np.random.set_state(("MT19937", n["keys"].cpu().numpy().astype(np.uint32), n["pos"], n["has_gauss"], n["cached"]))
    py = state["python"]
    random.setstate((py[0], tuple(py[1]), py[2]))


# ----------------------------------------------------------------------------- checksum
def _digest(h, obj) -> None:
    if torch.is_tensor(obj):
        t = obj.detach().cpu().contiguous()
        h.update(f"T{t.dtype}{tuple(t.shape)}".encode())
        if t.numel():
            h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes())
    elif isinstance(obj, dict):
        h.update(f"D{len(obj)}".encode())
        for k in sorted(obj, key=repr):
            h.update(repr(k).encode())
            _digest(h, obj[k])
    elif isinstance(obj, (list, tuple)):  # a saved tuple may load as a list: the same digest
        h.update(f"L{len(obj)}".encode())
        for v in obj:
            _digest(h, v)
    else:
        h.update(f"V{type(obj).__name__}{obj!r}".encode())


def state_checksum(state: dict) -> str:
    """SHA-256 (hex) of every entry of ``state`` except ``checksum``."""
    h = hashlib.sha256()
    _digest(h, {k: v for k, v in state.items() if k != "checksum"})
    return h.hexdigest()


# ----------------------------------------------------------------------------- writing
def _raw_write(f, data) -> int:
    """One write to the open ``.tmp`` file (a separate function so tests can make the disk full)."""
    return f.write(data)


class _File:
    """The file object torch.save writes through; keeps the OSError that torch turns into a RuntimeError."""

    def __init__(self, f) -> None:
        self.f = f
        self.error: OSError | None = None

    def write(self, data) -> int:
        try:
            return _raw_write(self.f, data)
        except OSError as exc:
            self.error = exc
            raise

    def flush(self) -> None:
        self.f.flush()


def _fsync_dir(folder: Path) -> None:
    fd = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def save_checkpoint(path: str | Path, state: dict) -> Path:
    """Write ``state`` (plus ``format`` and ``checksum``) to ``path`` atomically (see the module docstring)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f"{path.name}.{os.getpid()}-{secrets.token_hex(4)}.tmp")  # unique per writer
    full = {"format": FORMAT, **state}
    full["checksum"] = state_checksum(full)
    done = False
    try:
        with open(tmp, "wb") as f:
            out = _File(f)
            try:
                torch.save(full, out)
            except RuntimeError as exc:  # torch reports a failed write as a RuntimeError
                if out.error is None:
                    raise
                raise out.error from exc
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
        done = True
    except OSError as exc:
        if exc.errno == errno.ENOSPC:
            raise OSError(errno.ENOSPC, f"disk full: could not write checkpoint {path} "
                          f"(the partial {tmp.name} was removed)") from exc
        raise OSError(exc.errno, f"could not write checkpoint {path}: {exc.strerror or exc}") from exc
    finally:
        if not done:
            tmp.unlink(missing_ok=True)
    _fsync_dir(path.parent)
    return path


# ----------------------------------------------------------------------------- reading
def load_checkpoint(path: str | Path, *, map_location: str | torch.device = "cpu", require_training: bool = False) -> dict:
    """Load a checkpoint written by :func:`save_checkpoint` (``weights_only=True``: untrusted files are safe).

    A bare state dict (name -> tensor, e.g. ``model.state_dict()``) is accepted and returned
    as ``{"model": state}``, unless ``require_training`` (``--resume`` needs the optimiser,
    step and RNG states). The checksum, when present, is verified.
    """
    path = Path(path)
    state = torch_load(path, map_location=map_location, what="checkpoint")
    if not isinstance(state, dict):
        raise CheckpointError(f"checkpoint {path}: expected a dict, got {type(state).__name__}")
    if "model" not in state:
        if state and all(isinstance(k, str) and torch.is_tensor(v) for k, v in state.items()):
            if require_training:
                raise CheckpointError(f"checkpoint {path}: a bare state dict (weights only) cannot be resumed; "
                                      "expected a checkpoint written by `twins-rt train` (use --init for weights)")
            return {"model": state}
        raise CheckpointError(f"checkpoint {path}: expected a training checkpoint (a dict with a 'model' entry) or "
                              f"a bare state dict, got a dict with keys {sorted(map(str, state))[:5]}")
    if "checksum" in state:
        if state_checksum(state) != state["checksum"]:
            raise CheckpointError(f"checkpoint {path}: checksum mismatch, the file is corrupt "
                                  "(flipped bytes or a partial copy); use another checkpoint")
    if require_training:
        missing = [k for k in ("optimizer", "scheduler", "step", "rng") if k not in state]
        if missing:
            raise CheckpointError(f"checkpoint {path}: cannot resume, entries {missing} are missing")
    return state


def model_state(state: dict) -> dict:
    """The model weights of a loaded checkpoint (a training checkpoint or a bare state dict)."""
    return state["model"] if "model" in state and isinstance(state["model"], dict) else state
