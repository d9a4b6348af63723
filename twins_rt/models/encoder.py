"""ConvNeXt encoder (timm blocks) returning early / late features of stages 1-3.

The timm model is built with ``pretrained=False`` (or through timm's own pretrained
mechanism for ``pretrained=True`` / a timm tag) and only its ``stem`` and ``stages`` are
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

from twins_rt import ops
from twins_rt._state import read_state_dict
from twins_rt.models._backends import OpsModule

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
        pretrained: ``None`` / ``False`` (random init); ``True`` (timm's default ImageNet tag for
            this ConvNeXt) or a timm tag (``"fb_in1k"`` or ``"convnext_tiny.fb_in1k"``): through timm's
            pretrained mechanism (Hugging Face hub / cache, see :func:`timm_pretrained`); a path
            (an existing file, or a name with a folder or a weights suffix): that local file.
    Inputs are RGB in [0, 1]; ImageNet normalisation happens here.
    """

    def __init__(self, timm_name: str, *, drop_path_rate: float = 0.0, pretrained: bool | str | None = None) -> None:
        super().__init__()
        if is_timm_tag(pretrained):
            full = timm_pretrained(timm_name, pretrained, drop_path_rate=drop_path_rate)
        else:
            full = timm.create_model(timm_name, pretrained=False, num_classes=0, drop_path_rate=drop_path_rate)
            if pretrained not in (None, False):
                load_convnext_weights(full, pretrained)
        self.stem = full.stem
        self.stages = full.stages
        for stage in self.stages:
            for block in stage.blocks:
                block.conv_dw = DepthwiseConv.of(block.conv_dw)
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


class DepthwiseConv(OpsModule, nn.Conv2d):
    """A ConvNeXt block's ``conv_dw`` (``nn.Conv2d(C, C, K, padding=K // 2, groups=C)``) run as
    the ``twins_rt.ops.depthwise_conv2d`` op (decision D-53), with the same parameters under the
    same names (timm checkpoints load key for key).

    The op is channels-last: the input's ``permute(0, 2, 3, 1)`` goes in and the output comes
    back as the NCHW view of the op's ``(N, H, W, C)`` result, which is what the block's next
    step, ``permute(0, 2, 3, 1)`` before its LayerNorm, reads without a copy. On the torch
    backend the two permutes cancel and the call is ``F.conv2d`` on the original tensor.
    Under autocast the inputs take the autocast dtype first, as ``conv2d``'s autocast policy
    casts them (the op itself is not on autocast's lists). On the Warp backend, which has no
    bfloat16 kernel, bfloat16 inputs are convolved in float32 and the result cast back, as
    the deformable sampling does (decision D-51).
    """

    @classmethod
    def of(cls, conv: nn.Conv2d) -> "DepthwiseConv":
        c, k = conv.in_channels, conv.kernel_size[0]
        if (conv.out_channels != c or conv.groups != c or conv.kernel_size != (k, k) or k % 2 == 0
                or conv.stride != (1, 1) or conv.padding != (k // 2, k // 2) or conv.dilation != (1, 1)
                or conv.padding_mode != "zeros"):
            raise ValueError(f"not a depthwise same-size convolution: {conv}")
        new = cls(c, c, k, padding=k // 2, groups=c, bias=conv.bias is not None, device="meta")
        new.weight = conv.weight
        new.bias = conv.bias
        return new

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        w, b = self.weight, self.bias
        if torch.is_autocast_enabled(x.device.type):
            dtype = torch.get_autocast_dtype(x.device.type)
            x, w, b = (None if t is None else _autocast_cast(t, dtype) for t in (x, w, b))
        backend = self.backend_for("depthwise_conv2d")
        dtype = x.dtype
        if dtype == torch.bfloat16 and backend == "warp":  # no bfloat16 kernel: float32, cast back (D-51's rule)
            x, w, b = (None if t is None else t.float() for t in (x, w, b))
        out = ops.depthwise_conv2d(x.permute(0, 2, 3, 1), w, b, backend=backend)
        return out.permute(0, 3, 1, 2).to(dtype)


def _autocast_cast(t: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    """Autocast's cast of an op input: floating point other than float64 takes ``dtype``."""
    return t.to(dtype) if t.is_floating_point() and t.dtype != torch.float64 else t


_WEIGHT_SUFFIXES = (".pth", ".pt", ".bin", ".safetensors", ".npz", ".ckpt")


def is_timm_tag(pretrained) -> bool:
    """``True`` or a string that names no local file: a timm pretrained tag."""
    if pretrained is True:
        return True
    if not isinstance(pretrained, str) or not pretrained:
        return False
    p = Path(pretrained)
    return not (p.exists() or "/" in pretrained or "\\" in pretrained or p.suffix.lower() in _WEIGHT_SUFFIXES)


def timm_pretrained(timm_name: str, tag: bool | str, *, drop_path_rate: float = 0.0) -> nn.Module:
    """``timm.create_model(name.tag, pretrained=True)``: the Hugging Face hub, or its cache offline.

    Offline without the file in the cache this raises ONE :class:`~twins_rt.errors.CheckpointError`
    saying what to download and where to put it.
    """
    from twins_rt.errors import CheckpointError

    if isinstance(tag, str) and "." in tag and not tag.startswith(timm_name + "."):
        raise CheckpointError(f"pretrained={tag!r}: a tag of another model; expected a tag of {timm_name} "
                              f"(one of {timm.list_pretrained(timm_name + '.*')[:4]}) or a local file path")
    name = timm_name if tag is True else (tag if tag.startswith(timm_name + ".") else f"{timm_name}.{tag}")
    try:
        cfg = timm.models.get_pretrained_cfg(name)
        problem = "" if cfg is not None else "no such tag"
    except (RuntimeError, KeyError, ValueError) as exc:
        cfg, problem = None, str(exc)
    if cfg is None:
        raise CheckpointError(f"pretrained={tag!r}: timm has no pretrained weights {name!r} ({problem}); "
                              f"available: {timm.list_pretrained(timm_name + '.*')[:8]}")
    try:
        return timm.create_model(name, pretrained=True, num_classes=0, drop_path_rate=drop_path_rate)
    except (OSError, RuntimeError, ValueError) as exc:  # LocalEntryNotFoundError / HTTP errors are OSErrors
        import os

        hub_id = getattr(cfg, "hf_hub_id", None) or f"timm/{name}"
        cache = os.environ.get("HF_HUB_CACHE") or os.path.join(
            os.environ.get("HF_HOME", os.path.join(os.path.expanduser("~"), ".cache", "huggingface")), "hub")
        raise CheckpointError(
            f"pretrained={tag!r}: timm could not get the {name} weights (offline or no access: "
            f"{type(exc).__name__}); on a machine with network run `huggingface-cli download {hub_id}` "
            f"(or open https://huggingface.co/{hub_id}) and copy its cache folder models--{hub_id.replace('/', '--')} "
            f"into {cache} here (HF_HOME / HF_HUB_CACHE move it), or pass pretrained='/path/to/model.safetensors' "
            "(a local file)") from exc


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
