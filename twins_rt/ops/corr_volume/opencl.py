"""OpenCL launchers of the correlation volume (kernels: ``kernels/opencl/corr_volume.cl``).

Forward and both gradients are one tiled GEMM kernel (``gemm_strided``, 64 x 64 tiles,
16 x 16 work-items with 4 x 4 outputs each, K steps of 16 through ``__local`` memory) with different strides:

- stereo, per (b, h): ``V = F1^T F2 / sqrt(C)`` with ``F1, F2`` the ``C x W`` slices;
  ``g1 = F2 G^T / sqrt(C)``, ``g2 = F1 G / sqrt(C)``;
- flow, per b: the same with ``C x (H*W)`` slices.
"""

from __future__ import annotations

import math

import torch

from twins_rt.ops import _opencl_runtime as rt
from twins_rt.ops.corr_volume.reference import check_channels

_PROGRAM = "corr_volume"
_LOCAL = (16, 16, 1)
_TILE = 64


def _geometry(shape: tuple[int, ...], mode: str) -> tuple[int, int, int]:
    """``(nz1, nz2, N)``: batch counts and the positions per correlated slice."""
    b, _, h, w = shape
    if mode == "stereo":
        return b, h, w
    if mode == "flow":
        return b, 1, h * w
    raise ValueError(f"mode must be 'stereo' or 'flow', got {mode!r}")


def _gemm(launch: rt.Launch, a, b, out, *, m: int, n: int, k: int, alpha: float, nz1: int, nz2: int,
          a_str: tuple[int, int, int, int], b_str: tuple[int, int, int, int],
          o_str: tuple[int, int, int, int]) -> None:
    grid = (-(-n // _TILE) * _LOCAL[0], -(-m // _TILE) * _LOCAL[1], nz1 * nz2)
    launch.run("gemm_strided", grid, _LOCAL, a, b, out, m, n, k, alpha, nz2, *a_str, *b_str, *o_str)


def forward(f1: torch.Tensor, f2: torch.Tensor, *, mode: str) -> torch.Tensor:
    """``f1, f2`` ``(B, C, H, W)`` -> stereo ``(B, H, W, W)`` / flow ``(B, H, W, H, W)``."""
    check_channels(f1)
    bsz, c, h, w = f1.shape
    nz1, nz2, n = _geometry(tuple(f1.shape), mode)
    hw, chw = h * w, c * h * w
    s2 = w if mode == "stereo" else 0  # offset of row h inside a feature map
    out_shape = (bsz, h, w, w) if mode == "stereo" else (bsz, h, w, h, w)
    launch = rt.Launch(f1.device, f1.dtype, _PROGRAM)
    out = launch.output(out_shape, zero=c == 0)
    _gemm(launch, launch.input(f1), launch.input(f2), out, m=n, n=n, k=c,
          alpha=1.0 / math.sqrt(c) if c else 0.0, nz1=nz1, nz2=nz2,
          a_str=(1, hw, chw, s2), b_str=(hw, 1, chw, s2), o_str=(n, 1, nz2 * n * n, n * n))
    launch.finish()
    return out.tensor


def backward(grad: torch.Tensor, f1: torch.Tensor, f2: torch.Tensor, *,
             needs_grad: tuple[bool, ...], mode: str) -> tuple[torch.Tensor | None, torch.Tensor | None]:
    """``g1[c, i] = sum_j G[i, j] f2[c, j] / sqrt(C)``, ``g2[c, j] = sum_i G[i, j] f1[c, i] / sqrt(C)``."""
    bsz, c, h, w = f1.shape
    nz1, nz2, n = _geometry(tuple(f1.shape), mode)
    hw, chw = h * w, c * h * w
    s2 = w if mode == "stereo" else 0
    alpha = 1.0 / math.sqrt(c) if c else 0.0
    launch = rt.Launch(f1.device, f1.dtype, _PROGRAM)
    g = launch.input(grad)
    g_str = (nz2 * n * n, n * n)
    outs: list[rt.Output | None] = [None, None]
    for idx, (other, transpose) in enumerate(((f2, True), (f1, False))):
        if not needs_grad[idx]:
            continue
        out = outs[idx] = launch.output(tuple(f1.shape))
        # A = the other feature map (C x N, a_sm = HW, a_sk = 1); B = G or G^T (N x N).
        b_str = (1, n, *g_str) if transpose else (n, 1, *g_str)
        _gemm(launch, launch.input(other), g, out, m=c, n=n, k=n, alpha=alpha, nz1=nz1, nz2=nz2,
              a_str=(hw, 1, chw, s2), b_str=b_str, o_str=(hw, 1, chw, s2))
    launch.finish()
    return tuple(None if o is None else o.tensor for o in outs)  # type: ignore[return-value]


def unsupported(*, device: torch.device, dtype: torch.dtype, mode: str, shape: tuple[int, ...]) -> list[str]:
    """Device limits: work-group 256, 16.6 KiB (fp64) of local memory, the volume's allocation."""
    bsz, _, h, w = shape
    numel = bsz * h * w * (w if mode == "stereo" else h * w)
    itemsize = 8 if dtype == torch.float64 else 4
    return rt.device_reasons(device, dtype, work_group=_LOCAL[0] * _LOCAL[1],
                             local_mem_bytes=2 * 16 * (_TILE + 1) * itemsize, alloc_bytes=numel * itemsize)
