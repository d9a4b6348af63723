"""TwInS losses: geometry sequence L1, Laplace NLL + SEDNet KL, Mask2Former set loss, and their sum.

API (all tensors on the model's device; ``out`` is the dict the model returns)::

    sequence_l1_loss(preds, gt, valid, gamma=0.9)              -> scalar
    laplace_nll(sigma, pred, gt, valid)                         -> scalar
    uncertainty_kl(sigma, pred, gt, valid)                      -> scalar
    uncertainty_loss(sigma, pred, gt, valid, kl_weight=1.0)     -> {"nll", "kl", "loss"}
    semantic_to_targets(semantic, num_classes, ignore_index=255) -> [{"masks", "labels"}] per image
    criterion = SetCriterion(num_classes)                       # Mask2Former set loss
    criterion(out, targets)  -> {"loss_ce", "loss_mask", "loss_dice", "loss_ce_0", ..., "loss"}
    loss_fn = TwinsLoss(num_classes)
    loss_fn(out, geometry=gt, valid=valid, parsing=targets) -> {"geometry", "nll", "kl", "parsing", "loss", ...}

Shapes: ``preds`` list of (B, D, H, W); ``gt`` (B, D, H, W); ``valid`` (B, H, W) or
(B, 1, H, W), bool or {0, 1}; ``sigma`` (B, 1, H, W) > 0. Parsing targets are a list of
``{"masks": (N, H, W) bool, "labels": (N,) int64}`` per image, or for semantic
segmentation a (B, H, W) int64 map (converted with :func:`semantic_to_targets`).

Decisions where paper / spec are silent:

- Geometry error per pixel is the L1 norm over the D channels (``|d - d^|`` for stereo,
  ``|u - u^| + |v - v^|`` for flow, the paper's ``||x - x^||_1``); the sequence loss
  averages it over valid pixels per iteration and weights iteration i of n by
  ``gamma ** (n - 1 - i)`` (RAFT; ``adjust_gamma=True`` gives RAFT-Stereo's
  ``gamma ** (15 / (n - 1))`` rescaling). Pixels with ``|gt| >= max_magnitude`` (700, as
  RAFT-Stereo) are invalid.
- The uncertainty losses read the LAST prediction, detached by default
  (``detach_pred=True``): the sequence L1 trains the correspondences, the NLL and KL train
  sigma.
- KL term as SEDNet (Chen et al. CVPR 2023, ``UC_loss``): bin centres ``mu + s_k * std``
  of the valid errors with ``s_k = logspace(0, log10 6, n_bins) - 1`` (0..5), soft
  assignment ``softmax_k(10 exp(-(c_k - x)^2 / 5))``, histograms averaged over pixels,
  ``KL(P_err || Q_sigma) = sum_k P log(P / Q)``; the error side and the bin statistics are
  constants (no gradient).
- Set loss exactly as Mask2Former: matching costs ``2 * class + 5 * mask BCE + 5 * dice`` on
  12544 uniformly random points shared by predictions and targets; the losses use
  12544 importance-sampled points (oversample 3, importance 0.75, uncertainty ``-|logit|``)
  with ``grid_sample(align_corners=False)``. ``num_masks`` as Mask2Former
  (``SetCriterion.forward``): the targets in this process's batch, and when
  ``torch.distributed`` is initialised, all-reduced (summed over the ranks) and divided by
  the world size, then clamped to >= 1, so every rank normalises by the same count
  (``sync_num_masks=False`` keeps the local count). Every rank must then call the criterion
  the same number of times (the training loop does). ``criterion.num_masks_local`` /
  ``criterion.num_masks`` hold the last call's counts (for logs and the DDP check).
  ``"loss"`` is the weighted sum over the final prediction and every aux output.
- Sequence-loss gamma (decision D-31): ``gamma = 0.9`` on the raw iteration index by default
  (``TwinsLoss(adjust_gamma=False)``), as the spec says. RAFT-Stereo's ``train_stereo.py``
  rescales ``gamma ** (15 / (n_predictions - 1))`` so that the first of n predictions keeps
  the weight ``0.9 ** 15`` it has at RAFT-Stereo's 16 training iterations; at 16 the two
  agree, at this model's 12 the rescaled gamma is 0.866. ``adjust_gamma=True`` (e.g.
  ``--loss-opt adjust_gamma=true``) follows RAFT-Stereo. The paper gives neither.
- ``TwinsLoss(..., uncertainty=False)`` skips the NLL and KL (the semi-supervised student,
  see :mod:`twins_rt.train.loop`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
import torch.distributed as dist
import torch.nn.functional as F
from scipy.optimize import linear_sum_assignment
from torch import nn


# ---------------------------------------------------------------- geometry
def _valid_mask(valid: torch.Tensor | None, gt: torch.Tensor, max_magnitude: float | None) -> torch.Tensor:
    if gt.dim() != 4:
        raise ValueError(f"gt must be (B, D, H, W), got shape {tuple(gt.shape)}")
    b, _, h, w = gt.shape
    if valid is None:
        mask = torch.ones(b, h, w, dtype=torch.bool, device=gt.device)
    else:
        if valid.dim() == 4 and valid.shape[1] == 1:
            valid = valid[:, 0]
        if tuple(valid.shape) != (b, h, w):
            raise ValueError(f"valid must be (B, H, W) or (B, 1, H, W) = {(b, h, w)}, got {tuple(valid.shape)}")
        mask = valid.bool() if valid.dtype == torch.bool else valid > 0.5
    mask = mask & torch.isfinite(gt).all(1)
    if max_magnitude is not None:
        mask = mask & (gt.abs().sum(1) < max_magnitude)
    return mask


def _l1_error(pred: torch.Tensor, gt: torch.Tensor) -> torch.Tensor:
    if pred.shape != gt.shape:
        raise ValueError(f"prediction {tuple(pred.shape)} and gt {tuple(gt.shape)} must have the same shape")
    return (pred - torch.nan_to_num(gt)).abs().sum(1)


def sequence_weights(n: int, gamma: float = 0.9, *, adjust_gamma: bool = False) -> list[float]:
    """Weight of iteration i (0-based) of n: ``gamma ** (n - 1 - i)`` (RAFT-Stereo rescales gamma if asked)."""
    if n < 1:
        raise ValueError(f"need at least one prediction, got {n}")
    if adjust_gamma and n > 1:
        gamma = gamma ** (15 / (n - 1))
    return [gamma ** (n - 1 - i) for i in range(n)]


def masked_mean(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean of ``x`` over ``mask`` without a host sync (no ``mask.any()``, no boolean indexing:
    each was a device -> host round trip per call, 24 a step for the 12-iteration sequence loss);
    values outside the mask, NaN included, do not count; 0 (with a zero gradient) if the mask is
    empty."""
    return torch.where(mask, x, x.new_zeros(())).sum() / mask.sum().clamp(min=1)


