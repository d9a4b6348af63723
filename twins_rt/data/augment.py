"""Augmentations on sample dicts: random crop, colour jitter, asymmetric occlusion, weak / strong views.

Every transform takes ``(sample, generator)`` and returns a new dict; randomness comes only
from the ``torch.Generator`` passed in, so a sample's augmentation is reproducible from its
seed (the training loop derives one per sample and step, which makes resuming exact).

Decisions where the paper is silent:
- No flips or scaling: a horizontal flip swaps the roles of left and right views in stereo
  and the paper lists only crop, colour jitter and asymmetric occlusion.
- Colour jitter is applied with the same factors to both views with probability
  ``1 - asymmetric_prob`` and independently otherwise (RAFT-Stereo's photometric
  augmentation, asymmetric 20 % of the time).
- Asymmetric occlusion (RAFT's eraser) fills 1-2 rectangles of the SOURCE image with its
  mean colour; labels are unchanged because the target pixels keep their correspondence.
- Weak and strong views share one crop, so a teacher prediction on the weak view is
  pixel-aligned with the student's strong view; the weak view gets no photometric change,
  the strong view strong colour jitter, asymmetric occlusion and Gaussian noise.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import torch

Sample = dict
Transform = Callable[[Sample, torch.Generator], Sample]

_SPATIAL = ("target", "source", "disparity", "flow", "valid", "semantic")


def _uniform(g: torch.Generator, lo: float, hi: float) -> float:
    return lo + (hi - lo) * float(torch.rand((), generator=g))


def _randint(g: torch.Generator, lo: int, hi: int) -> int:
    """Uniform integer in [lo, hi] (inclusive)."""
    return int(torch.randint(lo, hi + 1, (), generator=g))


@dataclass
class RandomCrop:
    """Crop every spatial entry (images, geometry, valid, semantic, instance masks) to ``size = (H, W)``.

    Instances left without pixels are dropped. Images smaller than the crop raise.
    """

    size: tuple[int, int]

    def __call__(self, sample: Sample, g: torch.Generator) -> Sample:
        h, w = sample["target"].shape[-2:]
        ch, cw = self.size
        if ch > h or cw > w:
            raise ValueError(f"RandomCrop.size: expected at most the image size {(h, w)}, got {(ch, cw)}")
        y0, x0 = _randint(g, 0, h - ch), _randint(g, 0, w - cw)
        return crop(sample, y0, x0, ch, cw)


def crop(sample: Sample, y0: int, x0: int, h: int, w: int) -> Sample:
    """Crop a sample at ``(y0, x0)`` to ``h x w``; geometry values do not change under a shared crop."""
    out = dict(sample)
    for k in _SPATIAL:
        if k in sample:
            out[k] = sample[k][..., y0 : y0 + h, x0 : x0 + w]
    if "instances" in sample:
        masks = sample["instances"]["masks"][:, y0 : y0 + h, x0 : x0 + w]
        keep = masks.flatten(1).any(1)
        out["instances"] = {"masks": masks[keep], "labels": sample["instances"]["labels"][keep]}
    return out


@dataclass
class ColorJitter:
    """Brightness / contrast / saturation / hue jitter on ``target`` and ``source`` (labels unchanged)."""

    brightness: float = 0.4
    contrast: float = 0.4
    saturation: float = 0.4
    hue: float = 0.5 / 3.14
    asymmetric_prob: float = 0.2
    gamma: tuple[float, float] = (1.0, 1.0)

    def _params(self, g: torch.Generator) -> tuple:
        return (
            _uniform(g, 1 - self.brightness, 1 + self.brightness),
            _uniform(g, 1 - self.contrast, 1 + self.contrast),
            _uniform(g, 1 - self.saturation, 1 + self.saturation),
            _uniform(g, -self.hue, self.hue),
            _uniform(g, *self.gamma),
        )

    @staticmethod
    def _apply(img: torch.Tensor, p: tuple) -> torch.Tensor:
        # imported here: torchvision imports dynamo (about 1.2 s of start-up), which a process
        # that reads images without augmenting them (infer) does not need
        import torchvision.transforms.functional as TF

        b, c, s, h, gm = p
        img = TF.adjust_brightness(img, b)
        img = TF.adjust_contrast(img, c)
        img = TF.adjust_saturation(img, s)
        img = TF.adjust_hue(img, h)
        if gm != 1.0:
            img = img.clamp(0, 1) ** gm
        return img.clamp(0.0, 1.0)

    def __call__(self, sample: Sample, g: torch.Generator) -> Sample:
        out = dict(sample)
        if float(torch.rand((), generator=g)) < self.asymmetric_prob:
            out["target"] = self._apply(sample["target"], self._params(g))
            out["source"] = self._apply(sample["source"], self._params(g))
        else:
            both = self._apply(torch.cat([sample["target"], sample["source"]], 2), self._params(g))
            out["target"], out["source"] = both.split(sample["target"].shape[-1], 2)
        return out


@dataclass
class AsymmetricOcclusion:
    """With probability ``prob`` fill 1-``max_count`` rectangles of the SOURCE image with its mean colour."""

    prob: float = 0.5
    size: tuple[int, int] = (10, 50)
    max_count: int = 2

    def __call__(self, sample: Sample, g: torch.Generator) -> Sample:
        out = dict(sample)
        if float(torch.rand((), generator=g)) >= self.prob:
            return out
        src = sample["source"].clone()
        _, h, w = src.shape
        mean = src.mean(dim=(1, 2), keepdim=True)
        for _ in range(_randint(g, 1, self.max_count)):
            x0, y0 = _randint(g, 0, w - 1), _randint(g, 0, h - 1)
            dx, dy = _randint(g, *self.size), _randint(g, *self.size)
            src[:, y0 : y0 + dy, x0 : x0 + dx] = mean
        out["source"] = src
        return out


@dataclass
class GaussianNoise:
    """Additive Gaussian noise of std ``sigma`` on both images (clamped to [0, 1])."""

    sigma: float = 0.02

    def __call__(self, sample: Sample, g: torch.Generator) -> Sample:
        out = dict(sample)
        for k in ("target", "source"):
            out[k] = (sample[k] + self.sigma * torch.randn(sample[k].shape, generator=g)).clamp(0.0, 1.0)
        return out


@dataclass
class Compose:
    transforms: tuple

    def __call__(self, sample: Sample, g: torch.Generator) -> Sample:
        for t in self.transforms:
            sample = t(sample, g)
        return sample


def train_transform(crop_size: tuple[int, int] | None, *, occlusion: bool = True) -> Compose:
    """Supervised training augmentation: random crop, colour jitter, asymmetric occlusion."""
    ts: list = [RandomCrop(tuple(crop_size))] if crop_size else []
    ts.append(ColorJitter())
    if occlusion:
        ts.append(AsymmetricOcclusion())
    return Compose(tuple(ts))


@dataclass
class WeakStrongViews:
    """Return ``(weak, strong)`` views of one sample sharing the same crop (see the module docstring)."""

    crop_size: tuple[int, int] | None = None
    strong: Compose = field(
        default_factory=lambda: Compose((ColorJitter(0.5, 0.5, 0.5, 0.1, 0.3), AsymmetricOcclusion(prob=0.8), GaussianNoise(0.02)))
    )

    def __call__(self, sample: Sample, g: torch.Generator) -> tuple[Sample, Sample]:
        weak = RandomCrop(tuple(self.crop_size))(sample, g) if self.crop_size else dict(sample)
        return weak, self.strong(weak, g)


def collate(samples: list[Sample]) -> dict:
    """Stack tensors of a list of sample dicts; ``instances`` and ``meta`` stay lists (one per image)."""
    out: dict = {}
    for k in samples[0]:
        vals = [s[k] for s in samples]
        if k in ("instances", "meta"):
            out[k] = vals
        elif torch.is_tensor(vals[0]):
            out[k] = torch.stack(vals)
        else:
            out[k] = vals
    return out
