"""Geometry benchmarks as stereo / flow people measure: Middlebury, ETH3D, FlyingThings3D, Sintel, folders.

Every class returns the sample dict of ``spec/data.md`` without parsing labels
(``target``, ``source``, ``disparity`` or ``flow``, ``valid``, ``meta``) and names its
headline metrics in ``metrics`` (what ``twins-rt eval`` puts first in its table):

- :class:`Middlebury` (2014 / MiddEval3 layout): ``<root>/<scene>/im0.png``, ``im1.png``,
  ``disp0GT.pfm`` (inf = unknown), optional ``mask0nocc.png`` (255 = non-occluded),
  ``calib.txt`` (``ndisp=...``). Scenes are the folders holding ``im0.png`` directly under
  ``root`` or one level deeper (``MiddEval3/trainingF/<scene>``). Valid pixels: finite
  ground truth, non-occluded where the mask exists (RAFT-Stereo's ``validate_middlebury``),
  and below ``ndisp``. Headline: EPE, bad-2.0.
- :class:`ETH3D` (two-view): ``<root>/two_view_training/<scene>/im0.png``, ``im1.png`` and
  ``disp0GT.pfm``, ``mask0nocc.png`` in the scene folder or in
  ``<root>/two_view_training_gt/<scene>/`` (the download's layout). Valid: finite and
  non-occluded. Headline: EPE, bad-1.0.
- :class:`FlyingThings3D` (SceneFlow): ``<root>/frames_{clean,final}pass/{TRAIN,TEST}/<A|B|C>/<seq>/left/NNNN.png``
  (and ``right/``), ``<root>/disparity/.../left/NNNN.pfm``. ``split``: ``train`` -> TRAIN,
  ``val`` / ``test`` -> TEST (the usual evaluation set), ``all`` -> both. Valid: finite and
  ``|d| < max_disp`` (192, as RAFT-Stereo's evaluation). Headline: EPE, D1.
- :class:`Sintel` (optical flow): ``<root>/training/{clean,final}/<scene>/frame_NNNN.png``,
  ``<root>/training/flow/<scene>/frame_NNNN.flo`` (flow from frame N to N+1), optional
  ``training/invalid/<scene>/frame_NNNN.png`` (non-zero = not evaluated). The training set
  is the evaluation set everyone reports (``split`` train / val / all); ``test`` reads the
  test images without ground truth. Headline: EPE, Fl.
- :class:`PairFolder`: any folder of pairs: ``left`` / ``right`` sub-folders (or globs,
  relative to ``root``) matched in sorted order, optional ground truth (``gt``: a folder or
  glob of ``.pfm`` / ``.flo`` / KITTI ``.png`` / ``.npy``, same order). For flow without
  ``right``, consecutive frames of ``left`` are the pairs.
"""

from __future__ import annotations

import glob
import re
from pathlib import Path

import numpy as np
import torch

from twins_rt.data._io import check_task, read_indexed, read_rgb, require_dir, same_size
from twins_rt.data.formats import read_flo, read_geometry, read_pfm
from twins_rt.errors import DataError

IMAGE_EXTS = (".png", ".jpg", ".jpeg", ".ppm", ".bmp", ".tif", ".tiff", ".webp")


def _unique_files(files: list[Path]) -> list[Path]:
    """One path per real file, the first in sorted order (decision): ``**`` follows symbolic
    links, so a link back to a parent folder matches the same image under every depth until
    the path gets too long (41 copies of one pair were seen); a file linked twice is one pair."""
    seen: set[Path] = set()
    out = []
    for f in files:
        real = f.resolve()
        if real not in seen:
            seen.add(real)
            out.append(f)
    return out


def expand_images(spec: str | Path, what: str) -> list[Path]:
    """A file, a folder (its images, sorted) or a glob pattern -> sorted image paths; error naming ``spec``."""
    text = str(spec)
    p = Path(text)
    if p.is_file():
        return [p]
    if p.is_dir():
        files = sorted(f for f in p.iterdir() if f.is_file() and f.suffix.lower() in IMAGE_EXTS)
        if not files:
            raise FileNotFoundError(f"{what}: no images ({', '.join(IMAGE_EXTS)}) in folder {p}")
        return files
    if glob.has_magic(text):
        files = _unique_files(sorted(Path(f) for f in glob.glob(text, recursive=True) if Path(f).is_file()))
        if not files:
            raise FileNotFoundError(f"{what}: no file matches {text!r}")
        return files
    raise FileNotFoundError(f"{what}: no such file, folder or glob match: {text}")