def sequence_l1_loss(preds: Sequence[torch.Tensor], gt: torch.Tensor, valid: torch.Tensor | None = None,
                     gamma: float = 0.9, *, adjust_gamma: bool = False,
                     max_magnitude: float | None = 700.0) -> torch.Tensor:
    """``sum_i gamma**(n-1-i) * mean_valid ||pred_i - gt||_1``; 0 (with gradient) if nothing is valid."""
    if isinstance(preds, torch.Tensor):
        raise TypeError("preds must be a list of (B, D, H, W) tensors (one per iteration), got a tensor")
    mask = _valid_mask(valid, gt, max_magnitude)
    total = preds[0].new_zeros(())
    for w, pred in zip(sequence_weights(len(preds), gamma, adjust_gamma=adjust_gamma), preds):
        err = _l1_error(pred, gt)
        total = total + w * masked_mean(err, mask)
    return total


def laplace_nll(sigma: torch.Tensor, pred: torch.Tensor, gt: torch.Tensor, valid: torch.Tensor | None = None, *,
                detach_pred: bool = True, max_magnitude: float | None = 700.0) -> torch.Tensor:
    """Mean over valid pixels of ``||x - x^||_1 / sigma + log sigma`` (Laplace NLL up to log 2)."""
    mask = _valid_mask(valid, gt, max_magnitude)
    if sigma.shape != (gt.shape[0], 1, *gt.shape[2:]):
        raise ValueError(f"sigma must be (B, 1, H, W) = {(gt.shape[0], 1, *gt.shape[2:])}, got {tuple(sigma.shape)}")
    err = _l1_error(pred.detach() if detach_pred else pred, gt)
    s = sigma[:, 0]
    nll = err / s + torch.log(s)
    return masked_mean(nll, mask)


