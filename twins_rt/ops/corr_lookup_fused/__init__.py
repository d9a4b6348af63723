"""Fused correlation lookup without the volume.

``corr_lookup_fused(f1, f2, coords, num_levels, radius, *, mode, backend=None)`` returns
``corr_lookup(corr_pyramid(corr_volume(f1, f2, mode), L, mode), coords, r, mode)`` up to
float rounding, in O(B*C*H*W + output) memory. The target features are pooled in torch
(one cheap pooling per level; autograd carries the pooled gradients back to ``f2``), unless
the backend's kernels pool for this mode (``Backend.pooled_fused_modes``: Warp and OpenCL
stereo, which then get ``f2`` itself and ``num_levels``); the kernels correlate ``f1`` with the pooled
levels only at the ``2r+2`` (stereo) or ``(2r+2)**2`` (flow) integer positions each window
needs. ``coords`` gets no gradient.
Non-finite / huge coordinates follow ``corr_lookup``'s policy (NaN or +-Inf: NaN output,
no gradient; huge finite: 0). ``C = 0`` raises ``ValueError`` in every backend.
"""

from __future__ import annotations

import torch

from twins_rt.ops import _checks
from twins_rt.ops._registry import BACKENDS
from twins_rt.ops._wiring import KernelCall, dispatch
from twins_rt.ops.corr_lookup import check_coords_dtype
from twins_rt.ops.corr_lookup_fused import reference


def corr_lookup_fused(f1: torch.Tensor, f2: torch.Tensor, coords: torch.Tensor, num_levels: int,
                      radius: int, *, mode: str, backend: str | None = None) -> torch.Tensor:
    """Correlation-pyramid lookup computed straight from features.

    Args:
        f1, f2: ``(B, C, H, W)`` target / source features (same shape, dtype, device).
        coords: stereo ``(B, 1, H, W)`` / flow ``(B, 2, H, W)`` level-0 target positions
            (a constant: no gradient).
        num_levels: pyramid levels ``L >= 1``.
        radius: window half-size ``r >= 0``.

    Returns the tensor :func:`corr_lookup` would return. Gradients flow to ``f1``, ``f2``.
    """
    _checks.mode(mode)
    _checks.tensor("f1", f1, ndim=4)
    _checks.tensor("f2", f2, ndim=4)
    _checks.same(("f1", "f2"), (f1, f2))
    _checks.tensor("coords", coords, ndim=4)
    _checks.dim("coords", coords, 1, 1 if mode == "stereo" else 2, f"{mode} coordinates")
    if coords.device != f1.device:
        raise ValueError(f"coords must be on the device of f1 ({f1.device}), got {coords.device}")
    check_coords_dtype(coords, f1.dtype, "f1")
    if coords.shape[0] != f1.shape[0] or coords.shape[2:] != f1.shape[2:]:
        raise ValueError(f"coords must be (B, {coords.shape[1]}, H, W) = "
                         f"{(f1.shape[0], coords.shape[1], *f1.shape[2:])} to match f1, got {tuple(coords.shape)}")
    _checks.non_negative_int("num_levels", num_levels, minimum=1)
    _checks.non_negative_int("radius", radius)

    def kernel(chosen: str) -> KernelCall:
        if mode in BACKENDS[chosen].pooled_fused_modes:
            reference.check_pool_size(f2, num_levels, mode=mode)
            return KernelCall((f1, coords.detach(), f2), dict(radius=radius, mode=mode, num_levels=num_levels))
        return KernelCall((f1, coords.detach(), *reference.pool_targets(f2, num_levels, mode=mode)),
                          dict(radius=radius, mode=mode))

    return dispatch("corr_lookup_fused", backend, device=f1.device, dtype=f1.dtype,
                    features=dict(mode=mode, radius=radius, num_levels=num_levels, channels=f1.shape[1]),
                    reference=lambda: reference.fused_lookup_torch(f1, f2, coords, num_levels, radius, mode=mode),
                    kernel=kernel)