def expand_files(spec: str | Path, what: str) -> list[Path]:
    """As :func:`expand_images` but any file of a folder (ground truth of any format)."""
    p = Path(str(spec))
    if p.is_dir():
        files = sorted(f for f in p.iterdir() if f.is_file() and not f.name.startswith("."))
        if not files:
            raise FileNotFoundError(f"{what}: folder {p} is empty")
        return files
    return expand_images(spec, what)


def _expand_all(specs, what: str) -> list[Path]:
    """One spec or several (a shell-expanded glob gives several files): their images in order,
    each real file once."""
    if isinstance(specs, (str, Path)):
        return expand_images(specs, what)
    return _unique_files([f for spec in specs for f in expand_images(spec, what)])


def pair_paths(target, source, *, task: str = "stereo") -> list[tuple[Path, Path]]:
    """Pairs from two files / folders / globs (or lists of them) matched in sorted order, or
    consecutive frames of one (flow)."""
    left = _expand_all(target, "target")
    if source is None:
        if task != "flow":
            raise ValueError("source: expected the right images (a file, folder or glob) for stereo, got none; "
                             "only flow pairs consecutive frames of one sequence")
        if len(left) < 2:
            raise DataError(f"target {_show(target)}: consecutive-frame pairs (flow) need at least 2 frames, got "
                            f"{len(left)}; for stereo, give the right image(s) with --right / --source")
        return list(zip(left[:-1], left[1:]))
    right = _expand_all(source, "source")
    if len(left) != len(right):
        raise DataError(f"target {_show(target)} gives {len(left)} image(s) but source {_show(source)} gives "
                        f"{len(right)}; pairs are matched in sorted order, so the counts must agree")
    return list(zip(left, right))


def _show(specs) -> str:
    if isinstance(specs, (str, Path)):
        return str(specs)
    return " ".join(map(str, specs)) if len(specs) <= 3 else f"{specs[0]} ... ({len(specs)} paths)"


def _sample(name: str, dataset: str, target: torch.Tensor, source: torch.Tensor, key: str,
            geo: np.ndarray, valid: np.ndarray, **meta) -> dict:
    return {"target": target, "source": source, key: torch.from_numpy(np.ascontiguousarray(geo, np.float32)),
            "valid": torch.from_numpy(np.ascontiguousarray(valid, bool))[None],
            "meta": {"dataset": dataset, "name": name, **meta}}


def read_calib(path: Path) -> dict[str, str]:
    """Middlebury ``calib.txt``: ``key=value`` lines (cam0, cam1, doffs, baseline, width, height, ndisp, ...)."""
    out = {}
    for i, line in enumerate(path.read_text().splitlines(), start=1):
        line = line.strip()
        if not line:
            continue
        if "=" not in line:
            raise DataError(f"Middlebury calib {path}: line {i}: expected key=value, got {line!r}")
        k, v = line.split("=", 1)
        out[k.strip()] = v.strip()
    return out


def _nocc(path: Path, what: str, ref: Path, hw: tuple[int, int]) -> np.ndarray | None:
    if not path.is_file():
        return None
    m = read_indexed(path, what)
    same_size(what, ref, hw, path, m.shape)
    return m == 255


