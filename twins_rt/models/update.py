"""RAFT-Stereo's update block for three GRU levels: motion encoder, ConvGRUs, delta and mask heads.

Decisions where paper / spec are silent (RAFT-Stereo defaults unless said otherwise):

- Three GRU levels at strides 4 / 8 / 16, 128 channels each; each iteration updates the
  stride-16 GRU, then stride 8, then stride 4 (RAFT-Stereo without slow-fast). Only the
  stride-4 GRU reads the motion features (all pyramid levels); the coarser ones read the
  pooled / upsampled neighbouring hidden states, as in RAFT-Stereo. (The paper's Eq. (3)
  writes ``F_j^c`` per level; RAFT-Stereo's wiring is what the spec asks for.)
- Motion encoder widths: RAFT-Stereo's (64/64/64/64) for stereo, RAFT's (256/192/128/64)
  for flow, whose 2D lookup has 9x more channels.
- ``ConvGRU`` and ``UpdateBlock`` merge convolutions RAFT-Stereo keeps apart; state dicts in
  RAFT-Stereo's layout still load: the load hooks convert them with the key upgrades of
  :mod:`twins_rt._state`, where every reader of weights files finds them too.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from twins_rt._state import upgrade_gru_keys, upgrade_update_block_keys


class MotionEncoder(nn.Module):
    """Correlation + current correspondence -> ``out_dim`` motion features (last D = the state)."""

    def __init__(self, corr_channels: int, state_dim: int, out_dim: int = 128, *, wide: bool = False) -> None:
        super().__init__()
        c1, c2, f1, f2 = (256, 192, 128, 64) if wide else (64, 64, 64, 64)
        self.convc1 = nn.Conv2d(corr_channels, c1, 1)
        self.convc2 = nn.Conv2d(c1, c2, 3, padding=1)
        self.convf1 = nn.Conv2d(state_dim, f1, 7, padding=3)
        self.convf2 = nn.Conv2d(f1, f2, 3, padding=1)
        self.conv = nn.Conv2d(c2 + f2, out_dim - state_dim, 3, padding=1)

    def forward(self, state: torch.Tensor, corr: torch.Tensor) -> torch.Tensor:
        cor = F.relu(self.convc2(F.relu(self.convc1(corr))))
        flo = F.relu(self.convf2(F.relu(self.convf1(state))))
        out = F.relu(self.conv(torch.cat([cor, flo], dim=1)))
        return torch.cat([out, state], dim=1)


class ConvGRU(nn.Module):
    """RAFT-Stereo's ConvGRU with context biases ``cz, cr, cq``.

    The update and reset gates share one convolution (``convzr``, 2 x hidden outputs: the
    weights of RAFT-Stereo's ``convz`` and ``convr`` stacked) and the blend is one
    ``lerp``: the same function with 8 fewer ops per GRU call, which matters because the
    eager forward is bound by launches (3 GRUs x 12 iterations). Old state dicts with
    separate ``convz`` / ``convr`` still load (stacked on the fly).
    """

    def __init__(self, hidden_dim: int, input_dim: int, kernel_size: int = 3) -> None:
        super().__init__()
        p = kernel_size // 2
        self.hidden_dim = hidden_dim
        self.convzr = nn.Conv2d(hidden_dim + input_dim, 2 * hidden_dim, kernel_size, padding=p)
        self.convq = nn.Conv2d(hidden_dim + input_dim, hidden_dim, kernel_size, padding=p)

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        upgrade_gru_keys(state_dict, prefix)
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    def forward(self, h: torch.Tensor, context: tuple[torch.Tensor, torch.Tensor, torch.Tensor],
                *inputs: torch.Tensor) -> torch.Tensor:
        """``context`` = (czr, cq): the z and r biases stacked along channels, then q's; a
        3-tuple (cz, cr, cq) is accepted too."""
        czr, cq = (torch.cat(context[:2], dim=1), context[2]) if len(context) == 3 else context
        zr = torch.sigmoid(self.convzr(torch.cat([h, *inputs], dim=1)) + czr)
        z, r = zr.split(self.hidden_dim, dim=1)
        q = torch.tanh(self.convq(torch.cat([r * h, *inputs], dim=1)) + cq)
        # Under autocast the gates come out of the convolutions in half precision; the blend
        # keeps the hidden state's dtype (no-op casts when the loop runs in one dtype, as
        # IterativeRefinement arranges).
        return torch.lerp(h, q.to(h.dtype), z.to(h.dtype))  # (1 - z) * h + z * q


def _pool2x(x: torch.Tensor) -> torch.Tensor:
    return F.avg_pool2d(x, 3, stride=2, padding=1)


def _interp(x: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    """Bilinear resize in ``x``'s own dtype: CUDA autocast would run ``upsample_bilinear2d``
    in float32 and return float32 (two casts per call, and a float32 input to the next
    GRU's concatenation); hidden states are tanh-bounded, so half precision is exact enough."""
    with torch.autocast(device_type=x.device.type, enabled=False):
        return F.interpolate(x, like.shape[2:], mode="bilinear", align_corners=True)


class UpdateBlock(nn.Module):
    """RAFT-Stereo's ``BasicMultiUpdateBlock`` for 3 levels: GRUs, delta head, mask head.

    The delta and mask heads both start with a 3x3 convolution of ``h04`` to 256 channels;
    those two are one convolution here (``heads``, 512 outputs: the delta head's 256, then
    the mask head's), followed by ``delta_out`` and ``mask_out``: the same function with one
    convolution fewer per iteration, and a wider one (a GEMM with N = 512) that fills a GPU
    better at batch 1. Trade-off: at batch > 1 (NCHW) or in channels-last the two halves are
    strided views, so each second convolution copies its half first; under torch.compile the
    ReLU that precedes them is that copy. State dicts with RAFT-Stereo's ``delta_head`` /
    ``mask_head`` sequentials still load (:func:`twins_rt._state.upgrade_state_dict`); an optimizer state saved
    before this change no longer matches the parameter list.
    """

    def __init__(self, *, corr_channels: int, state_dim: int, hidden_dim: int = 128, wide_motion: bool = False,
                 factor: int = 4) -> None:
        super().__init__()
        self.encoder = MotionEncoder(corr_channels, state_dim, hidden_dim, wide=wide_motion)
        self.gru04 = ConvGRU(hidden_dim, hidden_dim + hidden_dim)
        self.gru08 = ConvGRU(hidden_dim, hidden_dim + hidden_dim)
        self.gru16 = ConvGRU(hidden_dim, hidden_dim)
        self.heads = nn.Conv2d(hidden_dim, 2 * 256, 3, padding=1)
        self.delta_out = nn.Conv2d(256, state_dim, 3, padding=1)
        self.mask_out = nn.Conv2d(256, factor * factor * 9, 1)

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        upgrade_update_block_keys(state_dict, prefix)
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    def forward(self, hidden: list[torch.Tensor], context: list[tuple], corr: torch.Tensor, state: torch.Tensor
                ) -> tuple[list[torch.Tensor], torch.Tensor, torch.Tensor]:
        h04, h08, h16 = hidden
        h16 = self.gru16(h16, context[2], _pool2x(h08))
        h08 = self.gru08(h08, context[1], _pool2x(h04), _interp(h16, h08))
        h04 = self.gru04(h04, context[0], self.encoder(state, corr), _interp(h08, h04))
        d, m = F.relu(self.heads(h04)).split(256, dim=1)
        return [h04, h08, h16], self.delta_out(d), 0.25 * self.mask_out(m)
