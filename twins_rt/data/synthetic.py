"""Procedural stereo / flow scenes with exact geometry, semantic and instance labels.

Every scene is a stack of layers drawn back to front: a sky plane, building and vegetation
blobs above the horizon, a ground plane below it and objects (cars, persons, poles, signs)
standing on the ground. Each layer has an analytic texture (a class tint times a sum of
random sinusoids) and an analytic shape, both functions of continuous layer coordinates,
and a motion ``(u(y), v)`` from the target to the source image: ``u`` may vary with the
row (the ground plane), ``v`` is constant per layer (and 0 when ``u`` varies). The source
pixel ``(x, y)`` shows the layer point ``(x - u(y), y - v)``; because textures and shapes are
evaluated exactly at those sub-pixel positions, forward-warping the layers is exact and the
ground truth at a target pixel is the motion of the front-most layer covering it:
``flow = (u, v)``, ``disparity = -u`` (stereo layers move left: ``v = 0``, ``u = -d <= 0``).

Decisions: disparity grows with nearness (objects carry the ground's disparity at their
base row, and their size scales with it); ``valid`` is True everywhere (the ground truth is
defined at every target pixel, including those occluded in the source); ``subpixel=False``
rounds every row's motion to whole pixels. Sample ``i`` is drawn from
``numpy.random.default_rng([seed, i])``, so a sample does not depend on the others.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from twins_rt.data._io import check_task

SYNTHETIC_CLASSES: tuple[str, ...] = ("ground", "sky", "building", "vegetation", "car", "person", "pole", "sign")
SYNTHETIC_THING_CLASSES: tuple[int, ...] = (4, 5)
_TINTS = np.array(
    [(0.45, 0.40, 0.45), (0.55, 0.75, 0.95), (0.60, 0.55, 0.50), (0.25, 0.60, 0.20),
     (0.85, 0.20, 0.15), (0.90, 0.70, 0.45), (0.85, 0.55, 0.10), (0.95, 0.90, 0.10)],
    dtype=np.float64,
)


@dataclass
class _Layer:
    cls: int
    shape: str  # "plane" | "below" | "rect" | "ellipse"
    box: tuple[float, float, float, float]  # cx, cy, half width, half height (or y0 for "below")
    u: np.ndarray  # (H,) motion along x for every target row
    v: float
    tint: np.ndarray
    waves: np.ndarray  # (K, 4): fx, fy, phase, amplitude
    instance: int = 0

    def inside(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        cx, cy, hw, hh = self.box
        if self.shape == "plane":
            return np.ones(np.broadcast(x, y).shape, dtype=bool)
        if self.shape == "below":
            return np.broadcast_to(y >= cy, np.broadcast(x, y).shape)
        if self.shape == "rect":
            return (np.abs(x - cx) <= hw) & (np.abs(y - cy) <= hh)
        return ((x - cx) / hw) ** 2 + ((y - cy) / hh) ** 2 <= 1.0

    def texture(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        p = np.zeros(np.broadcast(x, y).shape)
        for fx, fy, ph, a in self.waves:
            p += a * np.sin(2 * np.pi * (fx * x + fy * y) + ph)
        p = 0.55 + 0.45 * np.tanh(p)
        return np.clip(self.tint.reshape(3, *(1,) * p.ndim) * (0.35 + 0.9 * p[None]), 0.0, 1.0)


class SyntheticScenes(torch.utils.data.Dataset):
    """Procedural stereo (``task="stereo"``) or flow (``task="flow"``) scenes; see the module docstring.

    Args:
        num_samples: length of the dataset.
        size: ``(H, W)`` of every image.
        task: ``"stereo"`` or ``"flow"``.
        seed: base seed; sample ``i`` only depends on ``(seed, i)``.
        max_disparity: disparity of the nearest ground row (px), stereo.
        max_flow: largest object translation per axis (px), flow.
        num_objects: inclusive range of the number of objects on the ground.
        subpixel: sub-pixel motions (exact); False rounds them to whole pixels.
        geometry_labels: False gives zero geometry with ``valid`` all False (unlabelled data).
        instances: include ``"instances"`` (cars and persons).
    """

    num_classes = len(SYNTHETIC_CLASSES)
    class_names = SYNTHETIC_CLASSES
    thing_classes = SYNTHETIC_THING_CLASSES

    def __init__(
        self,
        num_samples: int = 64,
        *,
        size: tuple[int, int] = (128, 256),
        task: str = "stereo",
        seed: int = 0,
        max_disparity: float = 24.0,
        max_flow: float = 8.0,
        num_objects: tuple[int, int] = (2, 6),
        subpixel: bool = True,
        geometry_labels: bool = True,
        instances: bool = True,
    ) -> None:
        if num_samples < 1:
            raise ValueError(f"num_samples: expected >= 1, got {num_samples}")
        if len(size) != 2 or min(size) < 8:
            raise ValueError(f"size: expected (H, W) with both >= 8, got {size}")
        if num_objects[0] < 0 or num_objects[1] < num_objects[0]:
            raise ValueError(f"num_objects: expected 0 <= low <= high, got {num_objects}")
        self.num_samples = num_samples
        self.size = (int(size[0]), int(size[1]))
        self.task = check_task(task)
        self.seed = seed
        self.max_disparity = float(max_disparity)
        self.max_flow = float(max_flow)
        self.num_objects = num_objects
        self.subpixel = subpixel
        self.geometry_labels = geometry_labels
        self.instances = instances

    def __len__(self) -> int:
        return self.num_samples

    # -- scene layout ---------------------------------------------------------------------------
    def _waves(self, rng: np.random.Generator, scale: float) -> np.ndarray:
        k = 4
        freq = rng.uniform(0.02, 0.25, size=k) / scale
        ang = rng.uniform(0, np.pi, size=k)
        return np.stack([freq * np.cos(ang), freq * np.sin(ang), rng.uniform(0, 2 * np.pi, k), rng.uniform(0.5, 1.5, k)], 1)

    def _motion(self, rng: np.random.Generator, h: int, disparity: np.ndarray | float, *, rigid: bool) -> tuple[np.ndarray, float]:
        """Per-row u and constant v for a layer: stereo ``(-d(y), 0)``, flow a random translation."""
        if self.task == "stereo":
            u = -np.broadcast_to(np.asarray(disparity, dtype=np.float64), (h,)).copy()
            v = 0.0
        elif rigid:
            u = np.full(h, rng.uniform(-self.max_flow, self.max_flow))
            v = float(rng.uniform(-self.max_flow, self.max_flow) / 2)
        else:
            u = np.asarray(disparity, dtype=np.float64) * rng.choice([-0.5, 0.5]) * self.max_flow / max(self.max_disparity, 1e-6)
            u = np.broadcast_to(u, (h,)).copy()
            v = 0.0
        if not self.subpixel:
            u, v = np.round(u), float(np.round(v))
        return u, v

    def _layers(self, index: int) -> list[_Layer]:
        rng = np.random.default_rng([self.seed, index])
        h, w = self.size
        s = h / 128.0
        hz = rng.uniform(0.35, 0.55) * h
        rows = np.arange(h, dtype=np.float64)
        d_far = 0.05 * self.max_disparity
        ground_d = d_far + (self.max_disparity - d_far) * np.clip((rows - hz) / (h - 1 - hz), 0, 1)
        tint = lambda c: np.clip(_TINTS[c] * rng.uniform(0.8, 1.2, 3), 0, 1)  # noqa: E731
        layers = [_Layer(1, "plane", (0, 0, 0, 0), *self._motion(rng, h, 0.0, rigid=True), tint(1), self._waves(rng, 4 * s))]
        for _ in range(int(rng.integers(2, 5))):
            cls = int(rng.choice([2, 3]))
            hw, hh = rng.uniform(0.06, 0.2) * w, rng.uniform(0.15, 0.35) * h
            shape = "rect" if cls == 2 else "ellipse"
            d = rng.uniform(d_far, 2 * d_far)
            layers.append(_Layer(cls, shape, (rng.uniform(0, w), hz - hh * 0.6, hw, hh), *self._motion(rng, h, d, rigid=True), tint(cls), self._waves(rng, s)))
        layers.append(_Layer(0, "below", (0, hz, 0, 0), *self._motion(rng, h, ground_d, rigid=False), tint(0), self._waves(rng, s)))
        objects = []
        instance = 0
        for _ in range(int(rng.integers(self.num_objects[0], self.num_objects[1] + 1))):
            cls = int(rng.choice([4, 4, 5, 6, 7]))
            base = rng.uniform(hz + 0.1 * (h - hz), h + 0.1 * h)
            d = float(d_far + (self.max_disparity - d_far) * np.clip((base - hz) / (h - 1 - hz), 0, 1.2))
            size = 0.25 + 2.0 * (base - hz) / (h - hz)  # perspective: nearer objects are larger
            hw, hh, shape = {4: (0.09, 0.06, "rect"), 5: (0.02, 0.09, "ellipse"), 6: (0.008, 0.2, "rect"), 7: (0.03, 0.03, "ellipse")}[cls]
            hw, hh = hw * w * size, hh * h * size
            cy = base - hh - (0.22 * h * size if cls == 7 else 0.0)
            inst = 0
            if cls in SYNTHETIC_THING_CLASSES:
                instance += 1
                inst = instance
            objects.append((d, _Layer(cls, shape, (rng.uniform(0, w), cy, hw, hh), *self._motion(rng, h, d, rigid=True), tint(cls), self._waves(rng, 0.5 * s), inst)))
        objects.sort(key=lambda t: t[0])  # back to front
        return layers + [layer for _, layer in objects]

    # -- rendering ------------------------------------------------------------------------------
    def __getitem__(self, index: int) -> dict:
        if not 0 <= index < self.num_samples:
            raise IndexError(f"index: expected 0 <= index < {self.num_samples}, got {index}")
        h, w = self.size
        layers = self._layers(index)
        ys, xs = np.meshgrid(np.arange(h, dtype=np.float64), np.arange(w, dtype=np.float64), indexing="ij")
        target, source = np.zeros((3, h, w)), np.zeros((3, h, w))
        flow = np.zeros((2, h, w))
        semantic = np.zeros((h, w), dtype=np.int64)
        inst = np.zeros((h, w), dtype=np.int64)
        inst_cls = {}
        for layer in layers:
            m = layer.inside(xs, ys)
            target[:, m] = layer.texture(xs[m], ys[m])  # only where the layer is: same values, less work
            flow[0][m] = np.broadcast_to(layer.u[:, None], (h, w))[m]
            flow[1][m] = layer.v
            semantic[m] = layer.cls
            inst[m] = layer.instance
            if layer.instance:
                inst_cls[layer.instance] = layer.cls
            lx, ly = xs - layer.u[:, None], ys - layer.v  # source pixel -> layer point
            ms = layer.inside(lx, ly)
            source[:, ms] = layer.texture(lx[ms], ly[ms])
        sample: dict = {
            "target": torch.from_numpy(target.astype(np.float32)),
            "source": torch.from_numpy(source.astype(np.float32)),
            "semantic": torch.from_numpy(semantic),
            "meta": {"dataset": "synthetic", "name": f"{self.seed}-{index:06d}"},
        }
        valid = np.full((1, h, w), self.geometry_labels)
        if not self.geometry_labels:
            flow[:] = 0.0
        if self.task == "stereo":
            sample["disparity"] = torch.from_numpy((-flow[:1]).astype(np.float32) + 0.0)
        else:
            sample["flow"] = torch.from_numpy(flow.astype(np.float32))
        sample["valid"] = torch.from_numpy(valid)
        if self.instances:
            ids = [k for k in sorted(inst_cls) if (inst == k).any()]
            masks = np.stack([inst == k for k in ids]) if ids else np.zeros((0, h, w), dtype=bool)
            sample["instances"] = {"masks": torch.from_numpy(masks), "labels": torch.tensor([inst_cls[k] for k in ids], dtype=torch.int64)}
        return sample
