"""Geometric vision stream: correlation, RAFT-Stereo multi-level ConvGRU refinement, convex upsampling.

Decisions where paper / spec are silent (RAFT-Stereo defaults unless said otherwise):

- Three GRU levels at strides 4 / 8 / 16, 128 channels each; each iteration updates the
  stride-16 GRU, then stride 8, then stride 4 (RAFT-Stereo without slow-fast). Only the
  stride-4 GRU reads the motion features (all pyramid levels); the coarser ones read the
  pooled / upsampled neighbouring hidden states, as in RAFT-Stereo. (The paper's Eq. (3)
  writes ``F_j^c`` per level; RAFT-Stereo's wiring is what the spec asks for.)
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
- Motion encoder widths: RAFT-Stereo's (64/64/64/64) for stereo, RAFT's (256/192/128/64)
  for flow, whose 2D lookup has 9x more channels.
- Convex upsampling x4 from a mask head on the stride-4 hidden state (scaled by 0.25).
"""

from __future__ import annotations

import copy

import torch
import torch.nn.functional as F
from torch import nn

from twins_rt import ops
from twins_rt.models._backends import OpsModule


class ConvAlign(nn.Sequential):
    """Eq. (2) of the paper: ``ReLU(GroupNorm(Conv1x1(x)))``."""

    def __init__(self, in_dim: int, out_dim: int, groups: int = 8) -> None:
        super().__init__(nn.Conv2d(in_dim, out_dim, 1), nn.GroupNorm(groups, out_dim), nn.ReLU(inplace=True))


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


