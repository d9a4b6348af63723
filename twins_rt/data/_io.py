"""File helpers shared by the dataset loaders: every read names the file it could not read."""

from __future__ import annotations

import json
import logging
import re
from pathlib import Path

import cv2
import numpy as np
import torch

from twins_rt._limits import MAX_IMAGE_PIXELS
from twins_rt._names import GEOMETRIES
from twins_rt.errors import DataError, TwinsTypeError

log = logging.getLogger(__name__)


def require_dir(path: Path, what: str) -> Path:
    """Return ``path`` if it is a folder, else raise ``FileNotFoundError`` naming it."""
    if not path.is_dir():
        raise FileNotFoundError(f"{what}: folder not found: {path}")
    return path


def require_file(path: Path, what: str) -> Path:
    if not path.is_file():
        raise FileNotFoundError(f"{what}: file not found: {path}")
    return path


def imread(path: Path, flags: int) -> np.ndarray | None:
    """``cv2.imread`` without OpenCV's own log lines (``[ WARN:0@...] read_chunk ...``,
    ``[ERROR:0@...] ...``): a file it cannot decode (``None``) is reported once, by the
    reader's own error.

    The bytes are read by Python and decoded from memory (``cv2.imdecode``): ``cv2.imread``
    of a name that is not UTF-8 crashed the process (a segmentation fault in OpenCV). A file
    whose header asks for more pixels than OpenCV decodes, or that decodes to more than
    :data:`~twins_rt._limits.MAX_IMAGE_PIXELS`, raises :class:`DataError` naming it."""
    data = np.frombuffer(Path(path).read_bytes(), dtype=np.uint8)
    before = cv2.utils.logging.getLogLevel()
    cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_SILENT)
    try:
        img = cv2.imdecode(data, flags) if data.size else None
    except cv2.error as exc:  # the header's size is over OpenCV's own decoding limit
        raise DataError(f"{_shown(path)}: not decoded: {str(exc).strip().splitlines()[-1][:200]}") from None
    finally:
        cv2.utils.logging.setLogLevel(before)
    if img is not None and img.shape[0] * img.shape[1] > MAX_IMAGE_PIXELS:
        raise DataError(f"{_shown(path)}: {img.shape[1]}x{img.shape[0]} pixels, more than the "
                         f"{MAX_IMAGE_PIXELS} an image may have")
    return img


def _shown(path: Path) -> str:
    """``path`` printable on one line (a name that is not UTF-8, or holds a newline, escaped)."""
    return ascii(str(path))[1:-1] if not str(path).isprintable() else str(path)


def read_unchanged(path: Path, what: str, *, dtype: type | None = None, channels: int | None = None) -> np.ndarray:
    """``cv2.imread(path, IMREAD_UNCHANGED)`` with checks on dtype and channel count.

    OpenCV keeps 16-bit PNGs 16-bit only with ``IMREAD_UNCHANGED``; colour images come back BGR.
    """
    require_file(path, what)
    img = imread(path, cv2.IMREAD_UNCHANGED)
    if img is None:
        raise OSError(f"{what}: OpenCV could not decode {_shown(path)} (not an image, or truncated)")
    if dtype is not None and img.dtype != dtype:
        raise ValueError(f"{what}: expected {np.dtype(dtype).name} pixels in {path}, got {img.dtype}")
    got = 1 if img.ndim == 2 else img.shape[2]
    if channels is not None and got != channels:
        raise ValueError(f"{what}: expected {channels} channel(s) in {path}, got {got}")
    return img


def exif_orientation(path: Path) -> int:
    """The EXIF orientation tag of an image file (1 = stored upright; 1 when it has none or
    the file has no EXIF block that Pillow can read)."""
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as im:
            return int(im.getexif().get(0x0112, 1) or 1)
    except (OSError, UnidentifiedImageError, ValueError, Image.DecompressionBombError):
        return 1  # the size itself is checked by imread


def read_rgb(path: Path, what: str = "image") -> torch.Tensor:
    """Read an 8-bit colour image (PNG or JPG) as float32 ``(3,H,W)`` RGB in [0, 1].

    Decision: images are read as stored (``IMREAD_IGNORE_ORIENTATION``). Stereo and flow pairs
    are rectified / registered as stored, and rotating one image by its EXIF tag (OpenCV's
    default) would break the geometry and swap the size reported in errors; a file whose EXIF
    orientation is not upright gets one warning naming it."""
    require_file(path, what)
    img = imread(path, cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION)
    if img is not None and path.suffix.lower() in (".jpg", ".jpeg", ".tif", ".tiff", ".webp", ".png"):
        tag = exif_orientation(path)
        if tag != 1:
            log.warning("%s: %s carries EXIF orientation %d; read as stored (not rotated): pairs must be "
                        "rectified as stored", what, path, tag)
    if img is None:
        raise OSError(f"{what}: OpenCV could not decode {_shown(path)} (not an image, or truncated)")
    img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    return torch.from_numpy(np.ascontiguousarray(img)).permute(2, 0, 1).float().div_(255.0)