def soft_histogram(x: torch.Tensor, centres: torch.Tensor, weights: torch.Tensor | None = None) -> torch.Tensor:
    """SEDNet's soft assignment: mean over samples of ``softmax_k(10 exp(-(c_k - x)^2 / 5))``,
    weighted by ``weights`` (0 / 1: the samples that count) when given."""
    logits = 10.0 * torch.exp(-((centres[None, :] - x[:, None]) ** 2) / 5.0)
    soft = torch.softmax(logits, dim=1)
    if weights is None:
        return soft.mean(0)
    return (soft * weights[:, None]).sum(0) / weights.sum().clamp(min=1)


def uncertainty_kl(sigma: torch.Tensor, pred: torch.Tensor, gt: torch.Tensor, valid: torch.Tensor | None = None, *,
                   n_bins: int = 11, max_magnitude: float | None = 700.0) -> torch.Tensor:
    """SEDNet's ``KL(P_err || Q_sigma)`` of soft histograms over valid pixels (see module docstring).

    Without a host sync: the valid pixels are weights (not a boolean index), the statistics
    are weighted, and fewer than 2 valid pixels give 0 (with a zero gradient) through
    ``torch.where`` instead of an ``if`` on ``mask.sum()``. Logs are taken of the histograms
    clamped at 1e-30, which only matters for the empty case (a soft histogram of valid
    samples has no zero bin)."""
    mask = _valid_mask(valid, gt, max_magnitude).flatten()
    w = mask.to(sigma.dtype)
    n = w.sum()
    err = torch.where(mask, _l1_error(pred.detach(), gt).flatten(), 0.0)
    s = torch.where(mask, sigma[:, 0].flatten(), 1.0)
    mean = masked_mean(err, mask)
    std = ((w * (err - mean) ** 2).sum() / (n - 1).clamp(min=1)).sqrt()  # torch.std's unbiased estimate
    offsets = torch.logspace(0, math.log10(6), n_bins, device=err.device, dtype=err.dtype) - 1
    centres = mean + offsets * std
    p = soft_histogram(err, centres, w)
    q = soft_histogram(s, centres, w)
    kl = torch.sum(p * (torch.log(p.clamp(min=1e-30)) - torch.log(q.clamp(min=1e-30))))
    return torch.where(n >= 2, kl, sigma.sum() * 0.0)


def uncertainty_loss(sigma: torch.Tensor, pred: torch.Tensor, gt: torch.Tensor, valid: torch.Tensor | None = None, *,
                     kl_weight: float = 1.0, detach_pred: bool = True, n_bins: int = 11,
                     max_magnitude: float | None = 700.0) -> dict[str, torch.Tensor]:
    """``{"nll", "kl", "loss" = nll + kl_weight * kl}``."""
    nll = laplace_nll(sigma, pred, gt, valid, detach_pred=detach_pred, max_magnitude=max_magnitude)
    kl = uncertainty_kl(sigma, pred, gt, valid, n_bins=n_bins, max_magnitude=max_magnitude)
    return {"nll": nll, "kl": kl, "loss": nll + kl_weight * kl}


# ---------------------------------------------------------------- parsing targets
def semantic_to_targets(semantic: torch.Tensor, num_classes: int, ignore_index: int = 255
                        ) -> list[dict[str, torch.Tensor]]:
    """(B, H, W) class map -> per image ``{"masks": (N, H, W) bool, "labels": (N,)}`` for the classes present.

    ``ignore_index`` pixels (and labels outside ``[0, num_classes)``) belong to no mask, as
    in Mask2Former's semantic dataset mapper.
    """
    if semantic.dim() != 3:
        raise ValueError(f"semantic must be (B, H, W), got shape {tuple(semantic.shape)}")
    targets = []
    for sem in semantic:
        classes = torch.unique(sem)
        classes = classes[(classes != ignore_index) & (classes >= 0) & (classes < num_classes)]
        targets.append({"masks": sem[None] == classes[:, None, None], "labels": classes.long()})
    return targets


# ---------------------------------------------------------------- Mask2Former set loss
def point_sample(inputs: torch.Tensor, coords: torch.Tensor, **kwargs) -> torch.Tensor:
    """detectron2's point_sample: inputs (N, C, H, W), coords (N, P, 2) in [0, 1] -> (N, C, P)."""
    return F.grid_sample(inputs, 2.0 * coords.unsqueeze(2) - 1.0, **kwargs).squeeze(3)


