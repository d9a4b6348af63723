"""Warp launchers of the correlation volume (kernels: ``kernels/warp/corr_volume.py``).

Both modes are batched GEMMs on 4-D ``(B, H, rows, cols)`` views of the NCHW tensors:
stereo multiplies, per image row ``(b, h)``, ``f1[b,:,h,:]^T (W x C)`` by
``f2[b,:,h,:] (C x W)``; flow treats the image as one ``HW x HW`` product (``H = 1``).
Gradients: ``g1 = s * f2 @ G^T`` and ``g2 = s * f1 @ G`` per batch entry, written straight
into NCHW gradient tensors through strided views. float16 accumulates in float32.
"""

from __future__ import annotations

import math

import torch

from twins_rt.ops import _warp_runtime as rt
from twins_rt.ops.corr_volume.reference import check_channels


def _views(f: torch.Tensor, mode: str) -> torch.Tensor:
    """``(B, C, H, W)`` -> stereo ``(B, H, C, W)`` view, flow ``(B, 1, C, H*W)``."""
    b, c, h, w = f.shape
    if mode == "stereo":
        return f.permute(0, 2, 1, 3)
    if mode == "flow":
        return f.reshape(b, 1, c, h * w)
    raise ValueError(f"mode must be 'stereo' or 'flow', got {mode!r}")


def _volume_view(v: torch.Tensor, mode: str, shape: tuple[int, ...]) -> torch.Tensor:
    b, c, h, w = shape
    return v if mode == "stereo" else v.reshape(b, 1, h * w, h * w)


def forward(f1: torch.Tensor, f2: torch.Tensor, *, mode: str) -> torch.Tensor:
    """``(B,C,H,W) x 2`` -> stereo ``(B,H,W,W)`` / flow ``(B,H,W,H,W)``, times ``1/sqrt(C)``."""
    check_channels(f1)
    g = rt.kernels("corr_volume")
    b, c, h, w = f1.shape
    out_shape = (b, h, w, w) if mode == "stereo" else (b, h, w, h, w)
    out = torch.empty(out_shape, device=f1.device, dtype=f1.dtype)
    a4, b4, c4 = _views(f1, mode), _views(f2, mode), _volume_view(out, mode, f1.shape)
    rt.launch_tiled(g.gemm_tn, (a4.shape[0] * a4.shape[1], rt.cdiv(c4.shape[2], g.TILE_M), rt.cdiv(c4.shape[3], g.TILE_N)),
                    [rt.arr(a4), rt.arr(b4), rt.arr(c4), rt.acc(f1.dtype, 1.0 / math.sqrt(c))], f1.device)
    return out


def backward(grad: torch.Tensor, f1: torch.Tensor, f2: torch.Tensor, *, needs_grad: tuple[bool, ...],
             mode: str) -> tuple[torch.Tensor | None, torch.Tensor | None]:
    """``(g1, g2)`` with ``g1 = s * f2 @ G^T``, ``g2 = s * f1 @ G`` per row / image."""
    g = rt.kernels("corr_volume")
    b, c, h, w = f1.shape
    scale = rt.acc(f1.dtype, 1.0 / math.sqrt(c))
    g4 = _volume_view(grad, mode, f1.shape)
    nb = g4.shape[0] * g4.shape[1]
    g1 = g2 = None
    if needs_grad[0]:
        g1 = torch.empty_like(f1)
        o4 = _views(g1, mode)
        rt.launch_tiled(g.gemm_nt, (nb, rt.cdiv(o4.shape[2], g.TILE_M), rt.cdiv(o4.shape[3], g.TILE_N)),
                        [rt.arr(_views(f2, mode)), rt.arr(g4), rt.arr(o4), scale], f1.device)
    if needs_grad[1]:
        g2 = torch.empty_like(f2)
        o4 = _views(g2, mode)
        rt.launch_tiled(g.gemm_nn, (nb, rt.cdiv(o4.shape[2], g.TILE_M), rt.cdiv(o4.shape[3], g.TILE_N)),
                        [rt.arr(_views(f1, mode)), rt.arr(g4), rt.arr(o4), scale], f1.device)
    return g1, g2


def unsupported(*, device: torch.device, dtype: torch.dtype, mode: str, shape: tuple[int, ...]) -> list[str]:
    """Warp's 32-bit indexing: launch dimensions are int32, and each index term ``i * stride``
    is formed in 32-bit bytes (``_warp_runtime.int32_offset_problem``), so the volume views
    the GEMMs write (stereo ``(B, H, W, W)``, flow ``(B, 1, HW, HW)``) must span < 2 GiB in
    every dimension. Decision: checked on the whole volume's bytes (a bound on every
    dimension's span), so auto selection takes torch before any launch would be refused."""
    b, c, h, w = shape
    rows = w if mode == "stereo" else h * w
    entries = rows * rows * (b * h if mode == "stereo" else b)
    nbytes = entries * torch.empty((), dtype=dtype).element_size()
    if entries >= rt.INT32_LIMIT or nbytes >= rt.INT32_LIMIT:
        return [f"the volume of {shape} is {nbytes / 2**30:.1f} GiB, past Warp's 32-bit offsets (< 2 GiB); "
                f"use corr_lookup_fused"]
    return []
