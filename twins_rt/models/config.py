"""``TwinsConfig``: every setting of the TwInS model, filled by :func:`twins_rt.models.create_model`.

Defaults follow the paper (``../shared/paper/twins-paper.tex`` Sect. III) and, where the
paper is silent, RAFT-Stereo (hidden 128 at three GRU levels, motion encoder, convex
upsampling x4) and Mask2Former (hidden 256, 6 deformable pixel-decoder layers, 9 masked-
attention layers, 100 queries, 8 heads, FFN 1024 / 2048). Decoder sizes are fields so tests
can build small models.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

from twins_rt._limits import MAX_ITERS, MAX_NUM_CLASSES
from twins_rt._names import GEOMETRIES

# The one backbone table: name -> (timm model name, stage channels, blocks per stage).
# BACKBONES: the paper's four; EXTRA_BACKBONES: timm's small ones; ALL_BACKBONES: every name
# create_model builds, whose keys are the names profiles (deploy.profile.BACKBONES) and the CLI accept.
BACKBONES: dict[str, tuple[str, tuple[int, int, int, int], tuple[int, int, int, int]]] = {
    "tiny": ("convnext_tiny", (96, 192, 384, 768), (3, 3, 9, 3)),
    "small": ("convnext_small", (96, 192, 384, 768), (3, 3, 27, 3)),
    "base": ("convnext_base", (128, 256, 512, 1024), (3, 3, 27, 3)),
    "large": ("convnext_large", (192, 384, 768, 1536), (3, 3, 27, 3)),
}
# Not in the paper: timm's small ConvNeXts, for tests and CPU experiments.
EXTRA_BACKBONES: dict[str, tuple[str, tuple[int, int, int, int], tuple[int, int, int, int]]] = {
    "atto": ("convnext_atto", (40, 80, 160, 320), (2, 2, 6, 2)),
    "femto": ("convnext_femto", (48, 96, 192, 384), (2, 2, 6, 2)),
    "pico": ("convnext_pico", (64, 128, 256, 512), (2, 2, 6, 2)),
    "nano": ("convnext_nano", (80, 160, 320, 640), (2, 2, 8, 2)),
}
ALL_BACKBONES = {**BACKBONES, **EXTRA_BACKBONES}

# Parameters (M) the paper reports (Table of backbone variants) for comparison.
PAPER_PARAMS_M = {"tiny": 67.77, "small": 89.40, "base": 137.97, "large": 275.89}
PAPER_FPS = {"tiny": 22, "small": 21, "base": 20, "large": 18}

PARSINGS = ("semantic", "instance")
FUSIONS = ("cta", "ffm", "none")
CONTEXTS = ("parsing", "independent")
CORR_IMPLS = ("auto", "volume", "fused")


def _choice(name: str, value: object, options: tuple[str, ...] | dict) -> None:
    valid = sorted(options) if isinstance(options, dict) else list(options)
    if value not in valid:
        raise ValueError(f"{name} must be one of {valid}, got {value!r}")


def _positive_int(name: str, value: object, minimum: int = 1, maximum: int | None = None) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise ValueError(f"{name} must be an int >= {minimum}, got {value!r}")
    if maximum is not None and value > maximum:
        raise ValueError(f"{name} must be an int in [{minimum}, {maximum}], got {value!r}")


@dataclass
class TwinsConfig:
    """All TwInS settings. Validated on construction (``ValueError`` naming the field).

    Attributes (decisions where paper / spec are silent are marked *):
        backbone: ``tiny | small | base | large`` (paper) or ``atto | femto | pico | nano``
            (timm's small ConvNeXts, not in the paper; for tests).
        geometry: ``stereo`` (disparity, 1 channel) or ``flow`` (2 channels).
        parsing: ``semantic`` or ``instance`` (same decoder, different inference).
        num_classes: parsing classes, without the no-object class.
        backend: twins_rt.ops backend for every op call (``None`` = auto).
        pretrained: local ImageNet checkpoint of the ConvNeXt (timm or original FB keys,
            ``.pth`` / ``.safetensors``); ``None`` = random init. Nothing is downloaded.
        drop_path_rate: stochastic depth of the ConvNeXt.
        fusion: cross-task adapter ``cta``, element-wise addition ``ffm`` (S3M-Net) or ``none``.
        context: ``parsing`` (ConvNeXt features drive correlation, GRU init and context) or
            ``independent`` (RAFT-Stereo's own feature and context encoders, the baseline).
        hidden_dim: GRU hidden / context width at each of the 3 levels (RAFT-Stereo: 128).
        align_groups: * GroupNorm groups of the Conv1x1-GN-ReLU alignment (8).
        corr_levels, corr_radius: correlation pyramid levels (3) and lookup radius (4).
        corr_impl: ``auto`` (flow -> fused; stereo -> volume unless it exceeds
            ``corr_memory_budget_mb``), ``volume`` or ``fused``.
        corr_memory_budget_mb: * largest volume + pyramid (MiB) the stereo path materialises.
        corr_fp32: * run the correlation in float32 under autocast (RAFT-Stereo does so).
        cta_stages: stages the adapter fuses: 4 (the spec: stages 1-4; stage 4 attends to
            the stride-16 hidden state pooled x2; the paper's Table VII counts fit it, see
            docs/params.md) or 3 (the ablation: stage 4 passes through).
        cta_heads: * heads of the adapter's linear attentions (1 = the paper's formula).
        cta_mlp_ratio: * MLP expansion in the adapter (4).
        cta_fp32: * run the adapter's linear attentions in float32 under autocast (the fp16
            normaliser overflows in the torch reference; see ``adapter.py``).
        pixel_decoder_layers, decoder_layers, decoder_dim, num_queries, decoder_heads,
        pixel_decoder_ffn, decoder_ffn, deform_points: Mask2Former sizes.
        uncertainty_k: * number of iterative predictions the uncertainty head reads (the
            first layer's weight is ``(O, K(K-1)/2 * D)``, so K is fixed at build time; a
            forward with another ``iters`` uses ``K`` evenly spaced iterations).
        uncertainty_hidden: width of the uncertainty MLP.
        uncertainty_scale: * predictions are divided by this (pixels) before the squared
            differences, keeping the first layer's input O(1).
        sigma_floor: * sigma = softplus(x) + sigma_floor (pixels).
        uncertainty_detach: * the uncertainty head reads detached predictions, so its loss
            trains the head only and cannot move the correspondences.
        instance_topk: detections kept per image by instance inference (Mask2Former: 100).
        thing_classes: classes instance inference may return (``None`` = all).
    """

    backbone: str = "tiny"
    geometry: str = "stereo"
    parsing: str = "semantic"
    num_classes: int = 19
    backend: str | None = None
    pretrained: str | None = None
    drop_path_rate: float = 0.0
    fusion: str = "cta"
    context: str = "parsing"
    hidden_dim: int = 128
    align_groups: int = 8
    corr_levels: int = 3
    corr_radius: int = 4
    corr_impl: str = "auto"
    corr_memory_budget_mb: float = 1024.0
    corr_fp32: bool = True
    cta_stages: int = 4
    cta_heads: int = 1
    cta_mlp_ratio: float = 4.0
    cta_fp32: bool = True
    pixel_decoder_layers: int = 6
    decoder_layers: int = 9
    decoder_dim: int = 256
    num_queries: int = 100
    decoder_heads: int = 8
    pixel_decoder_ffn: int = 1024
    decoder_ffn: int = 2048
    deform_points: int = 4
    uncertainty_k: int = 12
    uncertainty_hidden: int = 64
    uncertainty_scale: float = 4.0
    sigma_floor: float = 1e-2
    uncertainty_detach: bool = True
    instance_topk: int = 100
    thing_classes: tuple[int, ...] | None = None

    def __post_init__(self) -> None:
        _choice("backbone", self.backbone, ALL_BACKBONES)
        _choice("geometry", self.geometry, GEOMETRIES)
        _choice("parsing", self.parsing, PARSINGS)
        _choice("fusion", self.fusion, FUSIONS)
        _choice("context", self.context, CONTEXTS)
        _choice("corr_impl", self.corr_impl, CORR_IMPLS)
        if self.backend is not None:
            from twins_rt.ops import BACKENDS

            _choice("backend", self.backend, BACKENDS)
        # upper bounds (decision D-48): far above any model, so a tampered export or a typo is one
        # line, not a (64, 9000000, 1, 1) convolution built before a shape check refuses it
        _positive_int("num_classes", self.num_classes, maximum=MAX_NUM_CLASSES)
        _positive_int("hidden_dim", self.hidden_dim, maximum=4096)
        _positive_int("corr_levels", self.corr_levels, maximum=8)
        _positive_int("corr_radius", self.corr_radius, minimum=0, maximum=32)
        _positive_int("pixel_decoder_layers", self.pixel_decoder_layers, minimum=0, maximum=64)
        _positive_int("decoder_layers", self.decoder_layers, minimum=0, maximum=64)
        _positive_int("num_queries", self.num_queries, maximum=4096)
        _positive_int("uncertainty_k", self.uncertainty_k, minimum=2, maximum=MAX_ITERS)
        _positive_int("instance_topk", self.instance_topk)
        if self.cta_stages not in (3, 4):
            raise ValueError(f"cta_stages must be 3 or 4, got {self.cta_stages!r}")
        if self.hidden_dim % self.align_groups:
            raise ValueError(f"hidden_dim ({self.hidden_dim}) must be divisible by align_groups ({self.align_groups})")
        if self.decoder_dim % self.decoder_heads or self.decoder_dim % 32:
            raise ValueError(f"decoder_dim ({self.decoder_dim}) must be divisible by decoder_heads "
                             f"({self.decoder_heads}) and by 32 (GroupNorm groups)")
        if not self.sigma_floor > 0:
            raise ValueError(f"sigma_floor must be > 0, got {self.sigma_floor!r}")
        if not self.uncertainty_scale > 0:
            raise ValueError(f"uncertainty_scale must be > 0, got {self.uncertainty_scale!r}")
        if not self.corr_memory_budget_mb > 0:
            raise ValueError(f"corr_memory_budget_mb must be > 0, got {self.corr_memory_budget_mb!r}")
        if self.thing_classes is not None:
            self.thing_classes = tuple(int(c) for c in self.thing_classes)
            bad = [c for c in self.thing_classes if not 0 <= c < self.num_classes]
            if bad:
                raise ValueError(f"thing_classes must lie in [0, {self.num_classes}), got {bad}")

    @property
    def stage_dims(self) -> tuple[int, int, int, int]:
        return ALL_BACKBONES[self.backbone][1]

    @property
    def timm_name(self) -> str:
        return ALL_BACKBONES[self.backbone][0]

    @property
    def geometry_dim(self) -> int:
        return 1 if self.geometry == "stereo" else 2

    @classmethod
    def field_names(cls) -> tuple[str, ...]:
        return tuple(f.name for f in fields(cls))
