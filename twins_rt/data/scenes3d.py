"""FlyingThings-style 3D scenes with exact stereo and flow ground truth (:class:`FlyingShapes`).

A scene is a set of analytic surfaces in front of a pinhole camera pair: a far background
plane, sometimes a ground plane, and 5-40 objects (slanted rectangular / elliptic plane
patches, boxes, ellipsoids, thin rods and strips). Each view is ray-cast analytically at
the pixel centres (a z-buffer over surfaces, each only inside its projected bounding
circle), so both views show the same surface points and the ground truth is exact:
``disparity = fx * B / Z`` at every target pixel, flow = the projection of the moved
surface point minus the pixel. Rendering the second view from the same scene (not
forward-warping the first) is what makes occlusions and disocclusions right.

Decisions:
- Camera: baseline ``B = 1``; objects are placed by their image position and disparity
  (``Z = fx / d``) and their image size, so the disparity distribution and the frame
  coverage are set directly in pixels. ``fx = fy * stretch`` with ``stretch = 2**U(-0.2,
  0.2)`` and ``fy = W * U(0.7, 1.3)``: RAFT-Stereo's scale / stretch augmentation
  (``2**U(-0.2, 0.4)`` scale, ``2**U(-0.2, 0.2)`` stretch) applied in the camera, where it
  is exact, instead of by resampling rendered images.
- Disparity: ``max_disparity`` (default 192 px) is for 640 px width and scales with the
  width. The background is at ``U(0.1, 0.02 * dmax)`` px; objects draw their centre
  disparity half uniformly on ``[0.5, dmax]`` and half log-uniformly on ``[1, dmax]``
  (real pairs have most pixels at small disparity); the first object of every scene is
  drawn in ``[0.9, 1.05] * dmax`` so every sample reaches the range's top.
- ``valid``: the target pixel's surface point is the first hit of the source camera's ray
  through its projection, inside the source image (checked by casting that ray: exact,
  not a depth-map lookup). Occluded and out-of-frame pixels are ``False``; the disparity /
  flow there is still the geometric value. ``valid_occluded=True`` marks every pixel valid.
- Textures: natural photographs shipped by scikit-image (never ``stereo_motorcycle``: the
  evaluation pair) and matplotlib (``get_sample_data``), random crop / scale / rotation /
  colour jitter, blended with fractal value noise; a texture is a function of the surface
  coordinates, so a surface point has the same colour in both views.
- Shading is Lambertian (``ambient + diffuse * |n . l|``, no speculars): view-independent,
  so it does not break the correspondence. Photometric effects on top, per view: per-channel
  gain, gamma, Gaussian blur, Gaussian sensor noise (``photometric=False`` turns them off;
  the views then agree exactly at corresponding points).
- Labels: class of the surface hit (``FLYING_SHAPES_CLASSES``); every box, ellipsoid and
  thin structure is an instance (``thing_classes``).
- Sample ``i`` is drawn from ``numpy.random.default_rng([seed, i])``: deterministic per
  ``(seed, index)``, independent of other samples and of worker order.
"""

from __future__ import annotations

import functools
import importlib.util
import logging
import math
from dataclasses import dataclass, field

import numpy as np
import torch

from twins_rt.data._io import check_task

log = logging.getLogger(__name__)

FLYING_SHAPES_CLASSES: tuple[str, ...] = ("background", "ground", "plane", "box", "ellipsoid", "thin")
FLYING_SHAPES_THING_CLASSES: tuple[int, ...] = (3, 4, 5)
#: scikit-image data images that ship inside the wheel (no download); stereo_motorcycle is the test pair
_SKIMAGE_PHOTOS = ("astronaut", "chelsea", "coffee", "rocket", "hubble_deep_field", "immunohistochemistry", "retina",
                   "brick", "camera", "grass", "gravel", "moon", "coins", "clock", "cell", "page", "text")
_MPL_PHOTOS = ("grace_hopper.jpg", "Minduka_Present_Blue_Pack.png")
_EPS = 1e-9