def uncertain_point_coords(logits: torch.Tensor, num_points: int, oversample_ratio: float,
                           importance_sample_ratio: float) -> torch.Tensor:
    """PointRend importance sampling on uncertainty ``-|logit|``: logits (R, 1, H, W) -> (R, P, 2)."""
    r = logits.shape[0]
    n_sampled = int(num_points * oversample_ratio)
    coords = torch.rand(r, n_sampled, 2, device=logits.device, dtype=logits.dtype)
    unc = -point_sample(logits, coords, align_corners=False).abs()
    n_unc = int(importance_sample_ratio * num_points)
    n_rand = num_points - n_unc
    idx = torch.topk(unc[:, 0, :], k=n_unc, dim=1)[1]
    idx = idx + n_sampled * torch.arange(r, device=logits.device)[:, None]
    coords = coords.view(-1, 2)[idx.view(-1)].view(r, n_unc, 2)
    if n_rand > 0:
        coords = torch.cat([coords, torch.rand(r, n_rand, 2, device=logits.device, dtype=logits.dtype)], 1)
    return coords


def sigmoid_ce_rows(inputs: torch.Tensor, targets: torch.Tensor) -> torch.Tensor:
    """Mean BCE over the points of each mask: inputs (R, P) logits, targets (R, P) -> (R,)."""
    return F.binary_cross_entropy_with_logits(inputs, targets, reduction="none").mean(1)


def dice_rows(inputs: torch.Tensor, targets: torch.Tensor) -> torch.Tensor:
    """Dice loss of each mask over its points: inputs (R, P) logits, targets (R, P) -> (R,)."""
    p = inputs.sigmoid()
    num = 2 * (p * targets).sum(-1)
    den = p.sum(-1) + targets.sum(-1)
    return 1 - (num + 1) / (den + 1)


def sigmoid_ce_loss(inputs: torch.Tensor, targets: torch.Tensor, num_masks: float) -> torch.Tensor:
    return sigmoid_ce_rows(inputs, targets).sum() / num_masks


def dice_loss(inputs: torch.Tensor, targets: torch.Tensor, num_masks: float) -> torch.Tensor:
    return dice_rows(inputs, targets).sum() / num_masks


def batch_sigmoid_ce(inputs: torch.Tensor, targets: torch.Tensor) -> torch.Tensor:
    """Pairwise mean BCE: inputs (Q, P) logits, targets (T, P) -> (Q, T)."""
    pos = F.binary_cross_entropy_with_logits(inputs, torch.ones_like(inputs), reduction="none")
    neg = F.binary_cross_entropy_with_logits(inputs, torch.zeros_like(inputs), reduction="none")
    return (pos @ targets.T + neg @ (1 - targets).T) / inputs.shape[1]


def batch_dice(inputs: torch.Tensor, targets: torch.Tensor) -> torch.Tensor:
    p = inputs.sigmoid()
    num = 2 * p @ targets.T
    den = p.sum(-1)[..., :, None] + targets.sum(-1)[None, :]
    return 1 - (num + 1) / (den + 1)


