"""EMA teacher: ``theta_t <- m * theta_t + (1 - m) * theta_s`` after every optimiser step.

Momentum ``m`` (``TrainConfig.ema_schedule``):

- ``"constant"`` (default): ``m = ema_decay`` (0.999) at every step.
- ``"cosine"``: DINOv2's teacher-momentum schedule (``dinov2/train/train.py``:
  ``CosineScheduler(base_value=momentum_teacher, final_value=final_momentum_teacher,
  total_iters=epochs * epoch_length)``, base 0.992 and final 1.0 in its configs): at
  optimiser step ``i`` (0-based) of ``T``,
  ``m(i) = final + (base - final) * (1 + cos(pi * i / T)) / 2``, so ``m(0) = base``
  (``ema_decay``) rising along a half cosine to ``final`` (``ema_decay_final``, 1.0: the
  teacher freezes at the end of training). ``T`` = ``TrainConfig.steps``; the momentum is a
  function of the step alone, so a resumed run uses the same values.

Decisions (the paper cites DINOv2 without giving a value): the default stays the fixed
0.999; floating-point buffers follow the same average, integer buffers (e.g. counters) are
copied; the teacher is kept in eval mode with ``requires_grad=False``.
"""

from __future__ import annotations

import copy
import math

import torch
from torch import nn

EMA_SCHEDULES = ("constant", "cosine")


def ema_momentum(step: int, total: int, *, base: float, final: float = 1.0, schedule: str = "constant") -> float:
    """The momentum of the update after optimiser step ``step`` (0-based) of ``total``."""
    if schedule not in EMA_SCHEDULES:
        raise ValueError(f"schedule: expected one of {EMA_SCHEDULES}, got {schedule!r}")
    if schedule == "constant":
        return float(base)
    if total < 1 or not 0 <= step:
        raise ValueError(f"step / total: expected 0 <= step and total >= 1, got step={step}, total={total}")
    i = min(step, total)
    return float(final + (base - final) * 0.5 * (1.0 + math.cos(math.pi * i / total)))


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
    def update(self, student: nn.Module, *, decay: float | None = None) -> None:
        """One EMA step with momentum ``decay`` (default: the constructor's)."""
        d = self.decay if decay is None else float(decay)
        if not 0.0 <= d <= 1.0:
            raise ValueError(f"decay: expected a value in [0, 1], got {d}")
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
