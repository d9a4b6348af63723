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

This module writes; reading (:func:`load_checkpoint`, :func:`state_checksum`,
:func:`model_state`) lives in :mod:`twins_rt._state` with every other reader of weights
files, and is re-exported here for the callers that import it from ``train``.
"""

from __future__ import annotations

import errno
import logging
import os
import secrets
import random
from pathlib import Path

import numpy as np
import torch

from twins_rt._files import fsync_path
from twins_rt._state import load_checkpoint, model_state, state_checksum

FORMAT = 2

log = logging.getLogger(__name__)

__all__ = ["FORMAT", "load_checkpoint", "model_state", "rng_state", "save_checkpoint", "set_rng_state",
           "state_checksum"]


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
    fsync_path(path.parent)
    return path