class _StereoScenes(torch.utils.data.Dataset):
    """Scene folders with ``im0.png``, ``im1.png``, ``disp0GT.pfm`` (+ ``mask0nocc.png``)."""

    dataset = ""
    metrics: tuple[str, ...] = ("epe",)

    def __init__(self, scenes: list[Path], *, geometry_labels: bool = True, max_samples: int | None = None) -> None:
        if not scenes:
            raise FileNotFoundError(f"{type(self).__name__}: no scene folders holding im0.png")
        self.scenes = scenes[:max_samples]
        self.geometry_labels = geometry_labels
        self.task = "stereo"

    def __len__(self) -> int:
        return len(self.scenes)

    def _gt_dir(self, scene: Path) -> Path:
        return scene

    def _extra_valid(self, scene: Path, disp: np.ndarray) -> tuple[np.ndarray, dict]:
        return np.ones(disp.shape, bool), {}

    def __getitem__(self, index: int) -> dict:
        scene = self.scenes[index]
        what = type(self).__name__
        ref = scene / "im0.png"
        target = read_rgb(ref, f"{what} im0")
        source = read_rgb(scene / "im1.png", f"{what} im1")
        hw = tuple(target.shape[1:])
        same_size(what, ref, hw, scene / "im1.png", tuple(source.shape[1:]))
        if not self.geometry_labels:
            return _sample(scene.name, self.dataset, target, source, "disparity", np.zeros((1, *hw)),
                           np.zeros(hw, bool))
        gt_dir = self._gt_dir(scene)
        path = gt_dir / "disp0GT.pfm"
        if not path.is_file():
            raise FileNotFoundError(f"{what} ground truth: file not found: {path} (pass geometry_labels=False "
                                    "to run without ground truth)")
        disp = read_pfm(path)
        if disp.ndim != 2:
            raise DataError(f"{what} {path}: expected a 1-channel PFM (Pf), got {disp.shape[2]} channels")
        same_size(what, ref, hw, path, disp.shape)
        valid = np.isfinite(disp)
        nocc = _nocc(gt_dir / "mask0nocc.png", f"{what} mask0nocc", ref, hw)
        if nocc is not None:
            valid &= nocc
        extra, meta = self._extra_valid(scene, disp)
        valid &= extra
        disp = np.where(np.isfinite(disp), disp, 0.0)
        return _sample(scene.name, self.dataset, target, source, "disparity", disp[None], valid, **meta)


def _scene_dirs(root: Path) -> list[Path]:
    found = sorted(p.parent for p in root.glob("*/im0.png"))
    return found or sorted(p.parent for p in root.glob("*/*/im0.png"))


class Middlebury(_StereoScenes):
    """Middlebury 2014 / MiddEval3 training scenes (see the module docstring). Headline: bad-2.0."""

    dataset = "middlebury"
    metrics = ("epe", "bad2.0")

    def __init__(self, root: str | Path, *, task: str = "stereo", split: str = "all", geometry_labels: bool = True,
                 max_samples: int | None = None, use_ndisp: bool = True) -> None:
        if check_task(task) != "stereo":
            raise ValueError("Middlebury: task: expected 'stereo' (a stereo benchmark), got 'flow'")
        self.use_ndisp = use_ndisp
        super().__init__(_scene_dirs(require_dir(Path(root), "Middlebury root")), geometry_labels=geometry_labels,
                         max_samples=max_samples)

    def _extra_valid(self, scene: Path, disp: np.ndarray) -> tuple[np.ndarray, dict]:
        path = scene / "calib.txt"
        if not path.is_file():
            return np.ones(disp.shape, bool), {}
        calib = read_calib(path)
        if "ndisp" not in calib:
            raise DataError(f"Middlebury calib {path}: expected an ndisp=... line, got keys {sorted(calib)}")
        try:
            ndisp = int(float(calib["ndisp"]))
        except ValueError as exc:
            raise DataError(f"Middlebury calib {path}: ndisp: expected an integer, got {calib['ndisp']!r}") from exc
        ok = (np.nan_to_num(disp, nan=np.inf, posinf=np.inf) < ndisp) if self.use_ndisp else np.ones(disp.shape, bool)
        return ok, {"ndisp": ndisp}


class ETH3D(_StereoScenes):
    """ETH3D two-view training scenes (see the module docstring). Headline: bad-1.0."""

    dataset = "eth3d"
    metrics = ("epe", "bad1.0")

    def __init__(self, root: str | Path, *, task: str = "stereo", split: str = "all", geometry_labels: bool = True,
                 max_samples: int | None = None) -> None:
        if check_task(task) != "stereo":
            raise ValueError("ETH3D: task: expected 'stereo' (two-view stereo), got 'flow'")
        root = require_dir(Path(root), "ETH3D root")
        base = root / "two_view_training" if (root / "two_view_training").is_dir() else root
        self.gt_root = root / "two_view_training_gt"
        super().__init__(_scene_dirs(base), geometry_labels=geometry_labels, max_samples=max_samples)

    def _gt_dir(self, scene: Path) -> Path:
        own = scene / "disp0GT.pfm"
        return scene if own.is_file() or not (self.gt_root / scene.name).is_dir() else self.gt_root / scene.name