def _coords_for(coords: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    """Detached lookup positions: float32 for half-precision features (the ops sample in
    float32 then; float16 positions would be 0.25 px coarse above x = 256), else ``dtype``."""
    coords = coords.detach()
    return coords.float() if dtype in (torch.float16, torch.bfloat16) else coords.to(dtype)


class CorrBlock(OpsModule, nn.Module):
    """RAFT-Stereo's correlation protocol: ``prepare(f1, f2)`` once, then ``lookup(coords)``.

    ``impl="volume"`` builds ``corr_volume`` + ``corr_pyramid`` once and calls
    ``corr_lookup`` per iteration; ``impl="fused"`` calls ``corr_lookup_fused`` per iteration
    (no volume). ``auto`` picks fused for flow, and for stereo whenever volume + pyramid
    would exceed ``memory_budget_mb``. Every op call uses ``self.backend_for(op)``.
    """

    def __init__(self, *, mode: str, num_levels: int, radius: int, impl: str = "auto",
                 memory_budget_mb: float = 1024.0, fp32: bool = True) -> None:
        super().__init__()
        self.mode, self.num_levels, self.radius = mode, num_levels, radius
        self.impl, self.memory_budget_mb, self.fp32 = impl, memory_budget_mb, fp32
        self._state: tuple | None = None

    @property
    def out_channels(self) -> int:
        win = 2 * self.radius + 1
        return self.num_levels * (win if self.mode == "stereo" else win * win)

    def volume_bytes(self, f1: torch.Tensor) -> int:
        b, _, h, w = f1.shape
        elem = 4 if self.fp32 else f1.element_size()
        per_level = b * h * w * (w if self.mode == "stereo" else h * w)
        return int(per_level * elem * (2.0 if self.mode == "stereo" else 4.0 / 3.0))

    def choose_impl(self, f1: torch.Tensor) -> str:
        if self.impl != "auto":
            return self.impl
        if self.mode == "flow":
            return "fused"
        return "fused" if self.volume_bytes(f1) > self.memory_budget_mb * 2**20 else "volume"

    def _autocast_off(self, t: torch.Tensor):
        """With ``fp32``, autocast is disabled around the ops (else the torch reference's einsum
        would run in half precision again)."""
        return torch.autocast(device_type=t.device.type, enabled=not self.fp32)

    def prepare(self, f1: torch.Tensor, f2: torch.Tensor) -> str:
        with self._autocast_off(f1):
            return self._prepare(f1, f2)

    def lookup(self, coords: torch.Tensor) -> torch.Tensor:
        with self._autocast_off(coords):
            return self._lookup(coords)

    def _prepare(self, f1: torch.Tensor, f2: torch.Tensor) -> str:
        if self.fp32:
            f1, f2 = f1.float(), f2.float()
        impl = self.choose_impl(f1)
        if impl == "volume":
            volume = ops.corr_volume(f1, f2, mode=self.mode, backend=self.backend_for("corr_volume"))
            self._state = ("volume", ops.corr_pyramid(volume, self.num_levels, mode=self.mode))
        else:
            self._state = ("fused", f1, f2)
        return impl

    @property
    def prepared(self) -> tuple:
        """What :meth:`prepare` made: ``("volume", pyramid)`` or ``("fused", f1, f2)``, for
        :meth:`lookup_from` (a compiled refinement step takes it as an explicit input)."""
        if self._state is None:
            raise RuntimeError("CorrBlock.lookup called before prepare(f1, f2)")
        return self._state

    def lookup_from(self, prepared: tuple, coords: torch.Tensor) -> torch.Tensor:
        """:meth:`lookup` on an explicit :attr:`prepared` state."""
        with self._autocast_off(coords):
            return self._lookup_from(prepared, coords)

    def _lookup(self, coords: torch.Tensor) -> torch.Tensor:
        return self._lookup_from(self.prepared, coords)

    def _lookup_from(self, prepared: tuple, coords: torch.Tensor) -> torch.Tensor:
        if prepared[0] == "volume":
            pyramid = prepared[1]
            return ops.corr_lookup(pyramid, _coords_for(coords, pyramid[0].dtype), self.radius,
                                   mode=self.mode, backend=self.backend_for("corr_lookup"))
        _, f1, f2 = prepared
        return ops.corr_lookup_fused(f1, f2, _coords_for(coords, f1.dtype), self.num_levels, self.radius,
                                     mode=self.mode, backend=self.backend_for("corr_lookup_fused"))

    def release(self) -> None:
        self._state = None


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
        _upgrade_gru(state_dict, prefix)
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


def _stack_old(state: dict, prefix: str, parts: tuple[str, ...], new: str) -> None:
    """In place: ``prefix + part + kind`` tensors of every part, stacked along dim 0 into
    ``prefix + new + kind`` (kind = weight, bias), when all parts are there and ``new`` is not."""
    for kind in ("weight", "bias"):
        keys = [f"{prefix}{part}{kind}" for part in parts]
        if all(k in state for k in keys) and f"{prefix}{new}{kind}" not in state:
            state[f"{prefix}{new}{kind}"] = torch.cat([state.pop(k) for k in keys])


def _upgrade_gru(state: dict, prefix: str) -> None:
    """In place: RAFT-Stereo's ``convz`` / ``convr`` keys under ``prefix`` -> ``convzr``."""
    _stack_old(state, prefix, ("convz.", "convr."), "convzr.")


#: RAFT-Stereo's update-block layout (old key part) -> :class:`UpdateBlock`'s second convolutions
_OLD_HEAD_OUT = {"delta_head.2.": "delta_out.", "mask_head.2.": "mask_out."}


def _upgrade_heads(state: dict, prefix: str) -> None:
    """In place: RAFT-Stereo's ``delta_head`` / ``mask_head`` keys under ``prefix`` -> ``heads``,
    ``delta_out``, ``mask_out``."""
    _stack_old(state, prefix, ("delta_head.0.", "mask_head.0."), "heads.")
    for old, new in _OLD_HEAD_OUT.items():
        for kind in ("weight", "bias"):
            if f"{prefix}{old}{kind}" in state and f"{prefix}{new}{kind}" not in state:
                state[f"{prefix}{new}{kind}"] = state.pop(f"{prefix}{old}{kind}")


def upgrade_state_dict(state: dict) -> dict:
    """A copy of ``state`` with the layouts this module replaced converted, wherever they sit
    (RAFT-Stereo's separate ``convz`` / ``convr`` and ``delta_head`` / ``mask_head``); the
    modules' load hooks do the same, and checkpoint checks (``_state.check_state_fits``)
    compare key names after this."""
    out = dict(state)
    for key in list(state):
        for marker, upgrade in (("convz.weight", _upgrade_gru), ("delta_head.0.weight", _upgrade_heads)):
            if isinstance(key, str) and key.endswith(marker) and (key == marker or key[-len(marker) - 1] == "."):
                upgrade(out, key[: -len(marker)])
    return out


def _gate_biases(zqr: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Split a context conv's [z | r | q] output channels into the (czr, cq) views ConvGRU takes."""
    h = zqr.shape[1] // 3
    return zqr[:, : 2 * h], zqr[:, 2 * h:]


def _pool2x(x: torch.Tensor) -> torch.Tensor:
    return F.avg_pool2d(x, 3, stride=2, padding=1)


def _interp(x: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    """Bilinear resize in ``x``'s own dtype: CUDA autocast would run ``upsample_bilinear2d``
    in float32 and return float32 (two casts per call, and a float32 input to the next
    GRU's concatenation); hidden states are tanh-bounded, so half precision is exact enough."""
    with torch.autocast(device_type=x.device.type, enabled=False):
        return F.interpolate(x, like.shape[2:], mode="bilinear", align_corners=True)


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


class UpdateBlock(nn.Module):
    """RAFT-Stereo's ``BasicMultiUpdateBlock`` for 3 levels: GRUs, delta head, mask head.

    The delta and mask heads both start with a 3x3 convolution of ``h04`` to 256 channels;
    those two are one convolution here (``heads``, 512 outputs: the delta head's 256, then
    the mask head's), followed by ``delta_out`` and ``mask_out``: the same function with one
    convolution fewer per iteration, and a wider one (a GEMM with N = 512) that fills a GPU
    better at batch 1. Trade-off: at batch > 1 (NCHW) or in channels-last the two halves are
    strided views, so each second convolution copies its half first; under torch.compile the
    ReLU that precedes them is that copy. State dicts with RAFT-Stereo's ``delta_head`` /
    ``mask_head`` sequentials still load (:func:`upgrade_state_dict`); an optimizer state saved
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
        _upgrade_heads(state_dict, prefix)
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    def forward(self, hidden: list[torch.Tensor], context: list[tuple], corr: torch.Tensor, state: torch.Tensor
                ) -> tuple[list[torch.Tensor], torch.Tensor, torch.Tensor]:
        h04, h08, h16 = hidden
        h16 = self.gru16(h16, context[2], _pool2x(h08))
        h08 = self.gru08(h08, context[1], _pool2x(h04), _interp(h16, h08))
        h04 = self.gru04(h04, context[0], self.encoder(state, corr), _interp(h08, h04))
        d, m = F.relu(self.heads(h04)).split(256, dim=1)
        return [h04, h08, h16], self.delta_out(d), 0.25 * self.mask_out(m)


# ---------------------------------------------------------------- RAFT-Stereo's own encoders
def _norm(kind: str, dim: int) -> nn.Module:
    if kind == "batch":
        return nn.BatchNorm2d(dim)
    if kind == "instance":
        return nn.InstanceNorm2d(dim)
    if kind == "group":
        return nn.GroupNorm(dim // 8, dim)
    raise ValueError(f"norm must be 'batch', 'instance' or 'group', got {kind!r}")


class ResidualBlock(nn.Module):
    def __init__(self, in_dim: int, dim: int, norm: str, stride: int = 1) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(in_dim, dim, 3, padding=1, stride=stride)
        self.conv2 = nn.Conv2d(dim, dim, 3, padding=1)
        self.norm1, self.norm2 = _norm(norm, dim), _norm(norm, dim)
        self.down = None
        if stride != 1 or in_dim != dim:
            self.down = nn.Sequential(nn.Conv2d(in_dim, dim, 1, stride=stride), _norm(norm, dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = F.relu(self.norm1(self.conv1(x)))
        y = F.relu(self.norm2(self.conv2(y)))
        return F.relu((x if self.down is None else self.down(x)) + y)


def _layer(in_dim: int, dim: int, norm: str, stride: int) -> nn.Sequential:
    return nn.Sequential(ResidualBlock(in_dim, dim, norm, stride), ResidualBlock(dim, dim, norm, 1))


class FeatureEncoder(nn.Module):
    """RAFT-Stereo's ``BasicEncoder`` (instance norm, stride 4, 256 channels): correlation features."""

    def __init__(self, out_dim: int = 256, norm: str = "instance") -> None:
        super().__init__()
        self.stem = nn.Sequential(nn.Conv2d(3, 64, 7, padding=3), _norm(norm, 64), nn.ReLU(inplace=True))
        self.layers = nn.Sequential(_layer(64, 64, norm, 1), _layer(64, 96, norm, 2), _layer(96, 128, norm, 2))
        self.out = nn.Conv2d(128, out_dim, 1)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        return self.out(self.layers(self.stem(2 * images - 1)))


class ContextEncoder(nn.Module):
    """RAFT-Stereo's ``MultiBasicEncoder`` (batch norm): (hidden, context) at strides 4, 8, 16."""

    def __init__(self, dim: int = 128, norm: str = "batch") -> None:
        super().__init__()
        self.stem = nn.Sequential(nn.Conv2d(3, 64, 7, padding=3), _norm(norm, 64), nn.ReLU(inplace=True))
        self.trunk = nn.Sequential(_layer(64, 64, norm, 1), _layer(64, 96, norm, 2), _layer(96, 128, norm, 2))
        self.down08 = _layer(128, 128, norm, 2)
        self.down16 = _layer(128, 128, norm, 2)
        self.heads = nn.ModuleList()
        for level in range(3):
            pair = nn.ModuleList()
            for _ in range(2):  # hidden, context
                if level < 2:
                    pair.append(nn.Sequential(ResidualBlock(128, 128, norm), nn.Conv2d(128, dim, 3, padding=1)))
                else:
                    pair.append(nn.Conv2d(128, dim, 3, padding=1))
            self.heads.append(pair)

    def forward(self, images: torch.Tensor) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
        x04 = self.trunk(self.stem(2 * images - 1))
        x08 = self.down08(x04)
        x16 = self.down16(x08)
        hidden, context = [], []
        for x, (hh, ch) in zip((x04, x08, x16), self.heads):
            hidden.append(torch.tanh(hh(x)))
            context.append(F.relu(ch(x)))
        return hidden, context


# ---------------------------------------------------------------- the refinement loop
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