class HungarianMatcher(nn.Module):
    """Mask2Former's matcher: ``C = w_class * (-p[class]) + w_mask * BCE + w_dice * dice`` on random points.

    :meth:`match_layers` matches several decoder layers' outputs (deep supervision) at once
    (decision D-32: in a training profile the matcher was 16 % of a GPU step at batch 8,
    one host sync per layer and image): per image one draw of ``num_points`` random points
    serves every layer, the costs of all layers and images are computed on the device and
    copied to the host in ONE transfer, then scipy solves each (layer, image) assignment.
    Mask2Former draws new points per layer; the points are an estimate of the mask costs
    either way. ``matcher(outputs, targets)`` is ``match_layers([outputs], targets)[0]``.
    """

    def __init__(self, cost_class: float = 2.0, cost_mask: float = 5.0, cost_dice: float = 5.0,
                 num_points: int = 12544) -> None:
        super().__init__()
        self.cost_class, self.cost_mask, self.cost_dice, self.num_points = cost_class, cost_mask, cost_dice, num_points

    @torch.no_grad()
    def forward(self, outputs: dict, targets: list[dict]) -> list[tuple[torch.Tensor, torch.Tensor]]:
        return self.match_layers([outputs], targets)[0]

    @torch.no_grad()
    def match_layers(self, layers: list[dict], targets: list[dict]) -> list[list[tuple[torch.Tensor, torch.Tensor]]]:
        """``layers[l]`` = one decoder layer's ``{"pred_logits", "pred_masks"}`` -> ``indices[l][b] = (src, tgt)``.

        Per image, the predictions of every layer are sampled in one ``grid_sample`` (layers x
        queries as channels) and the targets of every image in one more, so the device work is
        a few kernels per image instead of several per (layer, image); one image at a time
        keeps the (L*Q, P) samples small (all images at once: 0.4 GB at batch 8).
        """
        empty = torch.empty(0, dtype=torch.int64)
        device = layers[0]["pred_masks"].device
        num_layers, num_queries = len(layers), layers[0]["pred_masks"].shape[1]
        keep = [b for b, tgt in enumerate(targets) if tgt["labels"].numel()]
        indices: list[list] = [[(empty, empty)] * len(targets) for _ in layers]
        if not keep:
            return indices
        # one draw per image with targets, in image order (on the CPU the same stream as a draw per image)
        coords = torch.rand(len(keep), self.num_points, 2, device=device)
        labels = [targets[b]["labels"].long().to(device) for b in keep]
        counts = [int(t.numel()) for t in labels]
        tgt_masks = torch.cat([targets[b]["masks"].to(device=device, dtype=torch.float32) for b in keep])
        owner = torch.repeat_interleave(torch.arange(len(keep), device=device), torch.tensor(counts, device=device))
        tgt_m = point_sample(tgt_masks[:, None], coords[owner], align_corners=False)[:, 0]  # (sum T, P)
        costs = []
        for k, (b, lab, tgt) in enumerate(zip(keep, labels, tgt_m.split(counts))):
            # image b's predictions of every layer: one sample of (L*Q) channels, (L*Q, P) floats
            masks = torch.stack([out["pred_masks"][b] for out in layers]).flatten(0, 1)[None].float()
            out_m = point_sample(masks, coords[k:k + 1], align_corners=False)[0]
            probs = torch.stack([out["pred_logits"][b] for out in layers]).float().softmax(-1)  # (L, Q, C+1)
            c = (self.cost_mask * batch_sigmoid_ce(out_m, tgt) + self.cost_dice * batch_dice(out_m, tgt))
            c = c.view(num_layers, num_queries, -1) - self.cost_class * probs[..., lab]  # (L, Q, T)
            # non-finite predictions (a diverged step) give a non-finite cost, which scipy refuses:
            # match on a finite stand-in; the loss stays non-finite and the training loop skips the step
            costs.append(torch.nan_to_num(c, nan=1e8, posinf=1e8, neginf=-1e8).flatten())
        host = torch.cat(costs).cpu().numpy()  # the one device -> host copy
        offset = 0
        for b, t in zip(keep, counts):
            n = num_layers * num_queries * t
            block = host[offset:offset + n].reshape(num_layers, num_queries, t)
            offset += n
            for layer, per in enumerate(indices):
                i, j = linear_sum_assignment(block[layer])
                per[b] = (torch.as_tensor(i, dtype=torch.int64), torch.as_tensor(j, dtype=torch.int64))
        return indices


