"""Mask2Former in pure PyTorch: MSDeformAttn pixel decoder, masked-attention decoder, inference.

Follows facebookresearch/Mask2Former (``MSDeformAttnPixelDecoder``,
``MultiScaleMaskedTransformerDecoder``, ``semantic_inference`` / ``instance_inference``):

- Pixel decoder: input projections Conv1x1 + GN(32) of strides 8/16/32, sine positions +
  level embeddings, ``pixel_decoder_layers`` deformable-attention encoder layers (8 heads,
  4 points per level, FFN 1024, post-norm), then an FPN step adding the stride-4 features
  (lateral Conv1x1 + GN, output Conv3x3 + GN + ReLU) and a Conv1x1 to the mask features.
  Deformable sampling is the ``twins_rt.ops.ms_deform_attn`` op (decision D-51): its
  reference is ``grid_sample(align_corners=False, padding_mode="zeros")`` per level
  (``ms_deform_attn_core_pytorch``), its Warp backend a kernel.
- Transformer decoder: learnable query features + query positions, ``decoder_layers``
  layers of masked cross-attention -> self-attention -> FFN (2048), round robin over the
  strides 32, 16, 8; predictions (class + mask) before the first layer and after each layer:
  the last is the output, the others are ``aux_outputs`` for deep supervision. In eval mode
  (decision: inference needs only the last layer) ``aux_outputs`` is empty and each layer's
  attention mask is computed at its own size from mask features resized once per forward
  (``MaskedTransformerDecoder._heads``); ``inference_shortcut = False`` restores the training path.
- Dropout is 0 everywhere (Mask2Former's setting).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from twins_rt import ops
from twins_rt.models._backends import OpsModule


class PositionEmbeddingSine(nn.Module):
    """DETR's normalised sine position embedding, ``2 * num_pos_feats`` channels."""

    def __init__(self, num_pos_feats: int, temperature: float = 10000.0) -> None:
        super().__init__()
        self.num_pos_feats, self.temperature, self.scale = num_pos_feats, temperature, 2 * math.pi

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, _, h, w = x.shape
        ones = torch.ones(b, h, w, device=x.device, dtype=torch.float32)
        y = ones.cumsum(1)
        xx = ones.cumsum(2)
        eps = 1e-6
        y = y / (y[:, -1:, :] + eps) * self.scale
        xx = xx / (xx[:, :, -1:] + eps) * self.scale
        dim_t = torch.arange(self.num_pos_feats, device=x.device, dtype=torch.float32)
        dim_t = self.temperature ** (2 * torch.div(dim_t, 2, rounding_mode="floor") / self.num_pos_feats)
        px = xx[:, :, :, None] / dim_t
        py = y[:, :, :, None] / dim_t
        px = torch.stack((px[..., 0::2].sin(), px[..., 1::2].cos()), dim=4).flatten(3)
        py = torch.stack((py[..., 0::2].sin(), py[..., 1::2].cos()), dim=4).flatten(3)
        return torch.cat((py, px), dim=3).permute(0, 3, 1, 2).to(x.dtype)


