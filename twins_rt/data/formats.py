"""The field's geometry file formats: PFM, Middlebury ``.flo``, KITTI 16-bit PNGs (read and write).

- **PFM** (Portable Float Map, as Middlebury 2014, ETH3D and SceneFlow store disparity):
  a header ``Pf`` (1 channel) or ``PF`` (3 channels), ``W H``, and a scale whose SIGN gives
  the byte order (negative = little endian, positive = big endian); then float32 rows from
  BOTTOM to TOP. Infinity marks unknown disparity (Middlebury, ETH3D).
  :func:`write_pfm` writes little endian (scale -1.0), as the Middlebury tools do.
- **.flo** (Middlebury optical flow, Sintel): float32 magic ``202021.25`` (bytes ``PIEH``),
  int32 width, int32 height, then interleaved (u, v) float32, rows top to bottom, little
  endian. Values above 1e9 mark unknown flow.
- **KITTI disparity PNG**: uint16, ``d = I / 256``, 0 = invalid (values are clipped to
  [0, 65535/256] and rounded on writing; a valid pixel of disparity 0 is written as 1/256
  so it does not read back as invalid).
- **KITTI flow PNG**: uint16 3-channel (R, G, B) = (u * 64 + 2**15, v * 64 + 2**15, valid),
  OpenCV's BGR order handled here.

Every reader names the file it could not read (:class:`~twins_rt.errors.DataError`).
"""

from __future__ import annotations

import re
from pathlib import Path

import cv2
import numpy as np

from twins_rt._files import write_bytes_atomic
from twins_rt.errors import DataError

FLO_MAGIC = 202021.25
FLO_UNKNOWN = 1e9


# ----------------------------------------------------------------------------- PFM
def read_pfm(path: str | Path) -> np.ndarray:
    """``(H, W)`` (``Pf``) or ``(H, W, 3)`` (``PF``) float32, rows top to bottom (the file's are flipped)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"PFM: file not found: {path}")
    data = path.read_bytes()
    # header: three whitespace-separated tokens, then exactly one whitespace byte before the data
    m = re.match(rb"(P[Ff])\s+(\d+)\s+(\d+)\s+([-+0-9.eE]+)\s", data)
    if m is None:
        raise DataError(f"PFM {path}: expected a header 'Pf' or 'PF', 'W H', scale, got {data[:32]!r}")
    channels = 3 if m.group(1) == b"PF" else 1
    w, h = int(m.group(2)), int(m.group(3))
    try:
        scale = float(m.group(4))
    except ValueError as exc:
        raise DataError(f"PFM {path}: scale: expected a number, got {m.group(4)!r}") from exc
    if scale == 0:
        raise DataError(f"PFM {path}: scale: expected a non-zero number (its sign gives the byte order), got 0")
    dtype = np.dtype("<f4") if scale < 0 else np.dtype(">f4")
    need = w * h * channels * 4
    body = data[m.end():]
    if len(body) < need:
        raise DataError(f"PFM {path}: expected {need} bytes of {w}x{h}x{channels} float32, got {len(body)} (truncated?)")
    arr = np.frombuffer(body[:need], dtype=dtype).reshape(h, w, channels) if channels == 3 else \
        np.frombuffer(body[:need], dtype=dtype).reshape(h, w)
    return np.ascontiguousarray(np.flipud(arr)).astype(np.float32)


def encode_pfm(array: np.ndarray, *, little_endian: bool = True, path: str | Path = "PFM") -> bytes:
    """``(H, W)`` or ``(H, W, 3)`` float32 as PFM bytes (rows bottom to top; scale -1 = little endian)."""
    a = np.asarray(array, dtype=np.float32)
    if not (a.ndim == 2 or (a.ndim == 3 and a.shape[2] == 3)):
        raise ValueError(f"write_pfm {path}: expected an (H, W) or (H, W, 3) array, got shape {a.shape}")
    kind = "PF" if a.ndim == 3 else "Pf"
    scale = -1.0 if little_endian else 1.0
    body = np.flipud(a).astype("<f4" if little_endian else ">f4").tobytes()
    return f"{kind}\n{a.shape[1]} {a.shape[0]}\n{scale}\n".encode("ascii") + body


def write_pfm(path: str | Path, array: np.ndarray, *, little_endian: bool = True) -> Path:
    """Write ``(H, W)`` or ``(H, W, 3)`` float32 as PFM (:func:`encode_pfm`), whole."""
    path = Path(path)
    data = encode_pfm(array, little_endian=little_endian, path=path)
    path.parent.mkdir(parents=True, exist_ok=True)
    return write_bytes_atomic(path, data)


# ----------------------------------------------------------------------------- .flo
def read_flo(path: str | Path) -> np.ndarray:
    """``(2, H, W)`` float32 (u, v) from a Middlebury ``.flo`` file."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f".flo: file not found: {path}")
    data = path.read_bytes()
    if len(data) < 12:
        raise DataError(f".flo {path}: expected a 12-byte header, got {len(data)} bytes")
    magic = float(np.frombuffer(data[:4], "<f4")[0])
    if magic != FLO_MAGIC:
        raise DataError(f".flo {path}: expected the magic number {FLO_MAGIC} ('PIEH'), got {magic} {data[:4]!r}")
    w, h = (int(v) for v in np.frombuffer(data[4:12], "<i4"))
    if w <= 0 or h <= 0 or w > 100_000 or h > 100_000:
        raise DataError(f".flo {path}: expected a positive width and height, got {w}x{h}")
    need = w * h * 2 * 4
    if len(data) - 12 < need:
        raise DataError(f".flo {path}: expected {need} bytes of {w}x{h}x2 float32, got {len(data) - 12} (truncated?)")
    flow = np.frombuffer(data[12:12 + need], "<f4").reshape(h, w, 2)
    return np.ascontiguousarray(flow.transpose(2, 0, 1)).astype(np.float32)