class SetCriterion(nn.Module):
    """Mask2Former set loss with deep supervision over ``out["aux_outputs"]``.

    ``criterion(out, targets)`` returns the unweighted terms ``loss_ce``, ``loss_mask``,
    ``loss_dice`` (and ``_{i}`` for aux output i) plus ``"loss"``, their weighted sum.
    ``targets``: list of ``{"masks": (N, H, W), "labels": (N,)}`` or a (B, H, W) semantic map.
    """

    def __init__(self, num_classes: int, *, class_weight: float = 2.0, mask_weight: float = 5.0,
                 dice_weight: float = 5.0, no_object_weight: float = 0.1, num_points: int = 12544,
                 oversample_ratio: float = 3.0, importance_sample_ratio: float = 0.75,
                 ignore_index: int = 255, deep_supervision: bool = True, sync_num_masks: bool = True) -> None:
        super().__init__()
        self.num_classes = num_classes
        self.sync_num_masks = sync_num_masks
        self.num_masks_local: float | None = None
        self.num_masks: float | None = None
        self.matcher = HungarianMatcher(class_weight, mask_weight, dice_weight, num_points)
        self.weights = {"loss_ce": class_weight, "loss_mask": mask_weight, "loss_dice": dice_weight}
        self.num_points, self.oversample_ratio, self.importance_sample_ratio = num_points, oversample_ratio, importance_sample_ratio
        self.ignore_index, self.deep_supervision = ignore_index, deep_supervision
        empty_weight = torch.ones(num_classes + 1)
        empty_weight[-1] = no_object_weight
        self.register_buffer("empty_weight", empty_weight, persistent=False)

    def _targets(self, targets) -> list[dict]:
        if isinstance(targets, torch.Tensor):
            return semantic_to_targets(targets, self.num_classes, self.ignore_index)
        for i, t in enumerate(targets):
            if "masks" not in t or "labels" not in t:
                raise ValueError(f"targets[{i}] must hold 'masks' (N, H, W) and 'labels' (N,), got keys {list(t)}")
            if t["masks"].shape[0] != t["labels"].shape[0]:
                raise ValueError(f"targets[{i}]: {t['masks'].shape[0]} masks but {t['labels'].shape[0]} labels")
            if t["labels"].numel() and (t["labels"].min() < 0 or t["labels"].max() >= self.num_classes):
                raise ValueError(f"targets[{i}] labels must lie in [0, {self.num_classes}), got {t['labels'].tolist()}")
        return list(targets)

    def _layers(self, layers: list[dict], targets: list[dict], num_masks: float,
                indices: list[list]) -> list[dict[str, torch.Tensor]]:
        """The set loss of every decoder layer at once: ``[{"loss_ce", "loss_mask", "loss_dice"}]`` per layer.

        Decision D-32 (a training profile found the per-layer loop to be ~25 small kernels a layer):
        the classification term of all layers is one weighted cross-entropy, and the matched
        masks of all layers go through one point sample and one BCE / dice (the importance
        sampling and the target labels, without gradient, go a layer at a time to keep the
        full-resolution target masks of one layer in memory, not L).
        Every layer matches min(Q, T_b) queries of image b, so all layers hold the same number
        M of matched masks. The values are those of Mask2Former's per-layer ``loss_labels`` /
        ``loss_masks``.
        """
        num_layers = len(layers)
        logits = torch.stack([out["pred_logits"] for out in layers]).float()  # (L, B, Q, C+1)
        device, (_, batch, queries, _) = logits.device, logits.shape
        offsets, total = [], 0
        for t in targets:
            offsets.append(total)
            total += t["labels"].shape[0]
        # host-side index tables from the matcher's (host) indices: image, query and target per match
        b_idx, s_idx, g_idx = [], [], []
        for per in indices:
            b_idx.append(torch.cat([torch.full_like(src, i) for i, (src, _) in enumerate(per)]))
            s_idx.append(torch.cat([src for src, _ in per]))
            g_idx.append(torch.cat([tgt.cpu() + off for (_, tgt), off in zip(per, offsets)]))
        matched = {len(x) for x in s_idx}
        if len(matched) != 1:
            raise RuntimeError(f"matched masks differ between decoder layers: {sorted(matched)} (expected min(Q, T) per image)")
        m = matched.pop()
        table = torch.stack([torch.stack(b_idx), torch.stack(s_idx), torch.stack(g_idx)]).to(device)  # (3, L, M), one copy
        layer_idx = torch.arange(num_layers, device=device)[:, None].expand(-1, m)
        target_classes = torch.full((num_layers, batch, queries), self.num_classes, dtype=torch.int64, device=device)
        if total:
            all_labels = torch.cat([t["labels"].to(device) for t in targets]).long()
            target_classes[layer_idx, table[0], table[1]] = all_labels[table[2]]
        weight = self.empty_weight.to(logits)
        ce = F.cross_entropy(logits.flatten(0, 1).transpose(1, 2), target_classes.flatten(0, 1), weight, reduction="none")
        loss_ce = ce.view(num_layers, -1).sum(1) / weight[target_classes].view(num_layers, -1).sum(1)  # weighted means
        if m == 0:
            zeros = [out["pred_masks"].sum() * 0.0 for out in layers]
            return [{"loss_ce": loss_ce[i], "loss_mask": zeros[i], "loss_dice": zeros[i]} for i in range(num_layers)]
        src = torch.cat([out["pred_masks"][table[0, i], table[1, i]] for i, out in enumerate(layers)])[:, None].float()
        all_masks = torch.cat([t["masks"].to(device) for t in targets])
        with torch.no_grad():  # the points and their labels a layer at a time: full-resolution targets of one layer
            coords, labels = [], []
            for i in range(num_layers):
                c = uncertain_point_coords(src[i * m:(i + 1) * m], self.num_points, self.oversample_ratio,
                                           self.importance_sample_ratio)
                tgt = all_masks[table[2, i]][:, None].to(src)  # (M, 1, H, W)
                labels.append(point_sample(tgt, c, align_corners=False)[:, 0])
                coords.append(c)
            coords, labels = torch.cat(coords), torch.cat(labels)
        pts = point_sample(src, coords, align_corners=False)[:, 0]  # (L*M, P), one sample for every layer
        bce = sigmoid_ce_rows(pts, labels).view(num_layers, m).sum(1) / num_masks
        dice = dice_rows(pts, labels).view(num_layers, m).sum(1) / num_masks
        return [{"loss_ce": loss_ce[i], "loss_mask": bce[i], "loss_dice": dice[i]} for i in range(num_layers)]

    def _num_masks(self, targets: list[dict], device: torch.device) -> float:
        """Mask2Former's normaliser: local target count, averaged over ranks when distributed, >= 1."""
        local = float(sum(t["labels"].numel() for t in targets))
        self.num_masks_local = local
        count = local
        if self.sync_num_masks and dist.is_available() and dist.is_initialized():
            # on the loss's device: a CUDA tensor for NCCL, a CPU one for gloo on the CPU
            t = torch.tensor([local], dtype=torch.float32, device=device)
            dist.all_reduce(t)
            count = float(t.item()) / dist.get_world_size()
        self.num_masks = max(count, 1.0)
        return self.num_masks

    def forward(self, outputs: dict, targets) -> dict[str, torch.Tensor]:
        targets = self._targets(targets)
        if len(targets) != outputs["pred_logits"].shape[0]:
            raise ValueError(f"got {len(targets)} targets for a batch of {outputs['pred_logits'].shape[0]}")
        num_masks = self._num_masks(targets, outputs["pred_logits"].device)
        aux = list(outputs.get("aux_outputs", [])) if self.deep_supervision else []
        indices = self.matcher.match_layers([outputs, *aux], targets)  # every layer in one host transfer
        per_layer = self._layers([outputs, *aux], targets, num_masks, indices)
        losses = dict(per_layer[0])
        for i, layer_losses in enumerate(per_layer[1:]):
            losses.update({f"{k}_{i}": v for k, v in layer_losses.items()})
        losses["loss"] = sum(self.weights[k.rsplit("_", 1)[0] if k[-1].isdigit() else k] * v for k, v in losses.items())
        return losses