class FlyingThings3D(torch.utils.data.Dataset):
    """SceneFlow FlyingThings3D stereo (see the module docstring). Headline: EPE, D1."""

    dataset = "flyingthings3d"
    metrics = ("epe", "d1")

    def __init__(self, root: str | Path, *, task: str = "stereo", split: str = "val", pass_name: str = "clean",
                 geometry_labels: bool = True, max_disp: float = 192.0, max_samples: int | None = None) -> None:
        if check_task(task) != "stereo":
            raise ValueError("FlyingThings3D: task: expected 'stereo' (disparity ground truth), got 'flow'")
        if pass_name not in ("clean", "final"):
            raise ValueError(f"FlyingThings3D: pass_name: expected 'clean' or 'final', got {pass_name!r}")
        parts = {"train": ("TRAIN",), "val": ("TEST",), "test": ("TEST",), "all": ("TRAIN", "TEST")}
        if split not in parts:
            raise ValueError(f"FlyingThings3D: split: expected one of {sorted(parts)}, got {split!r}")
        self.root = require_dir(Path(root), "FlyingThings3D root")
        frames = require_dir(self.root / f"frames_{pass_name}pass", "FlyingThings3D frames")
        self.left = sorted(p for part in parts[split] for p in frames.glob(f"{part}/*/*/left/*.png"))
        if not self.left:
            raise FileNotFoundError(f"FlyingThings3D: no {'/'.join(parts[split])}/*/*/left/*.png under {frames}")
        self.left = self.left[:max_samples]
        self.frames = frames
        self.geometry_labels, self.max_disp, self.task = geometry_labels, max_disp, "stereo"

    def __len__(self) -> int:
        return len(self.left)

    def __getitem__(self, index: int) -> dict:
        left = self.left[index]
        rel = left.relative_to(self.frames)
        right = left.parent.parent / "right" / left.name
        target, source = read_rgb(left, "FlyingThings3D left"), read_rgb(right, "FlyingThings3D right")
        hw = tuple(target.shape[1:])
        same_size("FlyingThings3D", left, hw, right, tuple(source.shape[1:]))
        name = "/".join(rel.with_suffix("").parts)
        if not self.geometry_labels:
            return _sample(name, self.dataset, target, source, "disparity", np.zeros((1, *hw)), np.zeros(hw, bool))
        path = self.root / "disparity" / rel.with_suffix(".pfm")
        disp = read_pfm(path)
        disp = disp[..., 0] if disp.ndim == 3 else disp
        same_size("FlyingThings3D", left, hw, path, disp.shape)
        valid = np.isfinite(disp) & (np.abs(np.nan_to_num(disp, nan=np.inf)) < self.max_disp)
        return _sample(name, self.dataset, target, source, "disparity", np.where(valid, np.abs(disp), 0)[None], valid)


