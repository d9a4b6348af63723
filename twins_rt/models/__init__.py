"""TwInS model: :func:`create_model`, :class:`TwinsConfig`, :class:`TwinsModel`, parameter counting.

See ``../shared/spec/model.md`` for the contract and the module docstrings of
``encoder``, ``extractor``, ``corr``, ``update``, ``refinement`` (the geometric stream,
re-exported by ``geometry``), ``adapter``, ``mask2former``, ``uncertainty`` for the decisions
taken where the paper is silent.
"""

from __future__ import annotations

import torch
from torch import nn

from twins_rt.models.config import (ALL_BACKBONES, BACKBONES, EXTRA_BACKBONES, PAPER_FPS, PAPER_PARAMS_M,
                                    TwinsConfig)


def __getattr__(name: str):
    # TwinsModel at first use: its modules import timm (and timm torchvision and dynamo), which a
    # process that reads only the configuration (a deployment profile, an AOT package's loader)
    # does not need at start-up
    if name == "TwinsModel":
        from twins_rt.models.twins import TwinsModel

        return TwinsModel
    raise AttributeError(f"module 'twins_rt.models' has no attribute {name!r}")


def create_model(backbone: str = "tiny", geometry: str = "stereo", parsing: str = "semantic", num_classes: int = 19,
                 backend: str | None = None, **kwargs) -> TwinsModel:
    """Build a TwInS model.

    Args:
        backbone: ``tiny | small | base | large`` (or timm's ``atto | femto | pico | nano``).
        geometry: ``stereo`` or ``flow``.
        parsing: ``semantic`` or ``instance``.
        num_classes: parsing classes (without no-object).
        backend: twins_rt.ops backend (``None`` = auto); change later with ``model.set_backend``.
        **kwargs: any other :class:`TwinsConfig` field (e.g. ``fusion="ffm"``,
            ``context="independent"``, ``decoder_layers=2``). ``pretrained``: ``True`` or a timm
            tag (``"fb_in1k"``) loads ImageNet weights through timm (Hugging Face hub or cache;
            offline without the file: one CheckpointError saying what to download and where),
            a path (``"convnext_tiny.pth"``) a local file, ``None`` random init.
    """
    from twins_rt.models.twins import TwinsModel

    unknown = sorted(set(kwargs) - set(TwinsConfig.field_names()))
    if unknown:
        raise ValueError(f"unknown create_model arguments {unknown}; valid: {sorted(TwinsConfig.field_names())}")
    cfg = TwinsConfig(backbone=backbone, geometry=geometry, parsing=parsing, num_classes=num_classes,
                      backend=backend, **kwargs)
    return TwinsModel(cfg)


def count_parameters(module: nn.Module, *, trainable_only: bool = False) -> int:
    return sum(p.numel() for p in module.parameters() if p.requires_grad or not trainable_only)


def parameter_breakdown(model: TwinsModel) -> dict[str, int]:
    """Parameters per top-level part (encoder, alignment, refinement, fusion, decoders, uncertainty)."""
    return {name: count_parameters(child) for name, child in model.named_children()}


def count_model_parameters(backbone: str, **kwargs) -> dict[str, int]:
    """Build a model on the ``meta`` device (no memory, no forward) and count its parameters per part.

    ``pretrained`` is ignored (weights do not change the count).
    """
    kwargs.pop("pretrained", None)
    with torch.device("meta"):
        model = create_model(backbone, **kwargs)
    parts = parameter_breakdown(model)
    parts["total"] = sum(parts.values())
    return parts


__all__ = ["create_model", "TwinsConfig", "TwinsModel", "BACKBONES", "EXTRA_BACKBONES", "ALL_BACKBONES",
           "PAPER_PARAMS_M", "PAPER_FPS", "count_parameters", "parameter_breakdown", "count_model_parameters"]
