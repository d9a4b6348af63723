"""The TwInS model: shared ConvNeXt, geometric vision stream, cross-task adapter, Mask2Former, uncertainty.

``forward(target, source, iters=12)`` returns (contract: ``../shared/spec/model.md``)::

    geometry      list of `iters` (B, D, H, W): disparity >= 0 (D = 1) or flow (D = 2), full res
    uncertainty   (B, 1, H, W) sigma > 0 (pixels, Laplace scale)
    pred_logits   (B, Q, num_classes + 1)
    pred_masks    (B, Q, H/4, W/4) mask logits
    aux_outputs   list of {"pred_logits", "pred_masks"} from the earlier decoder layers (training);
                  empty in eval mode, which computes only what inference reads (mask2former.py)

Data flow (``context="parsing"``, the paper's model): target and source go through the
ConvNeXt as one batch; stage-1 outputs of both build the correlation; early features of
the target's stages 1-3 initialise the three GRU levels (``tanh(GN(Conv1x1(.)))``, see
:func:`hidden_init`), aligned late ones (Eq. 2, ``ReLU(GN(Conv1x1(.)))``) are the context;
after the last iteration the final hidden states are fused into the target's stage
features (CTA / FFM / none) that feed Mask2Former. With ``context="independent"``
(RAFT-Stereo's baseline) the correlation comes from RAFT-Stereo's feature encoder and GRU
init / context from its context encoder, and the ConvNeXt sees the target only.
Parsing is predicted for the target image.
"""

from __future__ import annotations

from collections.abc import Mapping
from types import MappingProxyType

import torch
from torch import nn

from twins_rt._limits import MIN_ITERS
from twins_rt.models.adapter import CTAStage, Fusion
from twins_rt.models.config import TwinsConfig
from twins_rt.models.corr import CorrBlock
from twins_rt.models.encoder import ConvNeXtEncoder, DepthwiseConv
from twins_rt.models.extractor import ContextEncoder, ConvAlign, FeatureEncoder
from twins_rt.models.mask2former import MaskedTransformerDecoder, MSDeformAttn, PixelDecoder, postprocess_outputs
from twins_rt.models.refinement import IterativeRefinement, shallow_copy
from twins_rt.models.uncertainty import UncertaintyHead

# Every module that calls twins_rt.ops: OpsModules, whose per-op table set_backend / set_op_backends write
OPS_MODULES = (CorrBlock, CTAStage, UncertaintyHead, MSDeformAttn, DepthwiseConv)


def hidden_init(align: ConvAlign, early: torch.Tensor) -> torch.Tensor:
    """Initial GRU hidden state from an early feature: ``tanh(GroupNorm(Conv1x1(F_i^e)))``.

    Eq. 2 aligns early and late features with ``ReLU(GroupNorm(Conv1x1(.)))``; the paper does
    not say how the aligned early feature becomes a hidden state. RAFT-Stereo, whose GRUs these
    are, initialises them with ``net = tanh(x)`` on its context encoder's output (no ReLU) and
    applies ``relu`` to the context half only, so the state starts anywhere in (-1, 1), the range
    the ConvGRU keeps it in. ``tanh(ReLU(.))`` (this model's earlier choice) starts every state in
    [0, 1): half of that range is unreachable at initialisation and the GRU has to learn its way
    out. Decision D-10: the hidden path uses the alignment's Conv1x1 and GroupNorm and replaces its
    ReLU by tanh (RAFT-Stereo's hidden activation); the context path keeps Eq. 2's ReLU. The
    parameters are the same ``align_early.{i}.0`` (conv) / ``.1`` (GroupNorm), so old state
    dicts load unchanged (their hidden states differ wherever GroupNorm's output is negative).
    """
    conv, norm = align[0], align[1]
    return torch.tanh(norm(conv(early)))


