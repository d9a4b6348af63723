"""RAFT-Stereo's refinement loop: iterative updates of the correspondence, convex upsampling.

Decisions where paper / spec are silent (RAFT-Stereo defaults unless said otherwise):

- Context enters every GRU as additive biases ``cz, cr, cq`` from a 3x3 conv of the aligned
  late features (RAFT-Stereo's ``context_zqr_convs``); hidden states start at
  ``tanh(aligned early features)``.
- The correspondence state lives at stride 4; coordinates are detached at the start of
  every iteration (RAFT-Stereo), so gradients flow through hidden states only.
- Stereo: the state is the disparity ``d`` (1 channel), lookups at ``x - d``. Disparity is
  kept ``>= 0`` by a straight-through clamp after each update: the forward value is
  ``max(d, 0)``, the gradient passes as if unclamped (a plain clamp / ReLU would give no
  gradient to a prediction stuck below 0). Convex upsampling of a non-negative map with
  softmax weights stays non-negative, so every returned disparity is ``>= 0``.
  Flow: the state is the flow ``(u, v)``, lookups at ``(x + u, y + v)``.
- Convex upsampling x4 from a mask head on the stride-4 hidden state (scaled by 0.25).
"""

from __future__ import annotations

import copy

import torch
import torch.nn.functional as F
from torch import nn

from twins_rt.models.corr import CorrBlock
from twins_rt.models.update import UpdateBlock


def straight_through_clamp_min0(x: torch.Tensor) -> torch.Tensor:
    """Forward ``max(x, 0)``, backward identity (see module docstring)."""
    return x + (x.clamp(min=0) - x).detach()


def convex_upsample(x: torch.Tensor, mask: torch.Tensor, factor: int = 4) -> torch.Tensor:
    """RAFT's convex upsampling: ``x`` (B, D, h, w) in stride-``factor`` pixels -> (B, D, h*f, w*f) in full-res pixels."""
    b, d, h, w = x.shape
    mask = torch.softmax(mask.view(b, 1, 9, factor, factor, h, w), dim=2)
    up = F.unfold(factor * x, (3, 3), padding=1).view(b, d, 9, 1, 1, h, w)
    up = torch.sum(mask * up, dim=2).permute(0, 1, 4, 2, 5, 3)
    return up.reshape(b, d, factor * h, factor * w)