def encode_flo(flow: np.ndarray, *, path: str | Path = ".flo") -> bytes:
    """``(2, H, W)`` float32 flow as Middlebury ``.flo`` bytes."""
    f = np.asarray(flow, dtype=np.float32)
    if f.ndim != 3 or f.shape[0] != 2:
        raise ValueError(f"write_flo {path}: expected a (2, H, W) array, got shape {f.shape}")
    h, w = f.shape[1:]
    header = np.array([FLO_MAGIC], "<f4").tobytes() + np.array([w, h], "<i4").tobytes()
    return header + f.transpose(1, 2, 0).astype("<f4").tobytes()


def write_flo(path: str | Path, flow: np.ndarray) -> Path:
    """Write ``(2, H, W)`` float32 flow as a Middlebury ``.flo`` file (:func:`encode_flo`), whole."""
    path = Path(path)
    data = encode_flo(flow, path=path)
    path.parent.mkdir(parents=True, exist_ok=True)
    return write_bytes_atomic(path, data)


# ----------------------------------------------------------------------------- KITTI PNGs
def encode_png(path: Path, img: np.ndarray) -> bytes:
    """``img`` (OpenCV's channel order) encoded as PNG bytes; ``path`` only names it in the error."""
    ok, buf = cv2.imencode(".png", img)
    if not ok:
        raise ValueError(f"OpenCV could not encode {path} as PNG (array {img.dtype} {img.shape})")
    return buf.tobytes()


def write_png_array(path: str | Path, img: np.ndarray) -> Path:
    """``img`` (OpenCV's channel order: uint8 / uint16, 1 or 3 channels) as a PNG, written whole
    (:func:`~twins_rt._files.write_bytes_atomic`), parent folders created."""
    path = Path(path)
    data = encode_png(path, img)
    path.parent.mkdir(parents=True, exist_ok=True)
    return write_bytes_atomic(path, data)


def encode_npy(array: np.ndarray) -> bytes:
    """``array`` as ``.npy`` bytes (``allow_pickle=False``)."""
    import io

    buf = io.BytesIO()
    np.save(buf, np.asarray(array), allow_pickle=False)
    return buf.getvalue()


def encode_json(obj) -> bytes:
    """``obj`` as indented JSON bytes (decision: non-finite floats as ``null``: strict JSON has no NaN)."""
    import json

    return (json.dumps(_json_finite(obj), indent=2, allow_nan=False) + "\n").encode("utf-8")


def write_npy(path: str | Path, array: np.ndarray) -> Path:
    """``array`` as ``.npy`` (:func:`encode_npy`), written whole."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    return write_bytes_atomic(path, encode_npy(array))


def write_json(path: str | Path, obj) -> Path:
    """``obj`` as indented JSON (:func:`encode_json`), written whole."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    return write_bytes_atomic(path, encode_json(obj))


