"""RAFT-Stereo's correlation block on ``twins_rt.ops``: volume + pyramid + lookup, or the fused lookup.

Decisions where paper / spec are silent:

- ``impl="auto"`` picks the fused (no-volume) lookup for flow, whose all-pairs volume rarely
  fits, and for stereo whenever volume + pyramid would exceed ``memory_budget_mb``.
- Lookup positions are detached and float32 for half-precision features (:func:`_coords_for`).
- With ``fp32`` (the default, as RAFT-Stereo) the correlation runs in float32 under autocast.
"""

from __future__ import annotations

import torch
from torch import nn

from twins_rt import ops
from twins_rt.models._backends import OpsModule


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
            # contiguous once here: the op makes its inputs contiguous at every call, and the
            # features arrive as strided views, so each iteration copied both (two copies per
            # iteration in the H200 breakdown of the compiled Tiny forward)
            f1, f2 = f1.contiguous(), f2.contiguous()
            # the pooling of f2 the lookup's kernels would make at every iteration, made once (D-70)
            levels = ops.corr_lookup_fused_levels(f2, self.num_levels, self.radius, mode=self.mode,
                                                  backend=self.backend_for("corr_lookup_fused"))
            self._state = ("fused", f1, f2, levels)
        return impl

    @property
    def prepared(self) -> tuple:
        """What :meth:`prepare` made: ``("volume", pyramid)`` or ``("fused", f1, f2, levels)``
        (``levels``: ``corr_lookup_fused_levels``' buffer or ``None``), for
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
        _, f1, f2, levels = prepared
        return ops.corr_lookup_fused(f1, f2, _coords_for(coords, f1.dtype), self.num_levels, self.radius,
                                     mode=self.mode, backend=self.backend_for("corr_lookup_fused"),
                                     target_levels=levels)

    def release(self) -> None:
        self._state = None
