"""Datasets (real formats and procedural scenes), augmentation and collation.

Every dataset returns the sample dict of ``spec/data.md``: ``target``, ``source`` (3,H,W)
float RGB in [0, 1]; ``disparity`` (1,H,W) or ``flow`` (2,H,W) px; ``valid`` (1,H,W) bool;
``semantic`` (H,W) int64 train ids (255 = ignore) and ``instances`` (``masks`` (N,H,W) bool,
``labels`` (N,) int64 train ids) when read; ``meta`` (dataset, name, ...) for bookkeeping.
"""

from twins_rt.data.augment import (
    AsymmetricOcclusion,
    ColorJitter,
    Compose,
    GaussianNoise,
    RandomCrop,
    WeakStrongViews,
    collate,
    crop,
    train_transform,
)
from twins_rt.data.cityscapes import CITYSCAPES_CLASSES, Cityscapes
from twins_rt.data.kitti2015 import KITTI2015
from twins_rt.data.motorcycle import Motorcycle
from twins_rt.data.registry import DATASETS, DataConfig, build_dataset
from twins_rt.data.scenes3d import FLYING_SHAPES_CLASSES, FlyingShapes
from twins_rt.data.synthetic import SYNTHETIC_CLASSES, SyntheticScenes
from twins_rt.data.vkitti2 import VKITTI2, VKITTI2_CLASSES

__all__ = [
    "VKITTI2", "Cityscapes", "KITTI2015", "SyntheticScenes", "FlyingShapes", "Motorcycle", "DataConfig", "build_dataset", "DATASETS",
    "RandomCrop", "ColorJitter", "AsymmetricOcclusion", "GaussianNoise", "Compose", "WeakStrongViews",
    "train_transform", "collate", "crop", "CITYSCAPES_CLASSES", "VKITTI2_CLASSES", "SYNTHETIC_CLASSES",
    "FLYING_SHAPES_CLASSES",
]