class TwinsLoss(nn.Module):
    """The joint supervised loss: ``w_geo * sequence L1 + w_unc * (NLL + KL) + w_parse * set loss``.

    ``loss_fn(out, geometry=gt, valid=valid, parsing=targets)``; pass ``geometry=None`` to
    skip the geometry and uncertainty terms, ``uncertainty=False`` to skip the uncertainty terms only (e.g. a batch without correspondence labels) or
    ``parsing=None`` to skip the set loss. Returns every term plus ``"loss"``.
    """

    def __init__(self, num_classes: int, *, gamma: float = 0.9, adjust_gamma: bool = False, geometry_weight: float = 1.0,
                 uncertainty_weight: float = 1.0, kl_weight: float = 1.0, parsing_weight: float = 1.0,
                 max_magnitude: float | None = 700.0, **set_kwargs) -> None:
        super().__init__()
        if not isinstance(adjust_gamma, bool):
            raise TypeError(f"adjust_gamma: expected true or false, got {adjust_gamma!r}")
        self.criterion = SetCriterion(num_classes, **set_kwargs)
        self.gamma, self.adjust_gamma, self.kl_weight, self.max_magnitude = gamma, adjust_gamma, kl_weight, max_magnitude
        self.geometry_weight, self.uncertainty_weight, self.parsing_weight = geometry_weight, uncertainty_weight, parsing_weight

    def forward(self, out: dict, *, geometry: torch.Tensor | None = None, valid: torch.Tensor | None = None,
                parsing=None, uncertainty: bool = True) -> dict[str, torch.Tensor]:
        losses: dict[str, torch.Tensor] = {}
        total = out["pred_logits"].new_zeros(())
        if geometry is not None:
            losses["geometry"] = sequence_l1_loss(out["geometry"], geometry, valid, self.gamma,
                                                  adjust_gamma=self.adjust_gamma, max_magnitude=self.max_magnitude)
            total = total + self.geometry_weight * losses["geometry"]
            if uncertainty:
                unc = uncertainty_loss(out["uncertainty"], out["geometry"][-1], geometry, valid, kl_weight=self.kl_weight,
                                       max_magnitude=self.max_magnitude)
                losses["nll"], losses["kl"] = unc["nll"], unc["kl"]
                total = total + self.uncertainty_weight * unc["loss"]
        if parsing is not None:
            set_losses = self.criterion(out, parsing)
            losses.update({k: v for k, v in set_losses.items() if k != "loss"})
            losses["parsing"] = set_losses["loss"]
            total = total + self.parsing_weight * set_losses["loss"]
        losses["loss"] = total
        return losses