def _gate_biases(zqr: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Split a context conv's [z | r | q] output channels into the (czr, cq) views ConvGRU takes."""
    h = zqr.shape[1] // 3
    return zqr[:, : 2 * h], zqr[:, 2 * h:]


def _conv_format(weight: torch.Tensor) -> torch.memory_format:
    """The memory format a convolution with this 4-D weight returns (channels-last weights give
    channels-last outputs, as ``model.to(memory_format=torch.channels_last)`` arranges)."""
    if weight.is_contiguous() or not weight.is_contiguous(memory_format=torch.channels_last):
        return torch.contiguous_format
    return torch.channels_last


def loop_dtype(t: torch.Tensor) -> torch.dtype:
    """The dtype the refinement loop runs in: autocast's lower-precision dtype when autocast
    is on for ``t``'s device, else ``t``'s dtype."""
    if torch.is_autocast_enabled(t.device.type):
        return torch.get_autocast_dtype(t.device.type)
    return t.dtype


class IterativeRefinement(nn.Module):
    """Runs ``iters`` RAFT-Stereo updates and returns every full-resolution prediction."""

    def __init__(self, *, mode: str, hidden_dim: int, corr: CorrBlock) -> None:
        super().__init__()
        self.mode = mode
        self.state_dim = 1 if mode == "stereo" else 2
        self.corr = corr
        self.update = UpdateBlock(corr_channels=corr.out_channels, state_dim=self.state_dim,
                                  hidden_dim=hidden_dim, wide_motion=mode == "flow")
        self.context_zqr = nn.ModuleList(nn.Conv2d(hidden_dim, 3 * hidden_dim, 3, padding=1) for _ in range(3))

    def _grid(self, state: torch.Tensor) -> torch.Tensor:
        """Pixel coordinates (x for stereo; x, y for flow), made once per forward."""
        b, _, h, w = state.shape
        xs = torch.arange(w, device=state.device, dtype=state.dtype).view(1, 1, 1, w).expand(b, 1, h, w)
        if self.mode == "stereo":
            return xs
        ys = torch.arange(h, device=state.device, dtype=state.dtype).view(1, 1, h, 1).expand(b, 1, h, w)
        return torch.cat([xs, ys], dim=1)

    def _coords(self, grid: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        """Where each pixel's match is: x - disparity (stereo), (x, y) + flow."""
        return grid - state if self.mode == "stereo" else grid + state

    def forward(self, f1: torch.Tensor, f2: torch.Tensor, hidden: list[torch.Tensor], context: list[torch.Tensor],
                iters: int) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
        """Returns (full-resolution predictions, final hidden states [stride 4, 8, 16])."""
        # One dtype for the whole loop (see loop_dtype): hidden states and gate biases are cast
        # once here, not by every op of every iteration (under CUDA autocast the GroupNorm of
        # the aligned features hands over float32 hidden states and the convolutions half).
        dtype = loop_dtype(hidden[0])
        # ... and one memory format: the one the GRUs' convolutions return (their weights'), so
        # iteration 1 sees the strides every later iteration sees (a compiled step recompiled
        # for iteration 2 when inductor's encoder handed over channels-last hidden states)
        fmt = _conv_format(self.update.heads.weight)
        hidden = [h.to(dtype).contiguous(memory_format=fmt) for h in hidden]
        zqr = [tuple(z.to(dtype) for z in _gate_biases(conv(c.to(dtype))))
               for conv, c in zip(self.context_zqr, context)]
        b, _, h, w = hidden[0].shape
        state = hidden[0].new_zeros(b, self.state_dim, h, w, dtype=torch.float32)
        self.corr.prepare(f1, f2)
        grid = self._grid(state)
        step = self._compiled_step or self.step
        preds = []
        try:
            prepared = self.corr.prepared
            for _ in range(iters):
                state, hidden, pred = step(prepared, grid, state, hidden, zqr)
                preds.append(pred)
        finally:
            self.corr.release()
        return preds, hidden

    #: a compiled :meth:`step` (:meth:`with_compiled_step`); ``None``: the loop calls ``step``
    _compiled_step = None

    def step(self, prepared: tuple, grid: torch.Tensor, state: torch.Tensor, hidden: list[torch.Tensor],
             zqr: list[tuple]) -> tuple[torch.Tensor, list[torch.Tensor], torch.Tensor]:
        """One refinement iteration: lookup, update, state, full-resolution prediction. Every
        tensor it reads is an argument (``prepared``: :attr:`CorrBlock.prepared`), so one
        compiled step serves all iterations and every forward of the same shapes."""
        state = state.detach()
        corr = self.corr.lookup_from(prepared, self._coords(grid, state))
        hidden, delta, mask = self.update(hidden, zqr, corr.to(hidden[0].dtype), state.to(hidden[0].dtype))
        state = state + delta.float()
        if self.mode == "stereo":
            state = straight_through_clamp_min0(state)
        return state, hidden, convex_upsample(state, mask.float(), 4)

    def __reduce_ex__(self, protocol):
        if self._compiled_step is not None:  # bound to this copy: see TwinsModel.__reduce_ex__
            raise TypeError("a with_compiled_step copy cannot be deep-copied or pickled: copy the original "
                            "module and call with_compiled_step on the copy")
        return super().__reduce_ex__(protocol)

    def with_compiled_step(self, **compile_kwargs) -> "IterativeRefinement":
        """A shallow copy (same submodules and parameters: see ``TwinsModel.with_compiled_regions``
        for what is shared) whose loop calls ``torch.compile(step, **compile_kwargs)``; this
        module stays uncompiled. The copy cannot be deep-copied or pickled."""
        twin = shallow_copy(self)
        twin._compiled_step = torch.compile(twin.step, **compile_kwargs)
        return twin


def shallow_copy(module: nn.Module) -> nn.Module:
    """A copy of ``module`` that shares its parameters, buffers and submodules, with its own
    submodule table (so a submodule can be swapped in the copy alone)."""
    twin = copy.copy(module)
    twin._modules = dict(module._modules)
    return twin
