"""All-pairs correlation volume: ``corr_volume(f1, f2, *, mode, backend=None)``.

See ``../shared/spec/ops.md`` section 1. Backends: ``torch`` (einsum / cuBLAS),
``warp`` and ``opencl`` (tiled kernels, hand-written backward).
"""

from __future__ import annotations

import torch

from twins_rt.ops import _checks
from twins_rt.ops._wiring import KernelCall, dispatch
from twins_rt.ops.corr_volume import reference


def corr_volume(f1: torch.Tensor, f2: torch.Tensor, *, mode: str, backend: str | None = None) -> torch.Tensor:
    """All-pairs correlation of two feature maps.

    Args:
        f1, f2: ``(B, C, H, W)`` features, same shape, dtype and device.
        mode: ``"stereo"``: ``V[b,h,i,j] = <f1[b,:,h,i], f2[b,:,h,j]> / sqrt(C)``, shape
            ``(B, H, W, W)``; ``"flow"``: ``V[b,h1,w1,h2,w2]``, shape ``(B, H, W, H, W)``.
        backend: ``"torch"``, ``"warp"``, ``"opencl"`` or ``None`` (auto).

    Returns the volume in the dtype of the inputs; gradients flow to ``f1`` and ``f2``.
    """
    _checks.tensor("f1", f1, ndim=4)
    _checks.tensor("f2", f2, ndim=4)
    _checks.same(("f1", "f2"), (f1, f2))
    _checks.mode(mode)
    return dispatch("corr_volume", backend, device=f1.device, dtype=f1.dtype,
                    features=dict(mode=mode, shape=tuple(f1.shape)),
                    reference=lambda: reference.corr_volume(f1, f2, mode=mode),
                    kernel=lambda _backend: KernelCall((f1, f2), dict(mode=mode)))