class MSDeformAttn(OpsModule, nn.Module):
    """Multi-scale deformable attention; the sampling runs as ``twins_rt.ops.ms_deform_attn``."""

    def __init__(self, dim: int = 256, levels: int = 3, heads: int = 8, points: int = 4) -> None:
        super().__init__()
        self.dim, self.levels, self.heads, self.points = dim, levels, heads, points
        self.sampling_offsets = nn.Linear(dim, heads * levels * points * 2)
        self.attention_weights = nn.Linear(dim, heads * levels * points)
        self.value_proj = nn.Linear(dim, dim)
        self.output_proj = nn.Linear(dim, dim)
        self._reset_parameters()

    def _reset_parameters(self) -> None:
        nn.init.constant_(self.sampling_offsets.weight, 0.0)
        thetas = torch.arange(self.heads, dtype=torch.float32) * (2.0 * math.pi / self.heads)
        grid = torch.stack([thetas.cos(), thetas.sin()], -1)
        grid = (grid / grid.abs().max(-1, keepdim=True)[0]).view(self.heads, 1, 1, 2)
        grid = grid.repeat(1, self.levels, self.points, 1)
        for i in range(self.points):
            grid[:, :, i, :] *= i + 1
        with torch.no_grad():
            self.sampling_offsets.bias.copy_(grid.view(-1))
        nn.init.constant_(self.attention_weights.weight, 0.0)
        nn.init.constant_(self.attention_weights.bias, 0.0)
        for lin in (self.value_proj, self.output_proj):
            nn.init.xavier_uniform_(lin.weight)
            nn.init.constant_(lin.bias, 0.0)

    def forward(self, query: torch.Tensor, reference: torch.Tensor, src: torch.Tensor,
                shapes: list[tuple[int, int]]) -> torch.Tensor:
        n, lq, _ = query.shape
        value = self.value_proj(src).view(n, src.shape[1], self.heads, self.dim // self.heads)
        off = self.sampling_offsets(query).view(n, lq, self.heads, self.levels, self.points, 2)
        attn = self.attention_weights(query).view(n, lq, self.heads, self.levels * self.points)
        attn = attn.softmax(-1).view(n, lq, self.heads, self.levels, self.points)
        # (levels, 2) of (w, h) built with on-device fills: no host-to-device copy, so the
        # forward stays capturable in a CUDA graph
        norm = torch.stack([torch.stack((off.new_full((), float(w)), off.new_full((), float(h))))
                            for h, w in shapes])
        loc = reference[:, :, None, :, None, :] + off / norm[None, None, None, :, None, :]
        # the positions go in as they are where the op takes them (the values' dtype, or float32
        # beside half-precision values: its reference then rounds them to the values' dtype, as
        # this module did before it called the op, so the torch path computes what it did).
        # Decision: on the Warp backend, which has no bfloat16 kernel (none of the runtime's
        # kernels does), bfloat16 values are sampled in float32 and the result cast back
        backend = self.backend_for("ms_deform_attn")
        dtype = value.dtype
        if dtype == torch.bfloat16 and backend == "warp":
            value = value.float()
        if loc.dtype not in (value.dtype, torch.float32):
            loc = loc.to(value.dtype)
        sampled = ops.ms_deform_attn(value, loc, attn.to(value.dtype), shapes=tuple(shapes), backend=backend)
        return self.output_proj(sampled.to(dtype))


class DeformEncoderLayer(nn.Module):
    def __init__(self, dim: int, ffn: int, levels: int, heads: int, points: int) -> None:
        super().__init__()
        self.attn = MSDeformAttn(dim, levels, heads, points)
        self.norm1, self.norm2 = nn.LayerNorm(dim), nn.LayerNorm(dim)
        self.ffn = nn.Sequential(nn.Linear(dim, ffn), nn.ReLU(inplace=True), nn.Linear(ffn, dim))

    def forward(self, src, pos, reference, shapes):
        src = self.norm1(src + self.attn(src + pos, reference, src, shapes))
        return self.norm2(src + self.ffn(src))


def _reference_points(shapes: list[tuple[int, int]], levels: int, device, dtype) -> torch.Tensor:
    refs = []
    for h, w in shapes:
        ry, rx = torch.meshgrid(torch.linspace(0.5, h - 0.5, h, device=device, dtype=dtype) / h,
                                torch.linspace(0.5, w - 0.5, w, device=device, dtype=dtype) / w, indexing="ij")
        refs.append(torch.stack((rx.reshape(-1), ry.reshape(-1)), -1))
    ref = torch.cat(refs, 0)  # (S, 2); valid ratios are 1 (no padding)
    return ref[None, :, None, :].expand(1, -1, levels, -1)


def _gn(dim: int) -> nn.GroupNorm:
    return nn.GroupNorm(32, dim)


class PixelDecoder(nn.Module):
    """MSDeformAttnPixelDecoder over strides 8/16/32 + FPN to stride 4."""

    def __init__(self, in_dims: tuple[int, int, int, int], *, dim: int = 256, layers: int = 6, ffn: int = 1024,
                 heads: int = 8, points: int = 4, mask_dim: int = 256) -> None:
        super().__init__()
        self.levels = 3
        # order: stride 32, 16, 8 (Mask2Former's, lowest resolution first)
        self.input_proj = nn.ModuleList(nn.Sequential(nn.Conv2d(c, dim, 1), _gn(dim)) for c in in_dims[1:][::-1])
        for proj in self.input_proj:
            nn.init.xavier_uniform_(proj[0].weight, gain=1)
            nn.init.constant_(proj[0].bias, 0)
        self.pe = PositionEmbeddingSine(dim // 2)
        self.level_embed = nn.Parameter(torch.empty(self.levels, dim))
        nn.init.normal_(self.level_embed)
        self.layers = nn.ModuleList(DeformEncoderLayer(dim, ffn, self.levels, heads, points) for _ in range(layers))
        self.lateral = nn.Sequential(nn.Conv2d(in_dims[0], dim, 1, bias=False), _gn(dim))
        self.output = nn.Sequential(nn.Conv2d(dim, dim, 3, padding=1, bias=False), _gn(dim), nn.ReLU(inplace=True))
        self.mask_features = nn.Conv2d(dim, mask_dim, 1)
        for conv in (self.lateral[0], self.output[0], self.mask_features):
            nn.init.kaiming_uniform_(conv.weight, a=1)
            if conv.bias is not None:
                nn.init.constant_(conv.bias, 0)

    def forward(self, feats: list[torch.Tensor]) -> tuple[torch.Tensor, list[torch.Tensor]]:
        """feats: stage features at strides 4, 8, 16, 32 -> (mask features at stride 4, [s32, s16, s8])."""
        xs = feats[1:][::-1]
        srcs, pos, shapes = [], [], []
        for i, (x, proj) in enumerate(zip(xs, self.input_proj)):
            s = proj(x)
            shapes.append((s.shape[2], s.shape[3]))
            srcs.append(s.flatten(2).transpose(1, 2))
            pos.append(self.pe(s).flatten(2).transpose(1, 2) + self.level_embed[i].view(1, 1, -1).to(s.dtype))
        src, p = torch.cat(srcs, 1), torch.cat(pos, 1)
        ref = _reference_points(shapes, self.levels, src.device, src.dtype).expand(src.shape[0], -1, -1, -1)
        for layer in self.layers:
            src = layer(src, p, ref, shapes)
        b = src.shape[0]
        outs = [t.transpose(1, 2).reshape(b, -1, h, w) for t, (h, w) in zip(src.split([h * w for h, w in shapes], 1), shapes)]
        lat = self.lateral(feats[0])
        y = self.output(lat + F.interpolate(outs[-1], size=lat.shape[-2:], mode="bilinear", align_corners=False))
        return self.mask_features(y), outs


class _CrossAttn(nn.Module):
    def __init__(self, dim: int, heads: int) -> None:
        super().__init__()
        self.attn = nn.MultiheadAttention(dim, heads, batch_first=True)
        self.norm = nn.LayerNorm(dim)

    def forward(self, tgt, memory, mask, pos, query_pos):
        out = self.attn(tgt + query_pos, memory + pos, memory, attn_mask=mask, need_weights=False)[0]
        return self.norm(tgt + out)


class _SelfAttn(nn.Module):
    def __init__(self, dim: int, heads: int) -> None:
        super().__init__()
        self.attn = nn.MultiheadAttention(dim, heads, batch_first=True)
        self.norm = nn.LayerNorm(dim)

    def forward(self, tgt, query_pos):
        q = tgt + query_pos
        return self.norm(tgt + self.attn(q, q, tgt, need_weights=False)[0])


class _FFN(nn.Module):
    def __init__(self, dim: int, ffn: int) -> None:
        super().__init__()
        self.net = nn.Sequential(nn.Linear(dim, ffn), nn.ReLU(inplace=True), nn.Linear(ffn, dim))
        self.norm = nn.LayerNorm(dim)

    def forward(self, tgt):
        return self.norm(tgt + self.net(tgt))


class MaskedTransformerDecoder(nn.Module):
    """Mask2Former's MultiScaleMaskedTransformerDecoder (post-norm)."""

    def __init__(self, num_classes: int, *, dim: int = 256, layers: int = 9, queries: int = 100, heads: int = 8,
                 ffn: int = 2048, mask_dim: int = 256) -> None:
        super().__init__()
        self.heads, self.levels = heads, 3
        self.pe = PositionEmbeddingSine(dim // 2)
        self.cross = nn.ModuleList(_CrossAttn(dim, heads) for _ in range(layers))
        self.self_attn = nn.ModuleList(_SelfAttn(dim, heads) for _ in range(layers))
        self.ffn = nn.ModuleList(_FFN(dim, ffn) for _ in range(layers))
        for mod in (*self.cross, *self.self_attn, *self.ffn):
            for prm in mod.parameters():
                if prm.dim() > 1:
                    nn.init.xavier_uniform_(prm)
        self.norm = nn.LayerNorm(dim)
        self.query_feat = nn.Embedding(queries, dim)
        self.query_embed = nn.Embedding(queries, dim)
        self.level_embed = nn.Embedding(self.levels, dim)
        self.class_embed = nn.Linear(dim, num_classes + 1)
        self.mask_embed = nn.Sequential(nn.Linear(dim, dim), nn.ReLU(inplace=True), nn.Linear(dim, dim),
                                        nn.ReLU(inplace=True), nn.Linear(dim, mask_dim))
        # eval mode: attention masks from pre-resized mask features, no aux outputs (see _heads)
        self.inference_shortcut = True

    def _heads(self, output, mask_features, size, *, pooled=None, want_masks=True, want_attn=True):
        """Class logits, mask logits at the mask features' resolution (``want_masks``) and the
        next layer's attention mask at ``size`` (``want_attn``). With ``pooled`` (inference:
        the mask features bilinearly resized to each attention size once per forward) the
        attention logits come from ``mask_embed`` and those resized features directly:
        bilinear resizing is linear per channel, so ``resize(e . F) = e . resize(F)`` up to
        float rounding, at 1/4 to 1/64 of the pixels and without the 1/4-resolution masks
        of the layers whose masks nobody reads."""
        dec = self.norm(output)
        logits = self.class_embed(dec)
        emb = self.mask_embed(dec)
        masks = torch.einsum("bqc,bchw->bqhw", emb, mask_features) if want_masks else None
        attn = None
        if want_attn:
            if pooled is not None:
                attn = torch.einsum("bqc,bchw->bqhw", emb, pooled[tuple(size)])
            else:
                attn = F.interpolate(masks, size=size, mode="bilinear", align_corners=False)
            attn = (attn.sigmoid().flatten(2).unsqueeze(1).repeat(1, self.heads, 1, 1).flatten(0, 1) < 0.5).detach()
        return logits, masks, attn

    def forward(self, multi_scale: list[torch.Tensor], mask_features: torch.Tensor) -> dict:
        b = mask_features.shape[0]
        src, pos, sizes = [], [], []
        for i, x in enumerate(multi_scale):
            sizes.append(x.shape[-2:])
            pos.append(self.pe(x).flatten(2).transpose(1, 2))
            src.append(x.flatten(2).transpose(1, 2) + self.level_embed.weight[i].view(1, 1, -1).to(x.dtype))
        # Inference (eval mode, ``inference_shortcut``) returns no aux_outputs: only the last
        # layer's masks are computed at the mask features' resolution (see _heads).
        short = self.inference_shortcut and not self.training
        pooled = None
        if short:
            pooled = {tuple(sz): F.interpolate(mask_features, size=sz, mode="bilinear", align_corners=False)
                      for sz in sizes}
        last = len(self.cross) - 1
        query_pos = self.query_embed.weight.unsqueeze(0).expand(b, -1, -1)
        output = self.query_feat.weight.unsqueeze(0).expand(b, -1, -1)
        logits, masks, attn = self._heads(output, mask_features, sizes[0], pooled=pooled, want_masks=not short)
        all_logits, all_masks = [logits], [masks]
        for i in range(len(self.cross)):
            lvl = i % self.levels
            # a query whose mask blocks every position attends everywhere (Mask2Former); written
            # without nonzero() so the forward never waits for the GPU (CUDA-graph capturable)
            attn = attn & ~attn.all(-1, keepdim=True)
            output = self.cross[i](output, src[lvl], attn, pos[lvl], query_pos)
            output = self.self_attn[i](output, query_pos)
            output = self.ffn[i](output)
            logits, masks, attn = self._heads(output, mask_features, sizes[(i + 1) % self.levels], pooled=pooled,
                                              want_masks=not short or i == last, want_attn=not short or i < last)
            all_logits.append(logits)
            all_masks.append(masks)
        if short:
            return {"pred_logits": all_logits[-1], "pred_masks": all_masks[-1], "aux_outputs": []}
        return {
            "pred_logits": all_logits[-1],
            "pred_masks": all_masks[-1],
            "aux_outputs": [{"pred_logits": a, "pred_masks": m} for a, m in zip(all_logits[:-1], all_masks[:-1])],
        }


# ---------------------------------------------------------------- inference
def postprocess_outputs(config, out: dict, image_size: tuple[int, int] | None = None) -> dict:
    """``TwinsModel.postprocess`` from the model's configuration alone (``parsing``,
    ``instance_topk``, ``thing_classes``): Mask2Former inference at ``image_size`` (default 4x the
    mask size). semantic: ``{"semantic": (B, H, W) int64}``; instance: ``{"instances": [...]}``."""
    logits, masks = out["pred_logits"], out["pred_masks"]
    size = tuple(image_size) if image_size is not None else (masks.shape[-2] * 4, masks.shape[-1] * 4)
    if config.parsing == "semantic":
        return {"semantic": semantic_inference(logits, masks, size)}
    return {"instances": instance_inference(logits, masks, size, topk=config.instance_topk,
                                            thing_classes=config.thing_classes)}


def semantic_inference(pred_logits: torch.Tensor, pred_masks: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """Mask2Former semantic inference: argmax_c sum_q softmax(cls)[q, c] * sigmoid(mask)[q] -> (B, H, W) int64."""
    masks = F.interpolate(pred_masks.float(), size=size, mode="bilinear", align_corners=False).sigmoid()
    cls = pred_logits.float().softmax(-1)[..., :-1]
    return torch.einsum("bqc,bqhw->bchw", cls, masks).argmax(1)


def instance_inference(pred_logits: torch.Tensor, pred_masks: torch.Tensor, size: tuple[int, int], *,
                       topk: int = 100, thing_classes: tuple[int, ...] | None = None) -> list[dict[str, torch.Tensor]]:
    """Mask2Former instance inference: top-k (query, class) pairs, score = class prob x mask score."""
    results = []
    b, q, k1 = pred_logits.shape
    k = k1 - 1
    for i in range(b):
        scores = pred_logits[i].float().softmax(-1)[:, :-1]
        labels = torch.arange(k, device=scores.device).unsqueeze(0).repeat(q, 1).flatten(0, 1)
        s, idx = scores.flatten(0, 1).topk(min(topk, q * k), sorted=False)
        lab = labels[idx]
        qi = torch.div(idx, k, rounding_mode="floor")
        if thing_classes is not None:
            keep = torch.isin(lab, torch.tensor(thing_classes, device=lab.device))
            s, lab, qi = s[keep], lab[keep], qi[keep]
        if qi.numel() == 0:  # every top-k pair was filtered out: no instances in this image
            results.append({"masks": torch.zeros((0, *size), dtype=torch.bool, device=pred_masks.device),
                            "labels": lab, "scores": s})
            continue
        m = F.interpolate(pred_masks[i, qi][None].float(), size=size, mode="bilinear", align_corners=False)[0]
        binary = m > 0
        mask_score = (m.sigmoid().flatten(1) * binary.flatten(1)).sum(1) / (binary.flatten(1).sum(1) + 1e-6)
        results.append({"masks": binary, "labels": lab, "scores": s * mask_score})
    return results