@functools.lru_cache(maxsize=1)
def photo_bank() -> tuple[np.ndarray, ...]:
    """The natural photographs as float32 RGB ``(h, w, 3)`` in [0, 1], longest side at most 512 (loaded once)."""
    import cv2

    images: list[np.ndarray] = []
    if importlib.util.find_spec("skimage") is not None:
        import skimage.data as skd

        for name in _SKIMAGE_PHOTOS:
            try:
                images.append(np.asarray(getattr(skd, name)()))
            except (ImportError, OSError, ValueError, AttributeError) as exc:  # a build without this image
                log.debug("FlyingShapes: scikit-image image %s not available (%s); skipped", name, exc)
    if importlib.util.find_spec("matplotlib") is not None:
        import matplotlib.cbook as cbook

        for name in _MPL_PHOTOS:
            try:
                path = str(cbook.get_sample_data(name, asfileobj=False))
            except (OSError, ValueError) as exc:
                log.debug("FlyingShapes: matplotlib sample %s not available (%s); skipped", name, exc)
                continue
            img = cv2.imread(path, cv2.IMREAD_COLOR)
            if img is not None:
                images.append(cv2.cvtColor(img, cv2.COLOR_BGR2RGB))
    out = []
    for img in images:
        img = img.astype(np.float32) / (255.0 if img.dtype == np.uint8 else max(float(img.max()), 1.0))
        if img.ndim == 2:
            img = np.repeat(img[..., None], 3, axis=2)
        img = np.ascontiguousarray(img[..., :3])
        s = 512.0 / max(img.shape[:2])
        if s < 1:
            img = cv2.resize(img, (round(img.shape[1] * s), round(img.shape[0] * s)), interpolation=cv2.INTER_AREA)
        out.append(img)
    if not out:
        raise RuntimeError("FlyingShapes: no photographs found in scikit-image or matplotlib; install scikit-image")
    return tuple(out)


def _value_noise(rng: np.random.Generator, size: int, octaves: int = 4) -> np.ndarray:
    """Fractal value noise ``(size, size, 3)`` in [0, 1]: bicubic upsampled random grids, amplitude 1/2 per octave."""
    import cv2

    acc = np.zeros((size, size, 3), np.float32)
    amp, total = 1.0, 0.0
    cells = int(rng.integers(2, 6))
    for _ in range(octaves):
        grid = rng.random((cells + 1, cells + 1, 3)).astype(np.float32)
        acc += amp * cv2.resize(grid, (size, size), interpolation=cv2.INTER_CUBIC)
        total += amp
        amp *= 0.5
        cells *= 2
    return np.clip(acc / total, 0.0, 1.0)


def _rotation(rng: np.random.Generator, max_angle: float = math.pi) -> np.ndarray:
    """A random rotation matrix (axis uniform on the sphere, angle uniform in [-max_angle, max_angle])."""
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    a = rng.uniform(-max_angle, max_angle)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + math.sin(a) * k + (1 - math.cos(a)) * (k @ k)


