"""Reading weights from untrusted files: safetensors, or ``torch.load(weights_only=True)``.

Every failure that comes from the file (truncated, not a torch / safetensors file, weights
of another model) raises :class:`~twins_rt.errors.CheckpointError` naming the file.
"""

from __future__ import annotations

import pickle
from pathlib import Path

import torch
from torch import nn

from twins_rt.errors import CheckpointError

#: what torch.load raises on a truncated / corrupt / foreign file (a zip error, an empty file,
#: a pickle that is not weights-only)
_TORCH_LOAD_ERRORS = (RuntimeError, EOFError, pickle.UnpicklingError, ValueError, KeyError, IndexError,
                      UnicodeDecodeError, AttributeError)


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return text[0] if text else type(exc).__name__


def torch_load(path: str | Path, *, map_location: str | torch.device = "cpu", what: str = "checkpoint"):
    """``torch.load(path, weights_only=True)``; a file it cannot read raises CheckpointError naming it."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{what}: file not found: {path}")
    try:
        return torch.load(str(path), map_location=map_location, weights_only=True)
    except _TORCH_LOAD_ERRORS as exc:
        raise CheckpointError(f"{what} {path}: not a readable torch file (truncated or corrupt?): "
                              f"{type(exc).__name__}: {_first_line(exc)}") from exc


def read_state_dict(path: str | Path) -> dict[str, torch.Tensor]:
    """A state dict from ``.safetensors`` or a torch file (``weights_only=True``: no code runs).

    A wrapping dict (training checkpoint ``{"model": ...}``, timm ``state_dict`` /
    ``model_ema``) is unwrapped. Raises ``FileNotFoundError`` / ``CheckpointError`` naming the file.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"weights file {path} does not exist")
    if path.suffix == ".safetensors":
        from safetensors import SafetensorError
        from safetensors.torch import load_file

        try:
            sd = load_file(str(path))
        except SafetensorError as exc:
            raise CheckpointError(f"weights {path}: not a readable safetensors file (truncated or corrupt?): "
                                  f"{_first_line(exc)}") from exc
    else:
        sd = torch_load(path, what="weights")
    for key in ("model", "state_dict", "model_ema"):
        if isinstance(sd, dict) and key in sd and isinstance(sd[key], dict):
            sd = sd[key]
            break
    if not isinstance(sd, dict):
        raise CheckpointError(f"{path} does not hold a state dict (got {type(sd).__name__})")
    return sd


def check_state_fits(model: nn.Module, state: dict, source: str | Path, *, limit: int = 3) -> None:
    """Raise CheckpointError naming ``source`` and the first mismatching keys when ``state`` does
    not fit ``model`` (missing / unexpected keys, other shapes: weights of another backbone,
    class count or task); one line instead of torch's per-key listing."""
    own = model.state_dict()
    if not isinstance(state, dict) or not all(isinstance(k, str) for k in state):
        raise CheckpointError(f"{source}: expected a state dict (name -> tensor), got {type(state).__name__}")
    shapes = [f"{k} {tuple(v.shape)} in the file vs {tuple(own[k].shape)} in the model"
              for k, v in state.items() if k in own and torch.is_tensor(v) and tuple(v.shape) != tuple(own[k].shape)]
    missing = [k for k in own if k not in state]
    unexpected = [k for k in state if k not in own]
    if not (shapes or missing or unexpected):
        return
    parts = []
    if shapes:
        parts.append(f"{len(shapes)} tensor(s) of another shape, first: {'; '.join(shapes[:limit])}")
    if missing:
        parts.append(f"{len(missing)} missing, first: {missing[:limit]}")
    if unexpected:
        parts.append(f"{len(unexpected)} unexpected, first: {unexpected[:limit]}")
    raise CheckpointError(f"{source}: weights do not fit the model (another backbone, class count or task?): "
                          + "; ".join(parts))


def load_state_checked(model: nn.Module, state: dict, source: str | Path) -> None:
    """``model.load_state_dict(state)`` after :func:`check_state_fits` (strict)."""
    check_state_fits(model, state, source)
    model.load_state_dict(state)
