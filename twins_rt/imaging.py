"""Images in and out of the model, for ``eval`` and ``deploy`` alike: input padding and pictures.

:func:`pad_to_multiple` pads the model's inputs to its stride. Pictures: disparity / flow
colour maps, segmentation overlays, uncertainty maps, pseudo-label masks.

All functions return ``(H,W,3)`` uint8 RGB arrays; :func:`write_png` writes one (OpenCV,
converted to BGR). Colour maps come from matplotlib (Agg backend, no display needed).
Flow uses the Middlebury colour wheel (Baker et al., as RAFT's ``flow_viz``), normalised
by the largest magnitude in the picture (torchvision's ``flow_to_image``) unless
``max_flow`` is given (the same wheel, written out here: torchvision has no fixed scale).
Overlays blend with torchvision's ``draw_segmentation_masks``.

Annotated pictures (``colorbar=True`` / ``legend=True`` / ``class_names``) get a white
panel on the right: a colour bar with its range written at both ends and its label
(disparity in px on ``[0, max_disp]``; the uncertainty on its own robust range, the 2nd to
98th percentile, stated on the bar, so an almost constant map is not one solid colour),
a flow colour wheel with the magnitude it stands for, or one swatch per class / instance
with its name (and score). The picture itself keeps the input's size, left of the panel.
"""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from twins_rt.data.synthetic import _TINTS

CITYSCAPES_PALETTE = np.array(
    [(128, 64, 128), (244, 35, 232), (70, 70, 70), (102, 102, 156), (190, 153, 153), (153, 153, 153),
     (250, 170, 30), (220, 220, 0), (107, 142, 35), (152, 251, 152), (70, 130, 180), (220, 20, 60),
     (255, 0, 0), (0, 0, 142), (0, 0, 70), (0, 60, 100), (0, 80, 100), (0, 0, 230), (119, 11, 32)],
    dtype=np.uint8,
)


def pad_to_multiple(x: torch.Tensor, multiple: int) -> torch.Tensor:
    """Replicate-pad ``(B, C, H, W)`` on the right and bottom to multiples of ``multiple``
    (``eval`` and ``infer`` both run the model on inputs padded this way)."""
    h, w = x.shape[-2:]
    ph, pw = (-h) % multiple, (-w) % multiple
    return F.pad(x, (0, pw, 0, ph), mode="replicate") if ph or pw else x


def _np(x) -> np.ndarray:
    return x.detach().float().cpu().numpy() if torch.is_tensor(x) else np.asarray(x)


#: the colour of pixels whose value is NaN or infinite, in every colour map (decision: a model
#: with broken weights predicts NaN; the picture shows where, in a colour none of the maps
#: used here (magma, inferno, the flow wheel) contains, instead of crashing on ``int(nan)``)
NONFINITE_RGB = (0, 200, 255)


def finite_max(a, default: float = 0.0) -> float:
    """The largest finite value of ``a`` (``default`` when there is none)."""
    a = np.asarray(a, np.float64)
    a = a[np.isfinite(a)]
    return float(a.max()) if a.size else default


def _cmap(values: np.ndarray, name: str) -> np.ndarray:
    import matplotlib

    matplotlib.use("Agg")
    values = np.asarray(values, np.float64)
    bad = ~np.isfinite(values)
    out = (matplotlib.colormaps[name](np.clip(np.where(bad, 0.0, values), 0.0, 1.0))[..., :3] * 255).astype(np.uint8)
    out[bad] = NONFINITE_RGB
    return out


def image_to_uint8(img) -> np.ndarray:
    """``(3,H,W)`` float RGB in [0, 1] -> ``(H,W,3)`` uint8."""
    a = _np(img)
    return (np.clip(a.transpose(1, 2, 0), 0, 1) * 255 + 0.5).astype(np.uint8)


def disparity_to_color(disp, *, max_disp: float | None = None, valid=None, cmap: str = "magma",
                       colorbar: bool = False, label: str = "disparity px") -> np.ndarray:
    """``(1,H,W)`` or ``(H,W)`` disparity -> colour map on ``[0, max_disp]`` (default: the map's
    maximum), black where ``valid`` is False; ``colorbar`` adds the bar with that range."""
    d = _np(disp).reshape(_np(disp).shape[-2:])
    vmax = max_disp if max_disp is not None else max(finite_max(d), 1e-6)
    out = _cmap(d / vmax, cmap)
    if valid is not None:
        out[~_np(valid).reshape(d.shape).astype(bool)] = 0
    if colorbar:
        out = add_colorbar(out, 0.0, vmax, cmap=cmap, label=label)
    return out