def _json_finite(obj):
    if isinstance(obj, float):
        return obj if np.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _json_finite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_json_finite(v) for v in obj]
    return obj



def write_kitti_disparity(path: str | Path, disparity: np.ndarray, valid: np.ndarray | None = None) -> Path:
    """``(H, W)`` disparity px -> uint16 PNG ``round(d * 256)``, 0 where invalid (or not finite)."""
    return write_png_array(path, kitti_disparity_array(disparity, valid))


def kitti_disparity_array(disparity: np.ndarray, valid: np.ndarray | None = None) -> np.ndarray:
    """The uint16 array of :func:`write_kitti_disparity`."""
    d = np.asarray(disparity, dtype=np.float64)
    ok = np.isfinite(d) & (d >= 0) if valid is None else (np.asarray(valid, bool) & np.isfinite(d))
    q = np.clip(np.round(np.where(ok, d, 0) * 256.0), 1, 65535).astype(np.uint16)
    q[~ok] = 0
    return q


def read_kitti_disparity(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """uint16 KITTI disparity PNG -> (disparity px float32, valid bool)."""
    from twins_rt.data._io import read_unchanged
    from twins_rt.data.kitti2015 import decode_disparity

    return decode_disparity(read_unchanged(Path(path), "KITTI disparity PNG", dtype=np.uint16, channels=1))


def write_kitti_flow(path: str | Path, flow: np.ndarray, valid: np.ndarray | None = None) -> Path:
    """``(2, H, W)`` flow px -> uint16 RGB PNG (u * 64 + 2**15, v * 64 + 2**15, valid)."""
    return write_png_array(path, kitti_flow_array(flow, valid))


def kitti_flow_array(flow: np.ndarray, valid: np.ndarray | None = None) -> np.ndarray:
    """The uint16 array of :func:`write_kitti_flow`, in OpenCV's (B, G, R) order."""
    f = np.asarray(flow, dtype=np.float64)
    ok = np.isfinite(f).all(0) if valid is None else (np.asarray(valid, bool) & np.isfinite(f).all(0))
    q = np.clip(np.round(np.where(ok, f, 0) * 64.0 + 2.0**15), 0, 65535).astype(np.uint16)
    rgb = np.stack([q[0], q[1], ok.astype(np.uint16)], axis=-1)
    return np.ascontiguousarray(rgb[..., ::-1])


def read_kitti_flow(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """uint16 KITTI flow PNG -> (flow (2, H, W) float32, valid (H, W) bool)."""
    from twins_rt.data._io import read_unchanged
    from twins_rt.data.kitti2015 import decode_flow

    return decode_flow(read_unchanged(Path(path), "KITTI flow PNG", dtype=np.uint16, channels=3))


# ----------------------------------------------------------------------------- any of them
def read_geometry(path: str | Path, task: str) -> tuple[np.ndarray, np.ndarray]:
    """Ground truth by extension -> (``(1|2, H, W)`` float32, valid ``(H, W)`` bool).

    ``.pfm`` (disparity; inf / nan invalid), ``.flo`` (flow; > 1e9 invalid), ``.png`` (KITTI
    16-bit disparity or flow), ``.npy`` (``(H, W)`` / ``(1|2, H, W)``; non-finite invalid).
    """
    path = Path(path)
    ext = path.suffix.lower()
    dims = 1 if task == "stereo" else 2
    if ext == ".pfm":
        a = read_pfm(path)
        a = a[None] if a.ndim == 2 else a.transpose(2, 0, 1)[:dims]
    elif ext == ".flo":
        a = read_flo(path)
        a = np.where(np.abs(a) > FLO_UNKNOWN, np.nan, a)
    elif ext == ".png":
        if task == "stereo":
            d, v = read_kitti_disparity(path)
            return d[None], v
        return read_kitti_flow(path)
    elif ext == ".npy":
        a = np.load(path, allow_pickle=False).astype(np.float32)
        a = a[None] if a.ndim == 2 else a
    else:
        raise DataError(f"ground truth {path}: expected .pfm, .flo, .png (KITTI 16-bit) or .npy, got {ext!r}")
    if a.ndim != 3 or a.shape[0] != dims:
        raise DataError(f"ground truth {path}: expected {dims} channel(s) of {task} ground truth, got shape {a.shape}")
    valid = np.isfinite(a).all(0)
    return np.where(np.isfinite(a), a, 0).astype(np.float32), valid
