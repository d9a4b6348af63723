"""Reading weights and checkpoint files, which may be untrusted: the one module that does.

- :func:`torch_load`: ``torch.load(weights_only=True)`` (no code runs), errors naming the file;
- :func:`read_state_dict`: a state dict from ``.safetensors`` or a torch file;
- :func:`load_checkpoint`: a ``twins-rt train`` checkpoint (written by
  :func:`twins_rt.train.checkpoint.save_checkpoint`), its :func:`state_checksum` verified;
- :func:`upgrade_state_dict`: the older key layouts a file may hold, converted (the model's
  load hooks use the same functions);
- :func:`check_state_fits` / :func:`load_state_checked`: weights against a model, in one line.

Every failure that comes from the file (truncated, not a torch / safetensors file, flipped
bytes, weights of another model) raises :class:`~twins_rt.errors.CheckpointError` naming the
file. Decision: this module sits below ``models`` and ``train`` and imports neither: writing
checkpoints (``train.checkpoint``), exporting and building the model a file describes
(``twins_rt.weights``) import from here, never the other way.
"""

from __future__ import annotations

import codecs
import hashlib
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


#: what the readers accept, for the messages of files that are none of it
EXPECTED_WEIGHTS = ("expected a `twins-rt train` checkpoint (.pt), a `twins-rt export` .safetensors file "
                    "or a torch state dict")

#: leading bytes -> what the file is, for a file torch cannot read
_MAGIC = ((b"\x89PNG", "a PNG image"), (b"\xff\xd8\xff", "a JPEG image"), (b"PK\x03\x04", "a zip archive"),
          (b"\x80", "a Python pickle"), (b"\x1f\x8b", "a gzip file"), (b"%PDF", "a PDF document"))


def describe_file(path: Path) -> str:
    """What ``path`` looks like from its first bytes ("an empty file", "a PNG image", "a text
    file", ...), for a message about a file that is not what was expected."""
    with open(path, "rb") as f:
        head = f.read(512)
    if not head:
        return "an empty file"
    for magic, kind in _MAGIC:
        if head.startswith(magic):
            return kind
    try:
        codecs.getincrementaldecoder("utf-8")().decode(head, final=False)  # a character cut at byte 512 is fine
    except UnicodeDecodeError:
        return f"a binary file of {path.stat().st_size} bytes"
    return "a text file"


def torch_load(path: str | Path, *, map_location: str | torch.device = "cpu", what: str = "checkpoint"):
    """``torch.load(path, weights_only=True)``; a file it cannot read raises CheckpointError naming it.

    Decision: a pickle that ``weights_only`` refuses gets our own message, not PyTorch's
    paragraph, which suggests ``weights_only=False``: running the file's code is never the fix
    for an untrusted file."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{what}: file not found: {path}")
    try:
        return torch.load(str(path), map_location=map_location, weights_only=True)
    except _TORCH_LOAD_ERRORS as exc:
        detail = _unpickler_detail(exc)
        if detail.startswith("Unsupported global"):
            raise CheckpointError(f"{what} {path}: holds Python objects besides tensors ({detail}), refused: loading "
                                  f"it would run its code; {EXPECTED_WEIGHTS}") from exc
        raise CheckpointError(f"{what} {path}: not a readable torch file ({describe_file(path)}; truncated or "
                              f"corrupt?): {detail}; {EXPECTED_WEIGHTS}") from exc


def _unpickler_detail(exc: BaseException) -> str:
    """The reason inside PyTorch's ``Weights only load failed`` paragraph (its line after
    ``WeightsUnpickler error:``, e.g. ``Unsupported global: GLOBAL x.Y``), else the first line."""
    text = str(exc)
    marker = "WeightsUnpickler error:"
    if marker in text:
        rest = [line.strip() for line in text.split(marker, 1)[1].splitlines() if line.strip()]
        if rest:
            return rest[0]
    return f"{type(exc).__name__}: {_first_line(exc)}"


def read_state_dict(path: str | Path) -> dict[str, torch.Tensor]:
    """A state dict from ``.safetensors`` or a torch file (``weights_only=True``: no code runs).

    A wrapping dict (training checkpoint ``{"model": ...}``, timm ``state_dict`` /
    ``model_ema``) is unwrapped. Raises ``FileNotFoundError`` / ``CheckpointError`` naming the file.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"weights file {path} does not exist")
    if path.suffix == ".safetensors":
        sd = read_safetensors(path)
    else:
        sd = torch_load(path, what="weights")
    for key in ("model", "state_dict", "model_ema"):
        if isinstance(sd, dict) and key in sd and isinstance(sd[key], dict):
            sd = sd[key]
            break
    if not isinstance(sd, dict):
        raise CheckpointError(f"{path} does not hold a state dict (got {type(sd).__name__})")
    return sd


#: safetensors metadata key holding :func:`tensors_checksum` of the file's tensors (``twins-rt export``)
SHA256_META_KEY = "twins_rt.sha256"
#: exports whose missing checksum was already warned about (one warning per file and process)
_WARNED_NO_CHECKSUM: set[str] = set()


def read_safetensors(path: Path) -> dict[str, torch.Tensor]:
    """The tensors of a ``.safetensors`` file (:func:`read_safetensors_with_meta` without the metadata)."""
    return read_safetensors_with_meta(path)[0]


