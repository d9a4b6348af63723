"""OpenCL launchers of the fused pairwise differences + 1x1 convolution
(kernels: ``kernels/opencl/pairwise.cl``). The ``P*D`` channels are never allocated.

- forward ``pwl_forward``: one work-item per (b, o, pixel) keeps the pixel's ``K*D``
  values in private memory and accumulates ``W[o, p*D+d] (x_i - x_j)**2`` over the pairs;
- ``pwl_backward_preds``: one work-item per pixel; for each pair channel the gradient of
  the squared difference ``sum_o W[o, c] g[b, o, pixel]`` is formed on the fly and pushed
  onto ``x_i`` / ``x_j`` in private accumulators;
- ``pwl_backward_weight``: partial sums per chunk of ``_PIXELS_PER_CHUNK`` pixels (all
  batches flattened), one work-item per (chunk, o, c) with ``c = P*D`` the bias column,
  then ``sum_chunks`` adds the chunks in fixed order (deterministic, no atomics).

Limit: ``K*D <= MAX_KD`` (128; the private arrays are sized at build time).
"""

from __future__ import annotations

import torch

from twins_rt.ops import _opencl_runtime as rt
from twins_rt.ops.pairwise_sqdiff.opencl import PROGRAM

MAX_KD = 128  # must match the default of MAX_KD in pairwise.cl
_PIXELS_PER_CHUNK = 256


def forward(preds: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None) -> torch.Tensor:
    """``preds (K,B,D,H,W)``, ``weight (O, P*D)``, ``bias (O,)|None`` -> ``(B, O, H, W)``."""
    k, b, d, h, w = preds.shape
    o = weight.shape[0]
    _check_kd(k, d)
    launch = rt.Launch(preds.device, preds.dtype, PROGRAM)
    out = launch.output((b, o, h, w))
    launch.run_1d("pwl_forward", b * o * h * w, launch.input(preds), launch.input(weight), launch.input(bias),
                  out, k, b, d, h * w, o)
    launch.finish()
    return out.tensor


def backward(grad: torch.Tensor, preds: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None, *,
             needs_grad: tuple[bool, ...]) -> tuple[torch.Tensor | None, ...]:
    """``grad (B,O,H,W)`` -> ``(gpreds, gweight, gbias)``; ``gbias`` is None without a bias."""
    k, b, d, h, w = preds.shape
    o, pd = weight.shape
    _check_kd(k, d)
    s = h * w
    launch = rt.Launch(preds.device, preds.dtype, PROGRAM)
    pb, gb = launch.input(preds), launch.input(grad)
    gpreds = gwb = None
    if needs_grad[0]:
        gpreds = launch.output(tuple(preds.shape))
        launch.run_1d("pwl_backward_preds", b * s, pb, launch.input(weight), gb, gpreds, k, b, d, s, o)
    want_w, want_b = needs_grad[1], len(needs_grad) > 2 and needs_grad[2] and bias is not None
    if want_w or want_b:
        pixels = b * s
        chunks = max(1, -(-pixels // _PIXELS_PER_CHUNK))
        numel = o * (pd + 1)
        gwb = launch.output((o, pd + 1))
        if chunks == 1:
            launch.run_1d("pwl_backward_weight", numel, pb, gb, gwb, k, b, d, s, o, 1, max(pixels, 1))
        else:
            partial = launch.scratch(chunks * numel)
            launch.run_1d("pwl_backward_weight", chunks * numel, pb, gb, partial, k, b, d, s, o, chunks,
                          _PIXELS_PER_CHUNK)
            launch.run_1d("sum_chunks", numel, partial, gwb, numel, chunks)
    launch.finish()
    g_pred = None if gpreds is None else gpreds.tensor
    g_w = gwb.tensor[:, :pd].contiguous() if (gwb is not None and want_w) else None
    g_b = gwb.tensor[:, pd].contiguous() if (gwb is not None and want_b) else None
    return g_pred, g_w, g_b


def _check_kd(k: int, d: int) -> None:
    if k * d > MAX_KD:
        raise ValueError(f"the OpenCL pairwise_sqdiff_linear keeps K*D <= {MAX_KD} values per pixel, "
                         f"got K={k}, D={d}")


def unsupported(*, device: torch.device, dtype: torch.dtype, k: int, d: int, o: int, **_: object) -> list[str]:
    """``K*D > MAX_KD`` (private-memory arrays) plus the device's limits."""
    reasons = rt.device_reasons(device, dtype)
    if k * d > MAX_KD:
        reasons.append(f"K*D = {k * d} exceeds {MAX_KD}, the per-pixel private arrays of the "
                       "OpenCL kernels (use backend='torch' or 'warp')")
    return reasons