class TwinsModel(nn.Module):
    """Build with :func:`twins_rt.create_model` or ``TwinsModel(TwinsConfig(...))``."""

    def __init__(self, config: TwinsConfig) -> None:
        super().__init__()
        self.config = cfg = config
        dims = cfg.stage_dims
        hd = cfg.hidden_dim
        self.encoder = ConvNeXtEncoder(cfg.timm_name, drop_path_rate=cfg.drop_path_rate, pretrained=cfg.pretrained)
        if cfg.context == "parsing":
            self.align_early = nn.ModuleList(ConvAlign(d, hd, cfg.align_groups) for d in dims[:3])
            self.align_late = nn.ModuleList(ConvAlign(d, hd, cfg.align_groups) for d in dims[:3])
        else:
            self.feature_encoder = FeatureEncoder(256)
            self.context_encoder = ContextEncoder(hd)
        corr = CorrBlock(mode=cfg.geometry, num_levels=cfg.corr_levels, radius=cfg.corr_radius, impl=cfg.corr_impl,
                         memory_budget_mb=cfg.corr_memory_budget_mb, fp32=cfg.corr_fp32)
        self.refinement = IterativeRefinement(mode=cfg.geometry, hidden_dim=hd, corr=corr)
        self.fusion = Fusion(cfg.fusion, dims, hd, stages=cfg.cta_stages, heads=cfg.cta_heads,
                             mlp_ratio=cfg.cta_mlp_ratio, groups=cfg.align_groups, fp32=cfg.cta_fp32)
        self.pixel_decoder = PixelDecoder(dims, dim=cfg.decoder_dim, layers=cfg.pixel_decoder_layers,
                                          ffn=cfg.pixel_decoder_ffn, heads=cfg.decoder_heads,
                                          points=cfg.deform_points, mask_dim=cfg.decoder_dim)
        self.decoder = MaskedTransformerDecoder(cfg.num_classes, dim=cfg.decoder_dim, layers=cfg.decoder_layers,
                                                queries=cfg.num_queries, heads=cfg.decoder_heads,
                                                ffn=cfg.decoder_ffn, mask_dim=cfg.decoder_dim)
        self.uncertainty = UncertaintyHead(k=cfg.uncertainty_k, state_dim=cfg.geometry_dim,
                                           hidden=cfg.uncertainty_hidden, scale=cfg.uncertainty_scale,
                                           floor=cfg.sigma_floor, detach=cfg.uncertainty_detach)
        self.set_backend(cfg.backend)

    # ------------------------------------------------------------------ backends
    @property
    def backend(self) -> str | None:
        return self.config.backend

    def set_backend(self, name: str | None) -> "TwinsModel":
        """Every twins_rt.ops call inside the model that the backend ``name`` implements uses it
        from now on; the others, and all with ``None``, choose automatically.

        Writes the same per-op table as :meth:`set_op_backends` (see ``models/_backends.py``)."""
        from twins_rt.ops import BACKENDS
        from twins_rt.ops._registry import every_op_on

        if name is not None and name not in BACKENDS:
            raise ValueError(f"backend must be one of {sorted(BACKENDS)} or None, got {name!r}")
        self.config.backend = name
        self._write_backends(every_op_on(name) if name is not None else {})
        return self

    def set_op_backends(self, choices: dict[str, str]) -> "TwinsModel":
        """Per-op choices (a deployment profile's ``[backends]``: op -> ``auto`` | backend name),
        strict like ``set_backend``; ops not named, or ``auto``, choose automatically. Replaces
        any earlier ``set_backend`` / ``set_op_backends`` (``config.backend`` becomes None)."""
        from twins_rt.ops._registry import check_op_choices

        table = check_op_choices(choices, "set_op_backends")
        self.config.backend = None
        self._write_backends(table)
        return self

    @property
    def op_backends(self) -> dict[str, str]:
        """The per-op table every op call inside the model reads (absent op = auto)."""
        return dict(next((m.backends for m in self.modules() if isinstance(m, OPS_MODULES)), {}))

    def _write_backends(self, table: dict[str, str]) -> None:
        for module in self.modules():
            if isinstance(module, OPS_MODULES):
                module.backends = dict(table)

    # ------------------------------------------------------------------ forward
    def _check_inputs(self, target: torch.Tensor, source: torch.Tensor, iters: int) -> None:
        for name, t in (("target", target), ("source", source)):
            if not isinstance(t, torch.Tensor):
                raise TypeError(f"{name} must be a torch.Tensor, got {type(t).__name__}")
            if t.dim() != 4 or t.shape[1] != 3:
                raise ValueError(f"{name} must be (B, 3, H, W) RGB, got shape {tuple(t.shape)}")
        if target.shape != source.shape:
            raise ValueError(f"target and source must have the same shape, got {tuple(target.shape)} "
                             f"and {tuple(source.shape)}")
        h, w = target.shape[-2:]
        if h % 32 or w % 32:
            raise ValueError(f"H and W must be multiples of 32, got {h}x{w} (pad or resize the images)")
        if isinstance(iters, bool) or not isinstance(iters, int) or iters < MIN_ITERS:
            raise ValueError(f"iters must be an int >= {MIN_ITERS} (the uncertainty head compares iterations), got {iters!r}")

    def forward(self, target: torch.Tensor, source: torch.Tensor, iters: int = 12) -> dict:
        self._check_inputs(target, source, iters)
        f1, f2, hidden, context, stages = self._regions.get("encode", self.encode)(target, source)
        preds, hidden = self.refinement(f1, f2, hidden, context, iters)
        return self._regions.get("decode", self.decode)(stages, hidden, preds)

    def encode(self, target: torch.Tensor, source: torch.Tensor) -> tuple:
        """Encoders: ``(f1, f2, hidden, context, stages)`` for the refinement and the heads."""
        cfg = self.config
        b = target.shape[0]
        if cfg.context == "parsing":
            feats = self.encoder(torch.cat([target, source], 0))
            f1, f2 = feats.late[0][:b], feats.late[0][b:]
            hidden = [hidden_init(a, e[:b]) for a, e in zip(self.align_early, feats.early)]
            context = [a(l[:b]) for a, l in zip(self.align_late, feats.late)]
            return f1, f2, hidden, context, [s[:b] for s in feats.stages]
        feats = self.encoder(target)
        fmaps = self.feature_encoder(torch.cat([target, source], 0))
        hidden, context = self.context_encoder(target)
        return fmaps[:b], fmaps[b:], hidden, context, feats.stages

    def decode(self, stages: list[torch.Tensor], hidden: list[torch.Tensor], preds: list[torch.Tensor]) -> dict:
        """Fusion, Mask2Former and the uncertainty head: the output dict."""
        fused = self.fusion(stages, hidden)
        mask_features, multi_scale = self.pixel_decoder(fused)
        out = self.decoder(multi_scale, mask_features)
        out["geometry"] = preds
        out["uncertainty"] = self.uncertainty(preds)
        return out

    # ------------------------------------------------------------------ compiled regions
    #: compiled ``encode`` / ``decode`` of a :meth:`with_compiled_regions` copy (absent: eager)
    _regions: Mapping = MappingProxyType({})

    def __reduce_ex__(self, protocol):
        # copy.deepcopy and pickle go through here: the compiled regions are bound to this copy,
        # so a deep copy would run the old copy's regions on the new one's loop (mixed weights)
        if self._regions:
            raise TypeError("a with_compiled_regions copy cannot be deep-copied or pickled: copy the original "
                            "model and call with_compiled_regions on the copy")
        return super().__reduce_ex__(protocol)

    def with_compiled_regions(self, **compile_kwargs) -> "TwinsModel":
        """A copy that shares this model's parameters and submodules and runs three compiled
        regions: :meth:`encode`, one refinement iteration
        (:meth:`~twins_rt.models.refinement.IterativeRefinement.step`, compiled once and called
        ``iters`` times) and :meth:`decode`; input checks and the loop itself stay eager.
        ``compile_kwargs`` go to each ``torch.compile``. This model stays uncompiled.

        The copy shares everything but its own submodule table and compiled regions: the
        parameters and buffers, every submodule (so ``.train()`` / ``.eval()``, ``.to()`` and
        hooks on the copy's submodules act on the original's), ``config`` and the correlation
        state. Deep copies and pickles of the copy are refused (copy the original instead).

        Against ``torch.compile(model)``, which unrolls the ``iters`` iterations into one
        graph, inductor sees each iteration once: compile time falls with the iteration count
        (Tiny 128x64, 12 iterations, on the 2-core CPU machine: see
        ``benchmarks/results/cpu-2026-12-16-compile-regions``); fusion across a region's edge
        is what it gives up."""
        twin = shallow_copy(self)
        twin._modules["refinement"] = self.refinement.with_compiled_step(**compile_kwargs)
        twin._regions = {"encode": torch.compile(twin.encode, **compile_kwargs),
                         "decode": torch.compile(twin.decode, **compile_kwargs)}
        return twin

    # ------------------------------------------------------------------ inference
    @torch.no_grad()
    def postprocess(self, out: dict, image_size: tuple[int, int] | None = None) -> dict:
        """Mask2Former inference at full resolution (``image_size`` defaults to 4x the mask size).

        semantic: ``{"semantic": (B, H, W) int64}``; instance:
        ``{"instances": [{"masks": (N, H, W) bool, "labels": (N,) int64, "scores": (N,)}] per image}``.
        """
        return postprocess_outputs(self.config, out, image_size)
