"""The training objective: :class:`twins_rt.train.losses.TwinsLoss` fed from a batch.

``Objective(out, batch, geometry_target=, geometry_valid=)`` returns ``loss`` (the total,
what is back-propagated) plus ``loss_geometry``, ``loss_nll``, ``loss_kl``,
``loss_parsing``, ``loss_ce``, ``loss_mask``, ``loss_dice`` (final-layer terms) for the logs.
Parsing targets are the batch's ``semantic`` map (semantic parsing) or ``instances`` list
(instance parsing); a batch without them trains geometry only. ``geometry_target=None``
skips the geometry and uncertainty terms; ``uncertainty=False`` the uncertainty terms only
(the semi-supervised student, :mod:`twins_rt.train.loop`).
"""

from __future__ import annotations

import torch


class Objective:
    """Loss of one training step (see the module docstring); ``loss_options`` go to ``TwinsLoss``."""

    def __init__(self, *, num_classes: int | None, parsing: str = "semantic", geometry_weight: float = 1.0,
                 uncertainty_weight: float = 1.0, parsing_weight: float = 1.0, loss_options: dict | None = None) -> None:
        from twins_rt.train.losses import TwinsLoss

        if num_classes is None:
            raise ValueError("num_classes: expected the model's number of parsing classes, got None")
        if parsing not in ("semantic", "instance"):
            raise ValueError(f"parsing: expected 'semantic' or 'instance', got {parsing!r}")
        self.parsing = parsing
        self.loss = TwinsLoss(num_classes, geometry_weight=geometry_weight, uncertainty_weight=uncertainty_weight,
                              parsing_weight=parsing_weight, **(loss_options or {}))

    def __call__(self, out: dict, batch: dict, *, geometry_target: torch.Tensor | None,
                 geometry_valid: torch.Tensor | None, uncertainty: bool = True) -> dict[str, torch.Tensor]:
        if self.parsing == "semantic":
            targets = batch.get("semantic")
        else:
            targets = batch.get("instances")
        self.loss.to(out["pred_logits"].device)
        terms = self.loss(out, geometry=geometry_target, valid=geometry_valid, parsing=targets, uncertainty=uncertainty)
        logged = {"loss": terms["loss"]}
        for k in ("geometry", "nll", "kl", "parsing"):
            if k in terms:
                logged[f"loss_{k}"] = terms[k]
        for k in ("loss_ce", "loss_mask", "loss_dice"):
            if k in terms:
                logged[k] = terms[k]
        return logged