def read_indexed(path: Path, what: str) -> np.ndarray:
    """Read a single-channel label PNG (8 or 16 bit), keeping palette indices of paletted PNGs.

    OpenCV expands paletted PNGs to BGR, which loses the index, so this goes through PIL
    (installed with matplotlib).
    """
    from PIL import Image

    from PIL import UnidentifiedImageError

    require_file(path, what)
    try:
        with Image.open(path) as im:
            arr = np.array(im)
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError) as exc:  # PIL: truncated / not an image
        raise OSError(f"{what}: could not decode {path} (not an image, or truncated): {exc}") from exc
    if arr.ndim != 2:
        raise ValueError(f"{what}: expected a single-channel (or paletted) PNG at {path}, got shape {arr.shape}")
    return arr


def instances_from_ids(
    ids: np.ndarray, semantic: np.ndarray, *, ignore_index: int = 255, labels: dict[int, int] | None = None
) -> dict[str, torch.Tensor]:
    """Turn an instance-id map (0 = none) into ``{"masks": (N,H,W) bool, "labels": (N,) int64}``.

    ``labels`` maps an instance id to its class (train id); without it the class is the most
    frequent non-ignored semantic train id under the mask. Instances whose class cannot be
    determined are dropped.
    """
    masks, out_labels = [], []
    for k in np.unique(ids):
        if k == 0:
            continue
        m = ids == k
        if labels is not None:
            lab = labels.get(int(k), ignore_index)
        else:
            sem = semantic[m]
            sem = sem[sem != ignore_index]
            lab = int(np.bincount(sem).argmax()) if sem.size else ignore_index
        if lab == ignore_index:
            continue
        masks.append(m)
        out_labels.append(lab)
    h, w = ids.shape
    if masks:
        return {"masks": torch.from_numpy(np.stack(masks)), "labels": torch.tensor(out_labels, dtype=torch.int64)}
    return {"masks": torch.zeros(0, h, w, dtype=torch.bool), "labels": torch.zeros(0, dtype=torch.int64)}


def same_size(what: str, ref: Path, ref_hw: tuple[int, int], path: Path, hw: tuple[int, int]) -> None:
    """Raise DataError naming both files unless ``hw`` (H, W) equals the reference image's."""
    if tuple(hw) != tuple(ref_hw):
        raise DataError(f"{what}: {path} is {hw[1]}x{hw[0]} (WxH), but {ref} is {ref_hw[1]}x{ref_hw[0]}; "
                        "every file of a sample must have one size")


def label_ids(ids: np.ndarray, path: Path, what: str, *, limit: int = 255) -> np.ndarray:
    """Check that a label-id map holds ids in [0, ``limit``] (the lookup tables' range), naming the file."""
    if ids.size and (int(ids.max()) > limit or int(ids.min()) < 0):
        raise DataError(f"{what}: expected label ids in [0, {limit}] in {path}, got ids in "
                        f"[{int(ids.min())}, {int(ids.max())}] (a 16-bit or instance map in the label folder?)")
    return ids.astype(np.int64)


def frame_number(path: Path, pattern: str, what: str) -> int:
    """The frame number a file name carries (``pattern``: a regex with one group), or DataError naming the file."""
    m = re.fullmatch(pattern, path.name)
    if m is None:
        raise DataError(f"{what}: unexpected file name {path} (expected names matching {pattern!r}); "
                        "move stray files out of the dataset folder")
    return int(m.group(1))


def read_json(path: Path, what: str, keys: tuple[tuple[str, ...], ...]) -> dict[str, float]:
    """Read a JSON file and the numbers at ``keys`` (paths into nested objects), naming the file on failure."""
    require_file(path, what)
    try:
        data = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise DataError(f"{what}: {path} is not valid JSON: {exc}") from exc
    out = {}
    for key in keys:
        v = data
        for k in key:
            if not isinstance(v, dict) or k not in v:
                raise DataError(f"{what}: {path} has no {'.'.join(key)}")
            v = v[k]
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v):
            raise DataError(f"{what}: {path}: {'.'.join(key)} must be a finite number, got {v!r}")
        out[key[-1]] = float(v)
    return out


def names_tuple(value, name: str) -> tuple[str, ...]:
    """A tuple of names (scenes, variations): a list or tuple of strings; a bare string is a TypeError."""
    if isinstance(value, str) or not isinstance(value, (list, tuple)) or not all(isinstance(v, str) for v in value):
        hint = f" (write ({value!r},) for one)" if isinstance(value, str) else ""
        raise TwinsTypeError(f"{name}: expected a tuple or list of names{hint}, got {value!r}")
    return tuple(value)


def split_indices(n: int, split: str, train_count: int) -> range:
    """``train``: the first ``train_count`` of ``n`` sorted items, ``val``: the rest, ``all``: every one."""
    if split == "train":
        return range(min(train_count, n))
    if split == "val":
        return range(min(train_count, n), n)
    if split == "all":
        return range(n)
    raise ValueError(f"split: expected 'train', 'val' or 'all', got {split!r}")


def check_task(task: str) -> str:
    if task not in GEOMETRIES:
        raise ValueError(f"task: expected {' or '.join(map(repr, GEOMETRIES))}, got {task!r}")
    return task