# ----------------------------------------------------------------------------- annotation panels
_FONT = cv2.FONT_HERSHEY_SIMPLEX


def _text(img: np.ndarray, text: str, org: tuple[int, int], scale: float = 0.35) -> None:
    cv2.putText(img, text, org, _FONT, scale, (0, 0, 0), 1, cv2.LINE_AA)


def _text_width(text: str, scale: float = 0.35) -> int:
    return cv2.getTextSize(text, _FONT, scale, 1)[0][0]


def _fmt(v: float, digits: int = 3) -> str:
    return f"{v:.{digits}g}" if abs(v) < 1000 or digits > 4 else f"{v:.0f}"


def attach_panel(rgb: np.ndarray, panel: np.ndarray) -> np.ndarray:
    """``rgb`` with ``panel`` on its right (both padded with white to the taller height)."""
    h = max(rgb.shape[0], panel.shape[0])

    def pad(a: np.ndarray) -> np.ndarray:
        return np.pad(a, ((0, h - a.shape[0]), (0, 0), (0, 0)), constant_values=255) if a.shape[0] < h else a

    return np.concatenate([pad(rgb), np.full((h, 4, 3), 255, np.uint8), pad(panel)], axis=1)


def colorbar_panel(height: int, vmin: float, vmax: float, *, cmap: str, label: str) -> np.ndarray:
    """A vertical colour bar (top = ``vmax``), its two ends written next to it, ``label`` above."""
    lines: list[str] = []
    for word in label.split():
        if lines and len(lines[-1]) + 1 + len(word) <= 14:
            lines[-1] += " " + word
        else:
            lines.append(word)
    lines = lines or [""]
    top = 12 * len(lines) + 4
    h = max(int(height), 48, top + 18)  # a long label on a short picture: the panel grows, the bar keeps 16 px
    bar_h = max(h - top - 10, 16)
    span = abs(vmax - vmin)
    digits = 3 if not span > 0 or not math.isfinite(span) else max(3, int(math.ceil(math.log10(max(abs(vmax), abs(vmin), 1e-12) / span))) + 2)
    ticks = [_fmt(v, digits) for v in (vmax, (vmin + vmax) / 2, vmin)]
    w = max(16 + 4 + max(_text_width(t) for t in ticks), max(_text_width(t) for t in lines)) + 6
    panel = np.full((h, w, 3), 255, np.uint8)
    for i, line in enumerate(lines):
        _text(panel, line, (1, 10 + 12 * i))
    ramp = np.linspace(1.0, 0.0, bar_h)[:, None].repeat(16, axis=1)
    panel[top:top + bar_h, 1:17] = _cmap(ramp, cmap)
    for t, y in zip(ticks, (top + 8, top + bar_h // 2 + 4, top + bar_h)):
        _text(panel, t, (21, min(y, h - 2)))
    return panel


def add_colorbar(rgb: np.ndarray, vmin: float, vmax: float, *, cmap: str, label: str) -> np.ndarray:
    """``rgb`` with a colour bar of ``[vmin, vmax]`` on the right (see :func:`colorbar_panel`)."""
    return attach_panel(rgb, colorbar_panel(rgb.shape[0], vmin, vmax, cmap=cmap, label=label))


#: legend text size (OpenCV font scale): 0.42 is about 10 px tall, readable at 1:1
_LEGEND_SCALE = 0.42


def legend_panel(entries: list[tuple[str, tuple[int, int, int]]], height: int, *, title: str = "") -> np.ndarray:
    """One colour swatch (outlined, so white or black swatches show) and name per entry, one
    column, the title above; the panel grows taller than ``height`` if needed."""
    row = 16
    rows = ([title] if title else []) + [name for name, _ in entries]
    h = max(int(height), row * len(rows) + 6)
    w = max([_text_width(t, _LEGEND_SCALE) for t in rows] + [0]) + 24
    panel = np.full((h, w, 3), 255, np.uint8)
    y = 3
    if title:
        _text(panel, title, (2, y + 11), _LEGEND_SCALE)
        y += row
    for name, col in entries:
        panel[y:y + 12, 2:14] = 0
        panel[y + 1:y + 11, 3:13] = np.asarray(col, np.uint8)
        _text(panel, name, (18, y + 11), _LEGEND_SCALE)
        y += row
    return panel


def _blend_masks(image, masks: np.ndarray, colors: list[tuple[int, int, int]], alpha: float) -> np.ndarray:
    """torchvision's ``draw_segmentation_masks`` over the uint8 image; ``(H,W,3)`` uint8 out."""
    from torchvision.utils import draw_segmentation_masks

    img = torch.from_numpy(image_to_uint8(image)).permute(2, 0, 1).contiguous()
    if len(masks) == 0:
        return img.permute(1, 2, 0).numpy().copy()
    out = draw_segmentation_masks(img, torch.from_numpy(np.asarray(masks, bool)), alpha=alpha,
                                  colors=[tuple(int(c) for c in col) for col in colors])
    return out.permute(1, 2, 0).numpy().copy()


def class_name(names, k: int) -> str:
    return str(names[k]) if names is not None and 0 <= k < len(names) else f"class {k}"


def default_class_names(num_classes: int) -> tuple[str, ...] | None:
    """Cityscapes names for 19 classes, the synthetic scenes' for theirs, else None (``class k``)."""
    from twins_rt.data.cityscapes import CITYSCAPES_CLASSES
    from twins_rt.data.synthetic import SYNTHETIC_CLASSES

    for names in (CITYSCAPES_CLASSES, SYNTHETIC_CLASSES):
        if len(names) == num_classes:
            return tuple(names)
    return None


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


def flow_to_color(flow, *, max_flow: float | None = None, valid=None, legend: bool = False) -> np.ndarray:
    """``(2,H,W)`` flow -> Middlebury colour coding (hue = direction, saturation = magnitude).

    Without ``max_flow`` the largest magnitude of the picture is full saturation
    (torchvision's ``flow_to_image``); ``legend`` adds the colour wheel and that magnitude.
    """
    f = _np(flow)
    bad = ~np.isfinite(f).all(0)
    f = np.where(bad[None], 0.0, f)
    if max_flow is None:
        from torchvision.utils import flow_to_image

        out = flow_to_image(torch.from_numpy(np.ascontiguousarray(f, np.float32))).permute(1, 2, 0).numpy().copy()
        top = float(np.sqrt((f.astype(np.float64) ** 2).sum(0)).max()) if f.size else 0.0
        out[bad] = NONFINITE_RGB
        if valid is not None:
            out[~_np(valid).reshape(f.shape[1:]).astype(bool)] = 0
        return attach_panel(out, flow_legend(out.shape[0], top)) if legend else out
    out = _flow_wheel(f, max_flow)
    out[bad] = NONFINITE_RGB
    if valid is not None:
        out[~_np(valid).reshape(f.shape[1:]).astype(bool)] = 0
    return attach_panel(out, flow_legend(out.shape[0], max_flow)) if legend else out


def flow_legend(height: int, max_flow: float) -> np.ndarray:
    """The colour wheel (direction = hue, the rim = ``max_flow`` px) with its magnitude written below."""
    n = 41
    yy, xx = np.mgrid[-1:1:n * 1j, -1:1:n * 1j]
    wheel = _flow_wheel(np.stack([xx, yy]) * max(max_flow, 1e-6), max(max_flow, 1e-6))
    wheel[(xx**2 + yy**2) > 1] = 255
    lines = ["flow", f"rim {_fmt(max_flow)} px"]
    w = max(n, *(_text_width(t) for t in lines)) + 4
    h = max(int(height), n + 30)
    panel = np.full((h, w, 3), 255, np.uint8)
    panel[2:2 + n, 2:2 + n] = wheel
    for i, t in enumerate(lines):
        _text(panel, t, (1, n + 14 + 12 * i))
    return panel


def _flow_wheel(f: np.ndarray, max_flow: float) -> np.ndarray:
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
    return out


def palette(num_classes: int) -> np.ndarray:
    """Cityscapes colours for 19 classes, the synthetic tints for 8, a fixed random palette otherwise."""
    if num_classes == 19:
        return CITYSCAPES_PALETTE
    if num_classes == len(_TINTS):
        return (_TINTS * 255).astype(np.uint8)
    return np.random.default_rng(0).integers(0, 256, size=(num_classes, 3)).astype(np.uint8)


def segmentation_overlay(image, semantic, *, num_classes: int, alpha: float = 0.5, ignore_index: int = 255,
                         class_names=None, legend: bool | None = None) -> np.ndarray:
    """Blend class colours over the image (torchvision ``draw_segmentation_masks``); ignored pixels
    keep the image. ``legend`` (default: when ``class_names`` is given) lists the classes present."""
    sem = _np(semantic).astype(np.int64)
    pal = palette(num_classes)
    present = [int(k) for k in np.unique(sem) if 0 <= k < num_classes and k != ignore_index]
    out = _blend_masks(image, np.stack([sem == k for k in present]) if present else np.zeros((0, *sem.shape), bool),
                       [tuple(pal[k]) for k in present], alpha)
    if legend if legend is not None else class_names is not None:
        entries = [(class_name(class_names, k), tuple(pal[k])) for k in present]
        out = attach_panel(out, legend_panel(entries, out.shape[0], title="classes"))
    return out


def instance_overlay(image, masks, *, alpha: float = 0.5, labels=None, scores=None, score_threshold: float | None = None,
                     class_names=None, legend: bool | None = None) -> np.ndarray:
    """Blend one colour per instance mask over the image (torchvision ``draw_segmentation_masks``).

    With ``scores`` and ``score_threshold`` only instances scoring at least the threshold are
    drawn; ``legend`` (default: when ``labels`` are given) lists each drawn instance as
    ``class score``, highest score first.
    """
    m = _np(masks).astype(bool)
    n = len(m)
    lab = _np(labels).astype(np.int64) if labels is not None else np.full(n, -1)
    sc = _np(scores).astype(np.float64) if scores is not None else np.full(n, np.nan)
    keep = np.arange(n)
    if scores is not None and score_threshold is not None:
        keep = keep[sc >= score_threshold]
    if scores is not None:
        keep = keep[np.argsort(-sc[keep], kind="stable")]
    cols = np.random.default_rng(1).integers(40, 256, size=(max(n, 1), 3)).astype(np.uint8)
    # drawn lowest score first, so the best instance is on top where masks overlap
    order = keep[::-1]
    out = _blend_masks(image, m[order] if len(order) else np.zeros((0, *m.shape[1:]), bool),
                       [tuple(cols[i]) for i in order], alpha)
    if legend if legend is not None else labels is not None:
        entries = [(f"{class_name(class_names, int(lab[i]))}" + ("" if np.isnan(sc[i]) else f" {sc[i]:.2f}"),
                    tuple(cols[i])) for i in keep]
        title = f"score >= {score_threshold:g}" if score_threshold is not None and scores is not None else "instances"
        if not entries:
            entries = [("(none)", (255, 255, 255))]
        out = attach_panel(out, legend_panel(entries, out.shape[0], title=title))
    return out


def robust_range(a: np.ndarray, low: float = 2.0, high: float = 98.0) -> tuple[float, float]:
    """The ``low``-th and ``high``-th percentiles of the finite values; a constant map gets a
    tiny symmetric range around its value (so it shows as the middle colour, not as one end)."""
    a = np.asarray(a, np.float64)
    a = a[np.isfinite(a)]
    if a.size == 0:
        return 0.0, 1.0
    lo, hi = (float(v) for v in np.percentile(a, [low, high]))
    if not hi - lo > 1e-6 * max(abs(hi), abs(lo), 1e-12):
        eps = max(abs(lo) * 1e-3, 1e-9)
        lo, hi = lo - eps, hi + eps
    return lo, hi


def uncertainty_to_color(u, *, vmax: float | None = None, vmin: float | None = None, cmap: str = "inferno",
                         colorbar: bool = False) -> np.ndarray:
    """``(1,H,W)`` sigma -> colour map on its own robust range (2nd-98th percentile, see
    :func:`robust_range`) unless ``vmin`` / ``vmax`` are given; ``colorbar`` states the range."""
    a = _np(u).reshape(_np(u).shape[-2:])
    lo, hi = robust_range(a)
    lo = lo if vmin is None else float(vmin)
    hi = hi if vmax is None else float(vmax)
    out = _cmap((a - lo) / max(hi - lo, 1e-12), cmap)
    if colorbar:
        label = "sigma px (p2-p98)" if vmin is None and vmax is None else "sigma px"
        out = add_colorbar(out, lo, hi, cmap=cmap, label=label)
    return out


#: the tint of the pixels a pseudo-label mask leaves out (decision: a colour, not only darker, so
#: "not selected" reads at a glance on dark images too, and the legend can show its swatch)
UNSELECTED_RGB = (255, 0, 160)


def mask_to_image(mask, image=None, *, legend: bool = True, alpha: float | None = None) -> np.ndarray:
    """Pseudo-label mask: white where selected on black, or the image where selected and dimmed,
    tinted :data:`UNSELECTED_RGB`, where not. ``legend`` adds a panel: a swatch for each of
    "selected" / "not selected" with its share of the pixels, and the threshold ``alpha``."""
    m = _np(mask).reshape(_np(mask).shape[-2:]).astype(bool)
    if image is None:
        out = np.repeat((m * 255).astype(np.uint8)[..., None], 3, axis=2)
        sel, unsel = (255, 255, 255), (0, 0, 0)
    else:
        img = image_to_uint8(image).astype(np.float32)
        img[~m] = img[~m] * 0.35 + np.asarray(UNSELECTED_RGB, np.float32) * 0.4
        out = np.clip(img, 0, 255).astype(np.uint8)
        sel, unsel = (200, 200, 200), tuple(int(0.35 * 128 + 0.4 * c) for c in UNSELECTED_RGB)
    if not legend:
        return out
    share = 100.0 * float(m.mean()) if m.size else 0.0
    entries = [(f"selected {share:.0f}%", sel), (f"not selected {100 - share:.0f}%", unsel)]
    title = "pseudo labels" + (f" (alpha {alpha:g})" if alpha is not None else "")
    return attach_panel(out, legend_panel(entries, out.shape[0], title=title))


def error_to_color(err, *, valid=None, vmax: float = 8.0, cmap: str = "inferno") -> np.ndarray:
    """``(H,W)`` absolute error -> colour map on ``[0, vmax]`` (brighter = worse, saturated above
    ``vmax``), black where ``valid`` is False (no ground truth), non-finite errors in
    :data:`NONFINITE_RGB`."""
    e = _np(err).reshape(_np(err).shape[-2:])
    out = _cmap(e / max(float(vmax), 1e-12), cmap)
    if valid is not None:
        out[~_np(valid).reshape(e.shape).astype(bool)] = 0
    return out


def titled_row(panels: list[tuple[str, np.ndarray]], *, gap: int = 4) -> np.ndarray:
    """Pictures of one height side by side, each with its title written above it on white."""
    h = max(p.shape[0] for _, p in panels)
    scale = 0.5
    title_h = 20
    cols = []
    for title, pic in panels:
        pic = np.pad(pic, ((0, h - pic.shape[0]), (0, 0), (0, 0)), constant_values=255)
        head = np.full((title_h, pic.shape[1], 3), 255, np.uint8)
        _text(head, title, (3, title_h - 6), scale)
        cols.append(np.concatenate([head, pic], axis=0))
        cols.append(np.full((h + title_h, gap, 3), 255, np.uint8))
    return np.concatenate(cols[:-1], axis=1)


def encode_png(path: str | Path, rgb: np.ndarray) -> bytes:
    """An ``(H,W,3)`` uint8 RGB array as PNG bytes (``path`` names it in an error)."""
    from twins_rt.data.formats import encode_png as encode

    return encode(Path(path), np.ascontiguousarray(rgb[..., ::-1]))


def write_png(path: str | Path, rgb: np.ndarray) -> Path:
    """Write an ``(H,W,3)`` uint8 RGB array as PNG, whole (temporary name, fsync, rename;
    parent folders created)."""
    from twins_rt.data.formats import write_png_array

    return write_png_array(path, np.ascontiguousarray(rgb[..., ::-1]))