def read_safetensors_with_meta(path: Path) -> tuple[dict[str, torch.Tensor], dict[str, str]]:
    """The tensors and metadata of a ``.safetensors`` file; the checksum of a ``twins-rt export`` verified.

    Decision: a file with :data:`SHA256_META_KEY` must match it (CheckpointError naming the file
    otherwise: a flipped byte of a weight); a ``twins-rt export`` without one (written before
    exports carried it) loads with one warning; other safetensors files (no twins_rt metadata)
    carry no checksum to verify and load silently."""
    import logging

    from safetensors import SafetensorError, safe_open

    try:
        with safe_open(str(path), framework="pt") as f:
            meta = dict(f.metadata() or {})
            sd = {k: f.get_tensor(k) for k in f.keys()}
    except (SafetensorError, OSError) as exc:
        raise CheckpointError(f"weights {path}: not a readable safetensors file ({describe_file(path)}; truncated "
                              f"or corrupt?): {_first_line(exc)}; {EXPECTED_WEIGHTS}") from exc
    want = meta.get(SHA256_META_KEY)
    if want is not None:
        if state_checksum(sd) != want:
            raise CheckpointError(f"weights {path}: checksum mismatch (metadata {SHA256_META_KEY}), the file is "
                                  "corrupt (flipped bytes or a partial copy); export it again")
    elif meta.get("format", "").startswith("twins-rt-weights") and str(path) not in _WARNED_NO_CHECKSUM:
        _WARNED_NO_CHECKSUM.add(str(path))
        logging.getLogger(__name__).warning("warning: weights %s: an export without a checksum (written by an "
                                            "older twins_rt); loaded unverified, export it again to add one", path)
    return sd, meta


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


# ----------------------------------------------------------------------------- checkpoints
def load_checkpoint(path: str | Path, *, map_location: str | torch.device = "cpu", require_training: bool = False) -> dict:
    """Load a checkpoint written by :func:`twins_rt.train.checkpoint.save_checkpoint`
    (``weights_only=True``: untrusted files are safe).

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


# ----------------------------------------------------------------------------- layouts older files hold
def _stack_old(state: dict, prefix: str, parts: tuple[str, ...], new: str) -> None:
    """In place: ``prefix + part + kind`` tensors of every part, stacked along dim 0 into
    ``prefix + new + kind`` (kind = weight, bias), when all parts are there and ``new`` is not."""
    for kind in ("weight", "bias"):
        keys = [f"{prefix}{part}{kind}" for part in parts]
        if all(k in state for k in keys) and f"{prefix}{new}{kind}" not in state:
            state[f"{prefix}{new}{kind}"] = torch.cat([state.pop(k) for k in keys])


def upgrade_gru_keys(state: dict, prefix: str) -> None:
    """In place: RAFT-Stereo's ``convz`` / ``convr`` keys under ``prefix`` -> ``convzr``."""
    _stack_old(state, prefix, ("convz.", "convr."), "convzr.")


#: RAFT-Stereo's update-block layout (old key part) -> the second convolutions of
#: :class:`~twins_rt.models.update.UpdateBlock`
_OLD_HEAD_OUT = {"delta_head.2.": "delta_out.", "mask_head.2.": "mask_out."}


def upgrade_update_block_keys(state: dict, prefix: str) -> None:
    """In place: RAFT-Stereo's ``delta_head`` / ``mask_head`` keys under ``prefix`` -> ``heads``,
    ``delta_out``, ``mask_out``."""
    _stack_old(state, prefix, ("delta_head.0.", "mask_head.0."), "heads.")
    for old, new in _OLD_HEAD_OUT.items():
        for kind in ("weight", "bias"):
            if f"{prefix}{old}{kind}" in state and f"{prefix}{new}{kind}" not in state:
                state[f"{prefix}{new}{kind}"] = state.pop(f"{prefix}{old}{kind}")


def upgrade_state_dict(state: dict) -> dict:
    """A copy of ``state`` with the older layouts converted, wherever they sit (RAFT-Stereo's
    separate ``convz`` / ``convr`` and ``delta_head`` / ``mask_head``); the modules' load hooks
    (``ConvGRU``, ``UpdateBlock``) do the same, and :func:`check_state_fits` compares key names
    after this."""
    out = dict(state)
    for key in list(state):
        for marker, upgrade in (("convz.weight", upgrade_gru_keys), ("delta_head.0.weight", upgrade_update_block_keys)):
            if isinstance(key, str) and key.endswith(marker) and (key == marker or key[-len(marker) - 1] == "."):
                upgrade(out, key[: -len(marker)])
    return out


# ----------------------------------------------------------------------------- weights against a model
def check_state_fits(model: nn.Module, state: dict, source: str | Path, *, limit: int = 3) -> None:
    """Raise CheckpointError naming ``source`` and the first mismatching keys when ``state`` does
    not fit ``model`` (missing / unexpected keys, other shapes: weights of another backbone,
    class count or task); one line instead of torch's per-key listing."""
    own = model.state_dict()
    if not isinstance(state, dict) or not all(isinstance(k, str) for k in state):
        raise CheckpointError(f"{source}: expected a state dict (name -> tensor), got {type(state).__name__}")
    state = upgrade_state_dict(state)  # layouts the modules' load hooks convert (ConvGRU, UpdateBlock)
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
