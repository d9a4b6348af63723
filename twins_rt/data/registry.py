"""Build a dataset from a typed :class:`DataConfig` (what the commands and the training loop use)."""

from __future__ import annotations

from dataclasses import dataclass, field

import torch

#: the parsing + geometry datasets, then the geometry benchmarks of :mod:`twins_rt.data.benchmarks`
DATASETS = ("synthetic", "flyingshapes", "vkitti2", "cityscapes", "kitti2015", "middlebury", "eth3d", "flyingthings3d",
            "sintel", "folder", "motorcycle")
GEOMETRY_ONLY = ("middlebury", "eth3d", "flyingthings3d", "sintel", "folder", "motorcycle")
#: the split only changes the seed of the procedural scenes, so train and val scenes differ
_SPLIT_SEED = {"train": 0, "val": 1_000_003, "all": 0, "test": 2_000_003}


@dataclass
class DataConfig:
    """Which dataset to read.

    ``name`` is one of ``synthetic`` (the default; needs no files), ``flyingshapes``
    (:class:`~twins_rt.data.scenes3d.FlyingShapes`: FlyingThings-style 3D scenes with photo
    textures; needs no files), ``vkitti2``,
    ``cityscapes``, ``kitti2015``, or a geometry benchmark without parsing labels:
    ``middlebury``, ``eth3d``, ``flyingthings3d``, ``sintel``, ``motorcycle`` (the
    Middlebury pair scikit-image ships; no root), ``folder`` (pairs in
    ``root/left``, ``root/right``, optional ``root/disparity`` or ``root/flow``; options
    ``left``, ``right``, ``gt`` take other folders or globs). ``root`` is required for the real datasets. ``options``
    are passed as keyword arguments to the dataset class (e.g. ``{"size": [64, 128],
    "num_samples": 8}`` for synthetic, ``{"variations": ["clone", "fog"]}`` for vKITTI2).
    ``geometry_labels=None`` keeps the dataset's default.
    """

    name: str = "synthetic"
    root: str | None = None
    split: str = "train"
    task: str = "stereo"
    semantic: bool = True
    instances: bool = False
    geometry_labels: bool | None = None
    options: dict = field(default_factory=dict)


def build_dataset(config: DataConfig) -> torch.utils.data.Dataset:
    """Instantiate the dataset ``config`` names; errors name the offending field (an option's
    error, raised by the dataset itself as ``key: ...``, also the ``--data-opt`` flag)."""
    from twins_rt.errors import ConfigError

    try:
        return _build_dataset(config)
    except (ConfigError, ValueError) as exc:
        key = str(exc).split(":", 1)[0]
        if key in config.options and not str(exc).startswith("DataConfig."):
            raise ConfigError(f"DataConfig.options.{exc} (--data-opt)") from exc
        raise


def _build_dataset(config: DataConfig) -> torch.utils.data.Dataset:
    from twins_rt.data.cityscapes import Cityscapes
    from twins_rt.data.kitti2015 import KITTI2015
    from twins_rt.data.synthetic import SyntheticScenes
    from twins_rt.data.vkitti2 import VKITTI2
    from twins_rt.data.benchmarks import ETH3D, FlyingThings3D, Middlebury, PairFolder, Sintel
    from twins_rt.data.motorcycle import Motorcycle
    from twins_rt.data.scenes3d import FlyingShapes

    from twins_rt.data._io import names_tuple
    from twins_rt._hints import checkable, describe_hint, fits_hint
    from twins_rt.errors import ConfigError

    opts = dict(config.options)
    if "size" in opts:
        size = opts["size"]
        if not (isinstance(size, (list, tuple)) and len(size) == 2
                and all(isinstance(v, int) and not isinstance(v, bool) and v > 0 for v in size)):
            raise ConfigError(f"DataConfig.options.size: expected [H, W], two positive integers, got {size!r}")
        opts["size"] = tuple(size)
    geo = {} if config.geometry_labels is None else {"geometry_labels": config.geometry_labels}
    benchmarks = {"middlebury": Middlebury, "eth3d": ETH3D, "flyingthings3d": FlyingThings3D, "sintel": Sintel,
                  "folder": PairFolder, "motorcycle": Motorcycle}
    classes = {"synthetic": SyntheticScenes, "flyingshapes": FlyingShapes, "vkitti2": VKITTI2, "cityscapes": Cityscapes, "kitti2015": KITTI2015,
               **benchmarks}
    if config.name in classes:
        import inspect

        params = inspect.signature(classes[config.name].__init__).parameters
        own = {"self", "root", "task", "split", "semantic", "instances", "geometry_labels"}
        valid = sorted(k for k in params if k not in own)
        unknown = sorted(k for k in opts if k not in valid and not (config.name == "synthetic" and k == "seed"))
        if unknown:
            raise ConfigError(f"DataConfig.options: unknown key(s) {unknown} for {config.name!r} (--data-opt); "
                              f"valid: {valid}")
        for key, value in opts.items():  # each value against the constructor's annotation
            hint = params[key].annotation if key in params else "int"  # synthetic's seed
            if isinstance(hint, str) and checkable(hint) and not fits_hint(value, hint):
                raise ConfigError(f"DataConfig.options.{key} (--data-opt): expected {describe_hint(hint)} for "
                                  f"{config.name!r}, got {value!r}")
    if config.name == "synthetic":
        # the split only changes the seed so train and val scenes differ
        seed = opts.pop("seed", 0) + _SPLIT_SEED.get(config.split, 0)
        return SyntheticScenes(task=config.task, seed=seed, instances=config.instances, **geo, **opts)
    if config.name == "flyingshapes":
        seed = opts.pop("seed", 0) + _SPLIT_SEED.get(config.split, 0)
        return FlyingShapes(task=config.task, seed=seed, instances=config.instances, **geo, **opts)
    if config.name in benchmarks:
        if config.instances:
            raise ConfigError(f"DataConfig.instances: {config.name!r} is a geometry benchmark without instance labels")
        if config.root is None and config.name not in ("folder", "motorcycle"):
            raise ValueError(f"DataConfig.root: dataset {config.name!r} needs a root folder, got None")
        return benchmarks[config.name](config.root, task=config.task, split=config.split, **geo, **opts)
    if config.root is None:
        raise ValueError(f"DataConfig.root: dataset {config.name!r} needs a root folder, got None")
    if config.name == "vkitti2":
        for key in ("scenes", "variations"):
            if key in opts:
                opts[key] = names_tuple(opts[key], f"DataConfig.options.{key}")
        if geo:
            raise ValueError("DataConfig.geometry_labels: vKITTI2 always has geometry labels; expected None")
        return VKITTI2(config.root, task=config.task, split=config.split, semantic=config.semantic, instances=config.instances, **opts)
    if config.name == "cityscapes":
        return Cityscapes(config.root, split=config.split, task=config.task, semantic=config.semantic, instances=config.instances, **geo, **opts)
    if config.name == "kitti2015":
        return KITTI2015(config.root, task=config.task, split=config.split, semantic=config.semantic, instances=config.instances, **geo, **opts)
    raise ValueError(f"DataConfig.name: expected one of {DATASETS}, got {config.name!r}")