@dataclass
class Camera:
    """Pinhole camera at ``(x0, 0, 0)`` looking along +Z: pixel ``(x, y)`` sees direction ``((x-cx)/fx, (y-cy)/fy, 1)``."""

    fx: float
    fy: float
    cx: float
    cy: float
    x0: float = 0.0

    def project(self, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        z = pts[..., 2]
        return self.fx * (pts[..., 0] - self.x0) / z + self.cx, self.fy * pts[..., 1] / z + self.cy


@dataclass
class Surface:
    """One analytic primitive: ``kind`` ``"patch"`` (plane piece; ``shape`` rect / ellipse / infinite) or ``"ellipsoid"``.

    ``axes`` rows are the local frame (patch: in-plane a1, a2, normal); ``size`` the half
    extents (patch: 2, ellipsoid: 3 radii); ``uv0`` offsets the surface coordinates so the
    faces of one box get different parts of its texture; ``obj`` indexes the scene's objects.
    ``closed``: a face of a closed box, whose normal points out; a camera behind it (the face
    turned away) can only see it through the box's front faces, so :func:`cast` skips it
    (an exact saving: a back face is never a first hit).
    """

    kind: str
    obj: int
    center: np.ndarray
    axes: np.ndarray
    size: np.ndarray
    shape: str = "rect"
    uv0: tuple[float, float] = (0.0, 0.0)
    closed: bool = False

    def radius(self) -> float:
        return math.inf if self.shape == "infinite" else float(np.linalg.norm(self.size))

    def moved(self, rot: np.ndarray, pivot: np.ndarray, shift: np.ndarray) -> "Surface":
        """The surface after ``X -> rot @ (X - pivot) + pivot + shift``."""
        return Surface(self.kind, self.obj, rot @ (self.center - pivot) + pivot + shift, self.axes @ rot.T, self.size,
                       self.shape, self.uv0, self.closed)

    def faces_away(self, origin: np.ndarray) -> bool:
        """A closed-box face whose outward normal points away from ``origin`` (not visible from there)."""
        return self.closed and float(self.axes[2] @ (origin - self.center)) <= 0.0

    def intersect(self, origin: np.ndarray, dx: np.ndarray, dy: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Hits of the rays ``origin + t * (dx, dy, 1)`` (so t = Z): ``t`` (inf = miss) and surface coordinates u, v."""
        rel0 = self.axes @ (origin - self.center)  # ray origin in the local frame
        dl = [dx * ax[0] + dy * ax[1] + ax[2] for ax in self.axes]  # ray direction in the local frame
        if self.kind == "patch":
            with np.errstate(divide="ignore", invalid="ignore"):
                t = -rel0[2] / dl[2]
            u, v = rel0[0] + t * dl[0], rel0[1] + t * dl[1]
            hit = np.isfinite(t) & (t > _EPS)
            if self.shape == "rect":
                hit &= (np.abs(u) <= self.size[0]) & (np.abs(v) <= self.size[1])
            elif self.shape == "ellipse":
                hit &= (u / self.size[0]) ** 2 + (v / self.size[1]) ** 2 <= 1.0
        else:
            o = rel0 / self.size
            d = [dl[k] / self.size[k] for k in range(3)]
            a = d[0] * d[0] + d[1] * d[1] + d[2] * d[2]
            b = 2.0 * (d[0] * o[0] + d[1] * o[1] + d[2] * o[2])
            c = float(o @ o) - 1.0
            disc = b * b - 4.0 * a * c
            with np.errstate(invalid="ignore"):
                t = (-b - np.sqrt(disc)) / (2.0 * a)
            hit = (disc >= 0) & (t > _EPS)
            tt = np.where(hit, t, 0.0)
            p = [o[k] + tt * d[k] for k in range(3)]  # the hit on the unit sphere (local)
            r = float(np.mean(self.size))
            u = np.arctan2(p[1], p[0]) * r
            v = np.clip(p[2], -1.0, 1.0) * r
        return np.where(hit, t, np.inf), u + self.uv0[0], v + self.uv0[1]

    def normals(self, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        """World normals ``(N, 3)`` at surface coordinates (u, v) of this surface (for shading)."""
        if self.kind == "patch":
            return np.broadcast_to(self.axes[2], (u.shape[0], 3))
        r = float(np.mean(self.size))
        z = np.clip((v - self.uv0[1]) / r, -1.0, 1.0)
        ang = (u - self.uv0[0]) / r
        rho = np.sqrt(1.0 - z * z)
        p = np.stack([rho * np.cos(ang), rho * np.sin(ang), z], axis=1)
        n = (p / self.size) @ self.axes
        return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), _EPS)


@dataclass
class SceneObject:
    """Class, instance id, texture and motion (flow) of one object; its surfaces are in :class:`Scene`.

    The texture at surface point (u, v): photograph ``photo`` at ``photo_affine @ (u, v, 1)``
    (mirror-tiled), colour-jittered (saturation, contrast about the photo's mean, brightness,
    per-channel gain), blended by ``mix`` with noise texture ``noise`` at ``noise_affine @ (u, v, 1)``
    tinted ``noise_tint``.
    """

    cls: int
    instance: int
    photo: int
    photo_affine: np.ndarray
    jitter: np.ndarray  # saturation, contrast, brightness, gain r, g, b
    noise: int
    noise_affine: np.ndarray
    noise_tint: np.ndarray
    mix: float
    rot: np.ndarray = field(default_factory=lambda: np.eye(3))  # motion to the next frame (flow)
    pivot: np.ndarray = field(default_factory=lambda: np.zeros(3))
    shift: np.ndarray = field(default_factory=lambda: np.zeros(3))


@dataclass
class Scene:
    surfaces: list[Surface]
    objects: list[SceneObject]
    light: np.ndarray
    ambient: float

    def moved(self) -> "Scene":
        """The scene at the next frame: every surface moved by its object's rigid motion."""
        surfs = [s.moved(self.objects[s.obj].rot, self.objects[s.obj].pivot, self.objects[s.obj].shift)
                 for s in self.surfaces]
        return Scene(surfs, self.objects, self.light, self.ambient)

    def move_points(self, pts: np.ndarray, obj: np.ndarray) -> np.ndarray:
        """Points ``(N, 3)`` on objects ``obj`` ``(N,)`` after their objects' motions."""
        out = np.empty_like(pts)
        for k in np.unique(obj):
            o, m = self.objects[k], obj == k
            out[m] = (pts[m] - o.pivot) @ o.rot.T + o.pivot + o.shift
        return out


@dataclass
class Hits:
    """First hits of a set of rays: depth ``t`` (= Z), surface coordinates, surface index (-1 = none)."""

    t: np.ndarray
    u: np.ndarray
    v: np.ndarray
    surf: np.ndarray

    def objects(self, scene: Scene) -> np.ndarray:
        """Object index per ray (-1 = none)."""
        lut = np.array([s.obj for s in scene.surfaces] + [-1], np.int64)
        return lut[self.surf]


def cast(scene: Scene, cam: Camera, xs: np.ndarray, ys: np.ndarray, *, grid: tuple[int, int] | None = None) -> Hits:
    """Z-buffered first hits of the rays through pixel positions ``xs``, ``ys`` (flat float arrays).

    Each surface is only tested on the rays inside its projected bounding circle's box: for
    a ``grid = (H, W)`` (xs, ys the row-major pixel centres) as index ranges, else through
    the rays sorted by y (a row range) and a test on x.
    """
    n = xs.shape[0]
    origin = np.array([cam.x0, 0.0, 0.0])
    if grid is not None:
        return _cast_grid(scene, cam, grid)
    dx, dy = (xs - cam.cx) / cam.fx, (ys - cam.cy) / cam.fy
    best = Hits(np.full(n, np.inf), np.zeros(n), np.zeros(n), np.full(n, -1, np.int64))
    order = np.argsort(ys, kind="stable")
    ys_sorted = ys[order]
    for si, s in enumerate(scene.surfaces):
        if s.faces_away(origin):
            continue
        box = _screen_box(s, cam)
        if box is None:
            idx = np.arange(n)
        else:
            x0, x1, y0, y1 = box
            sub = order[np.searchsorted(ys_sorted, y0, side="left"):np.searchsorted(ys_sorted, y1, side="right")]
            idx = sub[(xs[sub] >= x0) & (xs[sub] <= x1)]
            if idx.size == 0:
                continue
        t, u, v = s.intersect(origin, dx[idx], dy[idx])
        closer = t < best.t[idx]
        j = idx[closer]
        best.t[j], best.u[j], best.v[j], best.surf[j] = t[closer], u[closer], v[closer], si
    return best


def _screen_box(s: Surface, cam: Camera) -> tuple[float, float, float, float] | None:
    """Image box ``(x0, x1, y0, y1)`` holding surface ``s``'s projection (None: unbounded or reaching behind the camera)."""
    r = s.radius()
    z = s.center[2]
    if not (math.isfinite(r) and z - r > 1e-6):
        return None
    px, py = cam.project(s.center)
    # |d(X / Z)| <= r (Z + |X|) / (Z (Z - r)) for a point within r of the centre (X, Y, Z); + 1 px
    rx = cam.fx * r * (z + abs(s.center[0] - cam.x0)) / (z * (z - r)) + 1.0
    ry = cam.fy * r * (z + abs(s.center[1])) / (z * (z - r)) + 1.0
    return float(px - rx), float(px + rx), float(py - ry), float(py + ry)


def _cast_grid(scene: Scene, cam: Camera, grid: tuple[int, int]) -> Hits:
    """:func:`cast` on every pixel centre of an ``(H, W)`` image: each surface on a window (views, broadcast rays)."""
    h, w = grid
    origin = np.array([cam.x0, 0.0, 0.0])
    cols = (np.arange(w, dtype=np.float64) - cam.cx) / cam.fx
    rows = (np.arange(h, dtype=np.float64) - cam.cy) / cam.fy
    bt, bu, bv = np.full((h, w), np.inf), np.zeros((h, w)), np.zeros((h, w))
    bs = np.full((h, w), -1, np.int64)
    for si, s in enumerate(scene.surfaces):
        if s.faces_away(origin):
            continue
        box = _screen_box(s, cam)
        if box is None:
            c0, c1, r0, r1 = 0, w, 0, h
        else:
            c0, c1 = max(int(math.floor(box[0])), 0), min(int(math.ceil(box[1])) + 1, w)
            r0, r1 = max(int(math.floor(box[2])), 0), min(int(math.ceil(box[3])) + 1, h)
            if c0 >= c1 or r0 >= r1:
                continue
        t, u, v = s.intersect(origin, cols[None, c0:c1], rows[r0:r1, None])
        win = bt[r0:r1, c0:c1]
        closer = t < win
        if not closer.any():
            continue
        win[closer] = t[closer]
        bu[r0:r1, c0:c1][closer] = np.broadcast_to(u, closer.shape)[closer]
        bv[r0:r1, c0:c1][closer] = np.broadcast_to(v, closer.shape)[closer]
        bs[r0:r1, c0:c1][closer] = si
    return Hits(bt.ravel(), bu.ravel(), bv.ravel(), bs.ravel())


@functools.lru_cache(maxsize=1)
def noise_bank() -> tuple[np.ndarray, ...]:
    """Eight fractal value-noise textures ``(256, 256, 3)`` (fixed seed: the same in every process)."""
    rng = np.random.default_rng(20261219)
    return tuple(_value_noise(rng, 256, octaves=3 + k % 3) for k in range(8))


def _tiled(img: np.ndarray, affine: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """``img`` at ``affine @ (u, v, 1)``, mirror-tiled, bilinear."""
    h, w = img.shape[:2]
    px = affine[0, 0] * u + affine[0, 1] * v + affine[0, 2]
    py = affine[1, 0] * u + affine[1, 1] * v + affine[1, 2]
    px, py = np.mod(px, 2.0 * (w - 1)), np.mod(py, 2.0 * (h - 1))
    px = np.where(px > w - 1, 2.0 * (w - 1) - px, px)
    py = np.where(py > h - 1, 2.0 * (h - 1) - py, py)
    return _bilinear(img, px, py)


def shade(scene: Scene, hits: Hits) -> np.ndarray:
    """Linear RGB ``(N, 3)`` of the hits: texture at (u, v) times Lambertian shading (0 where nothing is hit)."""
    photos, noises = photo_bank(), noise_bank()
    out = np.zeros((hits.t.shape[0], 3), np.float32)
    order = np.argsort(hits.surf, kind="stable")
    bounds = np.searchsorted(hits.surf[order], np.arange(len(scene.surfaces) + 1))
    for si, s in enumerate(scene.surfaces):
        m = order[bounds[si]:bounds[si + 1]]
        if m.size == 0:
            continue
        o = scene.objects[s.obj]
        u, v = hits.u[m], hits.v[m]
        col = _tiled(photos[o.photo], o.photo_affine, u, v)
        sat, con, bri = o.jitter[:3]
        grey = col.mean(axis=1, keepdims=True)
        col = grey + sat * (col - grey)
        mean = np.float32(_photo_means()[o.photo])
        col = ((col - mean) * con + mean + bri) * o.jitter[3:].astype(np.float32)
        if o.mix > 0:
            col = (1 - o.mix) * col + o.mix * _tiled(noises[o.noise], o.noise_affine, u, v) * o.noise_tint.astype(np.float32)
        lam = scene.ambient + (1.0 - scene.ambient) * np.abs(s.normals(u, v) @ scene.light)
        out[m] = np.clip(col, 0.0, 1.0) * lam[:, None].astype(np.float32)
    return out


@functools.lru_cache(maxsize=1)
def _photo_means() -> tuple[float, ...]:
    return tuple(float(p.mean()) for p in photo_bank())


def _bilinear(img: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """``img`` (h, w, C) at float positions inside it, bilinear in float (cv2.remap quantises to 1/32 px,
    which would make two views' samples of one surface point differ)."""
    h, w, c = img.shape
    flat = img.reshape(-1, c)
    x0 = np.clip(x.astype(np.int64), 0, w - 2)  # x >= 0: truncation is floor
    y0 = np.clip(y.astype(np.int64), 0, h - 2)
    fx = (x - x0).astype(np.float32)[:, None]
    fy = (y - y0).astype(np.float32)[:, None]
    i = y0 * w + x0
    top = np.take(flat, i, axis=0)
    top += (np.take(flat, i + 1, axis=0) - top) * fx
    bottom = np.take(flat, i + w, axis=0)
    bottom += (np.take(flat, i + w + 1, axis=0) - bottom) * fx
    top += (bottom - top) * fy
    return top


@dataclass
class Photometric:
    """Per-view camera response: per-channel gain, gamma, Gaussian blur sigma (px), noise sigma."""

    gain: np.ndarray
    gamma: float
    blur: float
    noise: float

    def apply(self, img: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        import cv2

        out = np.clip(img * self.gain.astype(np.float32), 0.0, 1.0) ** np.float32(self.gamma)
        if self.blur > 0.05:
            out = cv2.GaussianBlur(out, (0, 0), sigmaX=self.blur)
        if self.noise > 0:
            out = out + rng.normal(0.0, self.noise, out.shape).astype(np.float32)
        return np.clip(out, 0.0, 1.0)


class FlyingShapes(torch.utils.data.Dataset):
    """FlyingThings-style stereo (``task="stereo"``) or flow (``task="flow"``) scenes; see the module docstring.

    Args:
        num_samples: length of the dataset (procedural: any number).
        size: ``(H, W)`` of every image.
        task: ``"stereo"`` or ``"flow"``.
        seed: base seed; sample ``i`` only depends on ``(seed, i)``.
        max_disparity: top of the disparity range at 640 px width (px); scales with the width.
        max_flow: largest object image motion per axis at 640 px width (px), flow; scales with the width.
        num_objects: inclusive range of the number of objects.
        photometric: per-view gain / gamma / blur / noise (False: the views agree exactly).
        valid_occluded: True marks occluded and out-of-frame pixels valid too.
        geometry_labels: False gives zero geometry with ``valid`` all False (unlabelled data).
        instances: include ``"instances"`` (boxes, ellipsoids, thin structures).
    """

    num_classes = len(FLYING_SHAPES_CLASSES)
    class_names = FLYING_SHAPES_CLASSES
    thing_classes = FLYING_SHAPES_THING_CLASSES
    dataset = "flyingshapes"

    def __init__(
        self,
        num_samples: int = 100_000,
        *,
        size: tuple[int, int] = (256, 512),
        task: str = "stereo",
        seed: int = 0,
        max_disparity: float = 192.0,
        max_flow: float = 48.0,
        num_objects: tuple[int, int] = (5, 40),
        photometric: bool = True,
        valid_occluded: bool = False,
        geometry_labels: bool = True,
        instances: bool = True,
    ) -> None:
        if num_samples < 1:
            raise ValueError(f"FlyingShapes: num_samples: expected >= 1, got {num_samples}")
        if len(size) != 2 or min(size) < 8:
            raise ValueError(f"FlyingShapes: size: expected (H, W) with both >= 8, got {size}")
        if len(num_objects) != 2 or num_objects[0] < 1 or num_objects[1] < num_objects[0]:
            raise ValueError(f"FlyingShapes: num_objects: expected (low, high) with 1 <= low <= high, got {num_objects}")
        if not (math.isfinite(max_disparity) and max_disparity > 1.0):
            raise ValueError(f"FlyingShapes: max_disparity: expected a finite value > 1 px, got {max_disparity}")
        if not (math.isfinite(max_flow) and max_flow >= 0.0):
            raise ValueError(f"FlyingShapes: max_flow: expected a finite value >= 0 px, got {max_flow}")
        self.num_samples = int(num_samples)
        self.size = (int(size[0]), int(size[1]))
        self.task = check_task(task)
        self.seed = seed
        self.max_disparity = float(max_disparity)
        self.max_flow = float(max_flow)
        self.num_objects = (int(num_objects[0]), int(num_objects[1]))
        self.photometric = photometric
        self.valid_occluded = valid_occluded
        self.geometry_labels = geometry_labels
        self.instances = instances

    def __len__(self) -> int:
        return self.num_samples

    @property
    def dmax(self) -> float:
        """Top of the disparity range at this width (px)."""
        return self.max_disparity * self.size[1] / 640.0

    # -- scene ----------------------------------------------------------------------------------
    @staticmethod
    def _look(rng: np.random.Generator, cls: int, instance: int, extent: float) -> SceneObject:
        """Texture of an object ``extent`` world units large: a random photograph, crop scale (the object spans
        ``U(0.5, 3)`` windows of ``U(0.25, 1)`` of the photo's short side), rotation, offset and colour jitter,
        mostly photo with some noise (20 % of the objects mostly noise)."""
        photos = photo_bank()
        k = int(rng.integers(len(photos)))
        ph, pw = photos[k].shape[:2]

        def affine(side: float) -> np.ndarray:
            scale = side / (extent * rng.uniform(0.5, 3.0))
            a = rng.uniform(0, 2 * math.pi)
            c, s_ = math.cos(a) * scale, math.sin(a) * scale
            return np.array([[c, -s_, rng.uniform(0, pw)], [s_, c, rng.uniform(0, ph)]])

        photo_affine = affine(rng.uniform(0.25, 1.0) * min(ph, pw))
        jitter = np.array([rng.uniform(0.3, 1.6), rng.uniform(0.6, 1.5), rng.uniform(-0.15, 0.15),
                           *(rng.uniform(0.85, 1.15) * rng.uniform(0.8, 1.2, 3))])
        mix = rng.uniform(0.0, 0.5) if rng.random() < 0.8 else rng.uniform(0.5, 1.0)
        noise = int(rng.integers(len(noise_bank())))
        noise_affine = affine(rng.uniform(64, 256))
        return SceneObject(cls, instance, k, photo_affine, jitter, noise, noise_affine, rng.uniform(0.3, 1.0, 3), float(mix))

    def _object(self, rng: np.random.Generator, cls: int, instance: int, surfaces: list[Surface], obj: int,
                center: np.ndarray, extent: float) -> SceneObject:
        """Append object ``obj``'s surfaces (class ``cls``, size ``extent`` world units) and return its record."""
        rot = _rotation(rng)
        if cls == 2:  # slanted plane patch: any orientation but not edge-on (|n_z| >= 0.25)
            while abs(rot[2, 2]) < 0.25:
                rot = _rotation(rng)
            half = extent * rng.uniform(0.3, 1.0, 2)
            surfaces.append(Surface("patch", obj, center, rot, half, "rect" if rng.random() < 0.6 else "ellipse"))
        elif cls in (3, 5):  # box, or a thin rod (a box with two tiny sides) / strip (a thin patch)
            if cls == 5 and rng.random() < 0.3:
                half = extent * np.array([rng.uniform(0.6, 1.2), rng.uniform(0.02, 0.06)])
                surfaces.append(Surface("patch", obj, center, rot, half, "rect"))
            else:
                half = extent * (rng.uniform(0.25, 0.8, 3) if cls == 3 else
                                 np.array([rng.uniform(0.6, 1.2), *rng.uniform(0.015, 0.05, 2)]))
                for k in range(3):
                    for sgn in (-1.0, 1.0):
                        a, b = [i for i in range(3) if i != k]
                        axes = np.stack([rot[a], rot[b], sgn * rot[k]])
                        surfaces.append(Surface("patch", obj, center + sgn * half[k] * rot[k], axes,
                                                np.array([half[a], half[b]]), "rect",
                                                (float(4 * k * extent), float((sgn + 1) * 2 * extent)), closed=True))
        else:  # ellipsoid
            surfaces.append(Surface("ellipsoid", obj, center, rot, extent * rng.uniform(0.35, 0.9, 3)))
        return self._look(rng, cls, instance, extent)

    def _disparity(self, rng: np.random.Generator) -> float:
        dmax = self.dmax
        if rng.random() < 0.5:
            return float(rng.uniform(0.5, dmax))
        return float(math.exp(rng.uniform(0.0, math.log(dmax))))

    def scene(self, index: int) -> tuple[Scene, Camera, Camera]:
        """The scene of sample ``index`` and its (target, source) cameras: stereo right camera at x = B = 1,
        flow the same camera (the objects move)."""
        rng = np.random.default_rng([self.seed, index])
        h, w = self.size
        fy = w * rng.uniform(0.7, 1.3)
        fx = fy * 2.0 ** rng.uniform(-0.2, 0.2)
        cam = Camera(fx, fy, (w - 1) / 2 + rng.uniform(-0.05, 0.05) * w, (h - 1) / 2 + rng.uniform(-0.05, 0.05) * h)
        surfaces: list[Surface] = []
        objects: list[SceneObject] = []
        dmax = self.dmax
        # background: a far plane, slightly slanted, disparity U(0.1, 0.02 dmax) at the image centre
        zb = fx / rng.uniform(0.1, max(0.02 * dmax, 0.2))
        bg_rot = _rotation(rng, 0.35)
        surfaces.append(Surface("patch", 0, np.array([0.0, 0.0, zb]), bg_rot, np.ones(2), "infinite"))
        objects.append(self._look(rng, 0, 0, zb * 0.6))
        if rng.random() < 0.5:  # ground plane: disparity rises linearly from its horizon to U(0.3, 1) dmax
            d_bottom = rng.uniform(0.3, 1.0) * dmax
            horizon = rng.uniform(0.2, 0.6) * h
            height = fx * (h - 1 - horizon) / (fy * d_bottom)  # d(y) = fx * (y - horizon) / (fy * height), B = 1
            # rays through row y meet the plane Y = height + tilt * Z at Z = height * fy / (y - horizon)
            # when tilt = (horizon - cy) / fy: its horizon is at row ``horizon``
            tilt = (horizon - cam.cy) / fy
            nrm = np.array([0.0, 1.0, -tilt]) / math.hypot(1.0, tilt)
            a1 = np.array([1.0, 0.0, 0.0])
            axes = np.stack([a1, np.cross(nrm, a1), nrm])
            ground_center = np.array([0.0, height, 0.0])
            surfaces.append(Surface("patch", 1, ground_center, axes, np.ones(2), "infinite"))
            objects.append(self._look(rng, 1, 0, height * 2))
        instance = 0
        count = int(rng.integers(self.num_objects[0], self.num_objects[1] + 1))
        for i in range(count):
            cls = int(rng.choice([2, 3, 4, 5], p=[0.3, 0.3, 0.25, 0.15]))
            size_px = rng.uniform(0.04, 0.35) * w * (1.8 if cls == 5 else 1.0)
            if i == 0:  # the top of the range in every sample, kept inside both views
                d = float(rng.uniform(0.9, 1.05) * dmax)
                size_px = min(size_px, 0.15 * w)
                x = rng.uniform(min(d + size_px, w - 1), w - 1) if d + size_px < w else w - 1
            else:
                d = self._disparity(rng)
                x = rng.uniform(-0.1, 1.1) * w
            y = rng.uniform(-0.1, 1.1) * h
            z = fx / d
            center = np.array([(x - cam.cx) * z / fx, (y - cam.cy) * z / fy, z])
            extent = 0.5 * size_px * z / fx
            extent = min(extent, 0.4 * z)  # the camera stays outside the object
            inst = 0
            if cls in FLYING_SHAPES_THING_CLASSES:
                instance += 1
                inst = instance
            objects.append(self._object(rng, cls, inst, surfaces, len(objects), center, extent))
        light = rng.normal(size=3)
        light[2] = -abs(light[2]) - 0.5  # from the camera side
        light /= np.linalg.norm(light)
        scene = Scene(surfaces, objects, light, float(rng.uniform(0.35, 0.7)))
        if self.task == "stereo":
            return scene, cam, Camera(cam.fx, cam.fy, cam.cx, cam.cy, x0=1.0)
        fmax = self.max_flow * w / 640.0
        for k, o in enumerate(objects):
            pivot = next(s.center for s in surfaces if s.obj == k)
            z = pivot[2]
            du, dv = rng.uniform(-fmax, fmax), rng.uniform(-fmax, fmax) * 0.5
            still = o.cls in (0, 1)  # background and ground: a small shift (ego-motion), no rotation
            o.pivot = pivot
            o.shift = np.array([du * z / fx, dv * z / fy, 0.0 if still else rng.uniform(-0.05, 0.05) * z])
            if still:
                o.shift[:2] *= 0.2
            o.rot = _rotation(rng, 0.0 if still else math.radians(8.0))
        return scene, cam, cam

    # -- rendering ------------------------------------------------------------------------------
    def _view(self, scene: Scene, cam: Camera) -> tuple[Hits, np.ndarray]:
        h, w = self.size
        ys, xs = np.divmod(np.arange(h * w), w)
        hits = cast(scene, cam, xs.astype(np.float64), ys.astype(np.float64), grid=(h, w))
        return hits, shade(scene, hits).reshape(h, w, 3)

    def render(self, index: int) -> dict:
        """Everything of sample ``index`` as numpy (linear images before the camera response, depth, ...)."""
        return self.render_scene(*self.scene(index))

    def render_scene(self, scene: Scene, cam_t: Camera, cam_s: Camera) -> dict:
        """Render ``scene`` from the target and source cameras (flow: ``scene.moved()`` for the source) at
        ``self.size``: linear images ``(H, W, 3)``, geometry ``(D, H, W)``, ``visible``, depth and object maps."""
        h, w = self.size
        tgt_hits, target = self._view(scene, cam_t)
        src_scene = scene if self.task == "stereo" else scene.moved()
        _, source = self._view(src_scene, cam_s)
        ys, xs = np.divmod(np.arange(h * w), w)
        xs, ys = xs.astype(np.float64), ys.astype(np.float64)
        z = tgt_hits.t
        tgt_obj = tgt_hits.objects(scene)
        if not np.isfinite(z).all():
            raise RuntimeError("FlyingShapes: a target ray hit nothing (the background plane should cover the view)")
        pts = np.stack([(xs - cam_t.cx) / cam_t.fx * z, (ys - cam_t.cy) / cam_t.fy * z, z], axis=1)
        if self.task == "stereo":
            geo = (cam_t.fx * 1.0 / z)[None]  # d = fx * B / Z, B = 1
            moved = pts
            xr, yr = xs - geo[0], ys
        else:
            moved = src_scene.move_points(pts, tgt_obj)
            xr, yr = cam_s.project(moved)
            geo = np.stack([xr - xs, yr - ys])
        # visibility: the source ray through the projection hits the same object first, at the same depth
        back = cast(src_scene, cam_s, xr, yr)
        inside = (xr >= -0.5) & (xr <= w - 0.5) & (yr >= -0.5) & (yr <= h - 0.5) & (moved[:, 2] > 0)
        visible = inside & (back.objects(src_scene) == tgt_obj) & (np.abs(back.t - moved[:, 2]) <= 1e-6 * moved[:, 2] + 1e-9)
        return {"scene": scene, "cameras": (cam_t, cam_s), "target": target, "source": source,
                "geometry": geo.reshape(-1, h, w), "visible": visible.reshape(h, w), "depth": z.reshape(h, w),
                "object": tgt_obj.reshape(h, w)}

    def __getitem__(self, index: int) -> dict:
        if not 0 <= index < self.num_samples:
            raise IndexError(f"FlyingShapes: index: expected 0 <= index < {self.num_samples}, got {index}")
        h, w = self.size
        r = self.render(index)
        scene = r["scene"]
        target, source = r["target"], r["source"]
        if self.photometric:
            rng = np.random.default_rng([self.seed, index, 1])
            base_gamma, base_blur, base_noise = rng.uniform(0.8, 1.25), rng.uniform(0.0, 0.8), rng.uniform(0.0, 0.02)
            views = []
            for img in (target, source):  # left / right differ around a shared response
                p = Photometric(gain=rng.uniform(0.85, 1.15) * rng.uniform(0.95, 1.05, 3),
                                gamma=float(base_gamma * rng.uniform(0.9, 1.1)),
                                blur=float(base_blur * rng.uniform(0.6, 1.4)), noise=float(base_noise * rng.uniform(0.7, 1.3)))
                views.append(p.apply(img, rng))
            target, source = views
        obj = r["object"]
        classes = np.array([o.cls for o in scene.objects], np.int64)
        semantic = classes[obj]
        sample: dict = {
            "target": torch.from_numpy(np.ascontiguousarray(np.clip(target, 0, 1).transpose(2, 0, 1), np.float32)),
            "source": torch.from_numpy(np.ascontiguousarray(np.clip(source, 0, 1).transpose(2, 0, 1), np.float32)),
            "semantic": torch.from_numpy(semantic),
            "meta": {"dataset": self.dataset, "name": f"{self.seed}-{index:06d}"},
        }
        geo = r["geometry"].astype(np.float32)
        valid = np.ones((1, h, w), bool) if self.valid_occluded else r["visible"][None].copy()
        if not self.geometry_labels:
            geo = np.zeros_like(geo)
            valid[:] = False
        sample["disparity" if self.task == "stereo" else "flow"] = torch.from_numpy(np.ascontiguousarray(geo))
        sample["valid"] = torch.from_numpy(valid)
        if self.instances:
            ids = [k for k, o in enumerate(scene.objects) if o.instance and (obj == k).any()]
            masks = np.stack([obj == k for k in ids]) if ids else np.zeros((0, h, w), bool)
            sample["instances"] = {"masks": torch.from_numpy(masks),
                                   "labels": torch.tensor([scene.objects[k].cls for k in ids], dtype=torch.int64)}
        return sample