# TrainConfig fields TwinsLoss also takes: they are set by their own flags, not --loss-opt
_OWN_FIELDS = ("num_classes", "geometry_weight", "uncertainty_weight", "parsing_weight")
# ranges of the numeric options (a bad one trained with a NaN loss every step before it was checked)
_RANGES: dict[str, tuple[str, float, float]] = {
    "gamma": ("number", 0.0, 1.0), "kl_weight": ("number", 0.0, math.inf),
    "class_weight": ("number", 0.0, math.inf), "mask_weight": ("number", 0.0, math.inf),
    "dice_weight": ("number", 0.0, math.inf), "no_object_weight": ("number", 0.0, math.inf),
    "num_points": ("integer", 1, math.inf), "oversample_ratio": ("number", 1.0, math.inf),
    "importance_sample_ratio": ("number", 0.0, 1.0), "max_magnitude": ("number", 0.0, math.inf),
}


def loss_option_names() -> list[str]:
    """The keys ``TrainConfig.loss_options`` (``--loss-opt``) accepts: TwinsLoss's and
    SetCriterion's keyword arguments, less the ones TrainConfig sets itself."""
    import inspect

    names = set()
    for fn in (TwinsLoss.__init__, SetCriterion.__init__):
        for name, par in inspect.signature(fn).parameters.items():
            if par.kind in (par.KEYWORD_ONLY, par.POSITIONAL_OR_KEYWORD) and name != "self":
                names.add(name)
    return sorted(names - set(_OWN_FIELDS))


def check_loss_options(options: dict, *, where: str = "TrainConfig.loss_options") -> None:
    """Raise :class:`~twins_rt.errors.ConfigError` for an unknown key (naming the valid ones) or
    a value of the wrong type or out of its range (``num_points = 0`` among them)."""
    from twins_rt.errors import ConfigError

    valid = loss_option_names()
    unknown = sorted(k for k in options if k not in valid)
    if unknown:
        raise ConfigError(f"{where}: unknown key(s) {unknown} (--loss-opt); valid: {valid}")
    for key, value in options.items():
        if key in ("adjust_gamma", "deep_supervision", "sync_num_masks"):
            if not isinstance(value, bool):
                raise ConfigError(f"{where}.{key}: expected true or false, got {value!r}")
            continue
        if key == "max_magnitude" and value is None:
            continue
        kind, lo, hi = _RANGES.get(key, ("integer" if key == "ignore_index" else "number", -math.inf, math.inf))
        is_int = isinstance(value, int) and not isinstance(value, bool)
        ok = is_int if kind == "integer" else (is_int or isinstance(value, float))
        if not ok or not math.isfinite(value) or not lo <= value <= hi:
            rng = f" in [{lo:g}, {hi:g}]" if math.isfinite(hi) else (f" >= {lo:g}" if math.isfinite(lo) else "")
            raise ConfigError(f"{where}.{key}: expected a finite {kind}{rng}, got {value!r}")