class Sintel(torch.utils.data.Dataset):
    """MPI Sintel optical flow (see the module docstring). Headline: EPE, Fl."""

    dataset = "sintel"
    metrics = ("epe", "fl")

    def __init__(self, root: str | Path, *, task: str = "flow", split: str = "val", pass_name: str = "clean",
                 geometry_labels: bool = True, max_samples: int | None = None) -> None:
        if check_task(task) != "flow":
            raise ValueError("Sintel: task: expected 'flow' (an optical flow benchmark), got 'stereo'")
        if pass_name not in ("clean", "final"):
            raise ValueError(f"Sintel: pass_name: expected 'clean' or 'final', got {pass_name!r}")
        if split not in ("train", "val", "all", "test"):
            raise ValueError(f"Sintel: split: expected 'train', 'val', 'all' or 'test', got {split!r}")
        self.base = require_dir(Path(root) / ("test" if split == "test" else "training"), "Sintel split folder")
        images = require_dir(self.base / pass_name, f"Sintel {pass_name} pass")
        self.pairs: list[tuple[Path, Path, str, int]] = []
        for scene in sorted(d for d in images.iterdir() if d.is_dir()):
            frames = sorted(scene.glob("frame_*.png"))
            for a, b in zip(frames[:-1], frames[1:]):
                self.pairs.append((a, b, scene.name, int(re.sub(r"\D", "", a.stem) or 0)))
        if not self.pairs:
            raise FileNotFoundError(f"Sintel: no scene with two or more frame_NNNN.png in {images}")
        self.pairs = self.pairs[:max_samples]
        self.geometry_labels = geometry_labels and split != "test"
        self.task = "flow"

    def __len__(self) -> int:
        return len(self.pairs)

    def __getitem__(self, index: int) -> dict:
        a, b, scene, _ = self.pairs[index]
        target, source = read_rgb(a, "Sintel frame"), read_rgb(b, "Sintel next frame")
        hw = tuple(target.shape[1:])
        same_size("Sintel", a, hw, b, tuple(source.shape[1:]))
        name = f"{scene}/{a.stem}"
        if not self.geometry_labels:
            return _sample(name, self.dataset, target, source, "flow", np.zeros((2, *hw)), np.zeros(hw, bool))
        path = self.base / "flow" / scene / f"{a.stem}.flo"
        flow = read_flo(path)
        same_size("Sintel", a, hw, path, flow.shape[1:])
        valid = np.isfinite(flow).all(0) & (np.abs(flow) < 1e9).all(0)
        inv = self.base / "invalid" / scene / f"{a.stem}.png"
        if inv.is_file():
            m = read_indexed(inv, "Sintel invalid")
            same_size("Sintel", a, hw, inv, m.shape)
            valid &= m == 0
        return _sample(name, self.dataset, target, source, "flow", np.where(valid, flow, 0), valid)


class PairFolder(torch.utils.data.Dataset):
    """Pairs from folders or globs, optional ground truth (see the module docstring). Headline: EPE, D1."""

    dataset = "folder"
    metrics = ("epe", "d1")

    def __init__(self, root: str | Path | None = None, *, task: str = "stereo", split: str = "all",
                 left: str = "left", right: str | None = "right", gt: str | None = None,
                 geometry_labels: bool | None = None, max_samples: int | None = None) -> None:
        self.task = check_task(task)
        base = Path(root) if root is not None else Path(".")

        def rel(spec: str) -> str:
            return spec if Path(spec).is_absolute() else str(base / spec)

        if self.task == "flow" and right is not None and not (base / right).exists() and not glob.has_magic(right):
            right = None  # a flow folder without right/: consecutive frames of left
        self.pairs = pair_paths(rel(left), rel(right) if right is not None else None, task=self.task)
        if gt is None and geometry_labels is not False:
            default = base / ("disparity" if self.task == "stereo" else "flow")
            gt = str(default) if default.is_dir() else None
        self.gt: list[Path] | None = None
        if gt is not None and geometry_labels is not False:
            self.gt = expand_files(rel(gt), "ground truth")
            if len(self.gt) != len(self.pairs):
                raise DataError(f"ground truth {rel(gt)}: {len(self.gt)} file(s) for {len(self.pairs)} pair(s); "
                                "they are matched in sorted order, so the counts must agree")
        elif geometry_labels:
            raise FileNotFoundError(f"PairFolder: geometry_labels=True, but no ground truth (gt=...) under {base}")
        keep = slice(None, max_samples)
        self.pairs = self.pairs[keep]
        self.gt = self.gt[keep] if self.gt is not None else None

    def __len__(self) -> int:
        return len(self.pairs)

    def __getitem__(self, index: int) -> dict:
        a, b = self.pairs[index]
        target, source = read_rgb(a, "target image"), read_rgb(b, "source image")
        hw = tuple(target.shape[1:])
        same_size("PairFolder", a, hw, b, tuple(source.shape[1:]))
        key, dims = ("disparity", 1) if self.task == "stereo" else ("flow", 2)
        if self.gt is None:
            return _sample(a.stem, self.dataset, target, source, key, np.zeros((dims, *hw)), np.zeros(hw, bool))
        geo, valid = read_geometry(self.gt[index], self.task)
        same_size("PairFolder", a, hw, self.gt[index], geo.shape[1:])
        return _sample(a.stem, self.dataset, target, source, key, geo, valid)
