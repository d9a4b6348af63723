"""Pictures: disparity / flow colour maps, segmentation overlays, uncertainty maps, pseudo-label masks.

All functions return ``(H,W,3)`` uint8 RGB arrays; :func:`write_png` writes one (OpenCV,
converted to BGR). Colour maps come from matplotlib (Agg backend, no display needed).
Flow uses the Middlebury colour wheel (Baker et al., as RAFT's ``flow_viz``), normalised
by the largest magnitude in the picture unless ``max_flow`` is given.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import torch

from twins_rt.data.synthetic import _TINTS

CITYSCAPES_PALETTE = np.array(
    [(128, 64, 128), (244, 35, 232), (70, 70, 70), (102, 102, 156), (190, 153, 153), (153, 153, 153),
     (250, 170, 30), (220, 220, 0), (107, 142, 35), (152, 251, 152), (70, 130, 180), (220, 20, 60),
     (255, 0, 0), (0, 0, 142), (0, 0, 70), (0, 60, 100), (0, 80, 100), (0, 0, 230), (119, 11, 32)],
    dtype=np.uint8,
)


def _np(x) -> np.ndarray:
    return x.detach().float().cpu().numpy() if torch.is_tensor(x) else np.asarray(x)


def _cmap(values: np.ndarray, name: str) -> np.ndarray:
    import matplotlib

    matplotlib.use("Agg")
    return (matplotlib.colormaps[name](np.clip(values, 0.0, 1.0))[..., :3] * 255).astype(np.uint8)


def image_to_uint8(img) -> np.ndarray:
    """``(3,H,W)`` float RGB in [0, 1] -> ``(H,W,3)`` uint8."""
    a = _np(img)
    return (np.clip(a.transpose(1, 2, 0), 0, 1) * 255 + 0.5).astype(np.uint8)


def disparity_to_color(disp, *, max_disp: float | None = None, valid=None, cmap: str = "magma") -> np.ndarray:
    """``(1,H,W)`` or ``(H,W)`` disparity -> colour map (black where ``valid`` is False)."""
    d = _np(disp).reshape(_np(disp).shape[-2:])
    vmax = max_disp if max_disp is not None else max(float(np.nanmax(d)), 1e-6)
    out = _cmap(d / vmax, cmap)
    if valid is not None:
        out[~_np(valid).reshape(d.shape).astype(bool)] = 0
    return out


def _colorwheel() -> np.ndarray:
    ry, yg, gc, cb, bm, mr = 15, 6, 4, 11, 13, 6
    wheel = np.zeros((ry + yg + gc + cb + bm + mr, 3))
    c = 0
    wheel[c : c + ry, 0], wheel[c : c + ry, 1] = 255, np.floor(255 * np.arange(ry) / ry)
    c += ry
    wheel[c : c + yg, 0], wheel[c : c + yg, 1] = 255 - np.floor(255 * np.arange(yg) / yg), 255
    c += yg
    wheel[c : c + gc, 1], wheel[c : c + gc, 2] = 255, np.floor(255 * np.arange(gc) / gc)
    c += gc
    wheel[c : c + cb, 1], wheel[c : c + cb, 2] = 255 - np.floor(255 * np.arange(cb) / cb), 255
    c += cb
    wheel[c : c + bm, 2], wheel[c : c + bm, 0] = 255, np.floor(255 * np.arange(bm) / bm)
    c += bm
    wheel[c : c + mr, 2], wheel[c : c + mr, 0] = 255 - np.floor(255 * np.arange(mr) / mr), 255
    return wheel


def flow_to_color(flow, *, max_flow: float | None = None, valid=None) -> np.ndarray:
    """``(2,H,W)`` flow -> Middlebury colour coding (hue = direction, saturation = magnitude)."""
    f = _np(flow)
    u, v = f[0], f[1]
    rad = np.sqrt(u**2 + v**2)
    scale = max_flow if max_flow is not None else max(float(rad.max()), 1e-6)
    u, v, rad = u / scale, v / scale, rad / scale
    wheel = _colorwheel()
    n = wheel.shape[0]
    a = np.arctan2(-v, -u) / np.pi
    fk = (a + 1) / 2 * (n - 1)
    k0 = np.floor(fk).astype(int)
    k1 = (k0 + 1) % n
    t = fk - k0
    out = np.zeros((*u.shape, 3), dtype=np.uint8)
    for i in range(3):
        col = (1 - t) * wheel[k0, i] / 255 + t * wheel[k1, i] / 255
        small = rad <= 1
        col[small] = 1 - rad[small] * (1 - col[small])
        col[~small] *= 0.75
        out[..., i] = np.floor(255 * col)
    if valid is not None:
        out[~_np(valid).reshape(u.shape).astype(bool)] = 0
    return out


def palette(num_classes: int) -> np.ndarray:
    """Cityscapes colours for 19 classes, the synthetic tints for 8, a fixed random palette otherwise."""
    if num_classes == 19:
        return CITYSCAPES_PALETTE
    if num_classes == len(_TINTS):
        return (_TINTS * 255).astype(np.uint8)
    return np.random.default_rng(0).integers(0, 256, size=(num_classes, 3)).astype(np.uint8)


def segmentation_overlay(image, semantic, *, num_classes: int, alpha: float = 0.5, ignore_index: int = 255) -> np.ndarray:
    """Blend class colours over the image; ignored pixels keep the image."""
    img = image_to_uint8(image).astype(np.float32)
    sem = _np(semantic).astype(np.int64)
    pal = palette(num_classes).astype(np.float32)
    keep = (sem >= 0) & (sem < num_classes) & (sem != ignore_index)
    col = np.zeros_like(img)
    col[keep] = pal[sem[keep]]
    img[keep] = (1 - alpha) * img[keep] + alpha * col[keep]
    return img.astype(np.uint8)


def instance_overlay(image, masks, *, alpha: float = 0.5) -> np.ndarray:
    """Blend one random colour per instance mask over the image."""
    img = image_to_uint8(image).astype(np.float32)
    cols = np.random.default_rng(1).integers(40, 256, size=(max(len(masks), 1), 3)).astype(np.float32)
    for m, c in zip(_np(masks).astype(bool), cols):
        img[m] = (1 - alpha) * img[m] + alpha * c
    return img.astype(np.uint8)


def uncertainty_to_color(u, *, vmax: float | None = None, cmap: str = "inferno") -> np.ndarray:
    """``(1,H,W)`` sigma -> colour map normalised by its 99th percentile (or ``vmax``)."""
    a = _np(u).reshape(_np(u).shape[-2:])
    top = vmax if vmax is not None else max(float(np.percentile(a, 99)), 1e-6)
    return _cmap(a / top, cmap)


def mask_to_image(mask, image=None) -> np.ndarray:
    """Pseudo-label mask: white where selected on black, or the image dimmed where not selected."""
    m = _np(mask).reshape(_np(mask).shape[-2:]).astype(bool)
    if image is None:
        return np.repeat((m * 255).astype(np.uint8)[..., None], 3, axis=2)
    img = image_to_uint8(image).astype(np.float32)
    img[~m] *= 0.25
    return img.astype(np.uint8)


def write_png(path: str | Path, rgb: np.ndarray) -> Path:
    """Write an ``(H,W,3)`` uint8 RGB array as PNG (creating parent folders)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), np.ascontiguousarray(rgb[..., ::-1])):
        raise OSError(f"write_png: OpenCV could not write {path}")
    return path
