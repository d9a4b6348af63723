"""OpenCL launchers of the pairwise squared differences (kernels: ``kernels/opencl/pairwise.cl``).

- forward ``pw_forward``: one work-item per (b, d, pixel) loops over the ``P = K(K-1)/2``
  pairs ``i < j`` (lexicographic) and writes channel ``p*D + d``;
- backward ``pw_backward``: one work-item per element of ``preds`` gathers
  ``sum_{j != k} 2 (x_k - x_j) g[p(min(j,k), max(j,k))]`` (no atomics, deterministic).
No limit on K.
"""

from __future__ import annotations

import torch

from twins_rt.ops import _opencl_runtime as rt

PROGRAM = "pairwise"


def forward(preds: torch.Tensor) -> torch.Tensor:
    """``(K, B, D, H, W)`` -> ``(B, P*D, H, W)``."""
    k, b, d, h, w = preds.shape
    p = k * (k - 1) // 2
    launch = rt.Launch(preds.device, preds.dtype, PROGRAM)
    out = launch.output((b, p * d, h, w))
    launch.run_1d("pw_forward", b * d * h * w, launch.input(preds), out, k, b, d, h * w)
    launch.finish()
    return out.tensor


def backward(grad: torch.Tensor, preds: torch.Tensor, *, needs_grad: tuple[bool, ...]) -> tuple[torch.Tensor | None]:
    """``grad`` ``(B, P*D, H, W)`` -> ``(gpreds,)`` of shape ``(K, B, D, H, W)``."""
    if not needs_grad[0]:
        return (None,)
    k, b, d, h, w = preds.shape
    launch = rt.Launch(preds.device, preds.dtype, PROGRAM)
    out = launch.output(tuple(preds.shape))
    launch.run_1d("pw_backward", preds.numel(), launch.input(preds), launch.input(grad), out, k, b, d, h * w)
    launch.finish()
    return (out.tensor,)


def unsupported(*, device: torch.device, dtype: torch.dtype, k: int, d: int) -> list[str]:
    """No input-specific limits beyond the device's (work-group of 64)."""
    return rt.device_reasons(device, dtype)
