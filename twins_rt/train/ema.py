"""EMA teacher: ``theta_t <- d * theta_t + (1 - d) * theta_s`` after every optimiser step.

Decisions (the paper cites DINOv2 without a decay): a fixed decay (default 0.999 in
``TrainConfig``); floating-point buffers follow the same average, integer buffers (e.g.
counters) are copied; the teacher is kept in eval mode with ``requires_grad=False``.
"""

from __future__ import annotations

import copy

import torch
from torch import nn


class EMATeacher:
    """Exponential moving average of a student model."""

    def __init__(self, student: nn.Module, *, decay: float) -> None:
        if not 0.0 <= decay <= 1.0:
            raise ValueError(f"decay: expected a value in [0, 1], got {decay}")
        self.decay = decay
        self.module = copy.deepcopy(student).eval()
        for p in self.module.parameters():
            p.requires_grad_(False)

    @torch.no_grad()
    def update(self, student: nn.Module) -> None:
        d = self.decay
        for t, s in zip(self.module.parameters(), student.parameters()):
            t.lerp_(s.detach(), 1.0 - d)
        for t, s in zip(self.module.buffers(), student.buffers()):
            if t.is_floating_point():
                t.lerp_(s.detach(), 1.0 - d)
            else:
                t.copy_(s)

    def state_dict(self) -> dict:
        return self.module.state_dict()

    def load_state_dict(self, state: dict) -> None:
        self.module.load_state_dict(state)
