"""ConvNeXt encoder (timm blocks) returning early / late features of stages 1-3.

The timm model is built with ``pretrained=False`` and only its ``stem`` and ``stages`` are
kept (the classifier head is dropped), under the same names, so timm checkpoints load
key for key. ``F_i^e`` is the output of the FIRST block of stage i, ``F_i^l`` the output of
its LAST block (= the stage output); stage 4 contributes its output only.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import timm
import torch
from torch import nn

from twins_rt._state import read_state_dict

log = logging.getLogger("twins_rt.models")

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


@dataclass
class EncoderFeatures:
    """``early[i]`` / ``late[i]``: stages 1-3 (strides 4, 8, 16); ``stages``: all 4 stage outputs."""

    early: list[torch.Tensor]
    late: list[torch.Tensor]
    stages: list[torch.Tensor]


class ConvNeXtEncoder(nn.Module):
    """ConvNeXt trunk, shared by target and source images.

    Args:
        timm_name: e.g. ``"convnext_tiny"``.
        drop_path_rate: stochastic depth.
        pretrained: local checkpoint path or ``None`` (random init).
    Inputs are RGB in [0, 1]; ImageNet normalisation happens here.
    """

    def __init__(self, timm_name: str, *, drop_path_rate: float = 0.0, pretrained: str | None = None) -> None:
        super().__init__()
        full = timm.create_model(timm_name, pretrained=False, num_classes=0, drop_path_rate=drop_path_rate)
        if pretrained is not None:
            load_convnext_weights(full, pretrained)
        self.stem = full.stem
        self.stages = full.stages
        self.dims = tuple(int(d) for d in full.feature_info.channels()) if hasattr(full.feature_info, "channels") \
            else tuple(int(f["num_chs"]) for f in full.feature_info)
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)

    def forward(self, images: torch.Tensor) -> EncoderFeatures:
        x = self.stem((images - self.mean) / self.std)
        early, late, outs = [], [], []
        for i, stage in enumerate(self.stages):
            x = stage.downsample(x)
            for j, block in enumerate(stage.blocks):
                x = block(x)
                if j == 0 and i < 3:
                    early.append(x)
            if i < 3:
                late.append(x)
            outs.append(x)
        return EncoderFeatures(early=early, late=late, stages=outs)


def load_convnext_weights(model: nn.Module, path: str | Path) -> None:
    """Load a local ImageNet checkpoint into a timm ConvNeXt (head weights are ignored).

    Accepts timm keys or the original facebookresearch keys (converted by timm's
    ``checkpoint_filter_fn``). Raises ``FileNotFoundError`` / ``ValueError`` when the file is
    missing or does not match the architecture; never downloads.
    """
    from timm.models.convnext import checkpoint_filter_fn

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"pretrained backbone weights not found: {path} (nothing is downloaded; "
                                f"pass a local .pth / .safetensors file or pretrained=None)")
    sd = checkpoint_filter_fn(read_state_dict(path), model)
    sd = {k: v for k, v in sd.items() if not k.startswith("head.")}
    try:
        missing, unexpected = model.load_state_dict(sd, strict=False)
    except RuntimeError as exc:  # shape mismatches
        raise ValueError(f"{path} does not match {type(model).__name__}: {exc}") from exc
    missing = [k for k in missing if not k.startswith("head.")]
    if missing or unexpected:
        raise ValueError(f"{path} does not match {type(model).__name__}: missing {missing[:5]} "
                         f"({len(missing)}), unexpected {list(unexpected)[:5]} ({len(unexpected)})")
    log.info("loaded ConvNeXt weights from %s", path)
