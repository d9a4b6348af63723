"""Warp launchers of the depthwise 7x7 convolution (kernels: ``kernels/warp/depthwise_conv2d.py``).

Forward: the weight comes as its taps, ``(K*K, C)``, contiguous (the public function transposes
it, so a warp's tap reads are one contiguous segment; D-71), then one launch. The ``dwconv_forward`` switch picks its kernel: ``rows``
(the default, D-62: the first kernel of ``ROWS``, ``forward_rows4``, a thread per 4 rows of
``XT`` outputs, whose launch still has :data:`_ROWS_MIN_THREADS` threads, else ``forward``),
``strips`` (``forward``, a thread per ``XT`` outputs of a row), or ``rows4`` / ``rows2``
(``forward_rows4`` / ``forward_rows2`` at every size). Backward, each
launch only where its gradient is needed: ``g_x`` is the forward kernel on ``grad`` with the
taps reversed; ``g_taps`` and ``g_bias`` come from one ``backward_weight`` launch (a thread per
chunk of rows, kernel row and channel; partials per chunk, in the accumulator dtype, added here:
deterministic). Kernel size 7 only
(``unsupported`` says so; auto takes the next backend).
"""

from __future__ import annotations

import torch

from twins_rt import kernel_config
from twins_rt.ops import _warp_runtime as rt

# chunks of image rows of the weight-gradient launch at most: one row a chunk up to here (ConvNeXt-T
# stage 1 at batch 2, 640x320: 320 chunks x 7 kernel rows x 96 channels, 215,040 threads), and the
# partials the launcher adds stay at most 1024 x (K*K + 1) x C accumulators
_WEIGHT_GRAD_CHUNKS = 1024

# threads a ``rows`` launch keeps at least, else the strips kernel: the smallest launch measured
# faster than strips (ConvNeXt-T stage 3 at batch 2, 640x320: 19,200 threads of 4 rows, 0.013
# against 0.017 ms in graph replay on the H100 of 2026-12-25, session 21, where stages 1 and 2,
# 76,800 and 38,400 threads, were faster too). At batch 2, 640x320, stages 1-3 take 4 rows a
# thread, stage 4 (13,824 threads of 4 rows, untimed) the strips kernel
_ROWS_MIN_THREADS = 19200


def _ks() -> int:
    return rt.kernels("depthwise_conv2d").KS


def unsupported(*, kernel: int | None = None, **_features: object) -> list[str]:
    """Input limits of the kernels, asked before dispatch."""
    if kernel is not None and kernel != _ks():
        return [f"kernel size {_ks()} only (ConvNeXt's; got {kernel})"]
    return []


def _forward_kernel(k, n: int, h: int, strips: int, c: int) -> tuple[object, int]:
    """The forward kernel ``dwconv_forward`` picks for an ``(n, h, w, c)`` input, and its rows a
    thread (the launch's first dimension is ``n * ceil(h / rows)``)."""
    choice = kernel_config.get("dwconv_forward")
    if choice == "strips":
        return k.forward, 1
    if choice == "rows":
        for rows in k.ROWS:
            if n * -(-h // rows) * strips * c >= _ROWS_MIN_THREADS:
                return getattr(k, f"forward_rows{rows}"), rows
        return k.forward, 1
    if choice in ("rows4", "rows2"):  # one kernel whatever the size (checks, sanitizers, A/B)
        rows = int(choice.removeprefix("rows"))
        return getattr(k, f"forward_rows{rows}"), rows
    raise ValueError(f"dwconv_forward must be {kernel_config.SWITCHES['dwconv_forward'].expected}, got {choice!r}")


def _conv(x: torch.Tensor, wt: torch.Tensor, bias: torch.Tensor | None, *, flip: int) -> torch.Tensor:
    k = rt.kernels("depthwise_conv2d")
    n, h, w, c = x.shape
    out = torch.empty_like(x)
    strips = -(-w // k.XT)
    kernel, rows = _forward_kernel(k, n, h, strips, c)
    # without a bias the kernel reads none (use_bias = 0); ``wt`` stands in for the argument
    b = bias if bias is not None else wt.reshape(-1)
    rt.launch(kernel, (n * -(-h // rows), strips, c), [rt.arr(x), rt.arr(wt), rt.arr(b), rt.arr(out),
                                                       int(bias is not None), flip, rt.acc(x.dtype, 0.0)], x.device)
    return out


def forward(x: torch.Tensor, taps: torch.Tensor, bias: torch.Tensor | None) -> torch.Tensor:
    """``taps``: the weight as ``(K*K, C)``, contiguous."""
    return _conv(x, taps, bias, flip=0)


def backward(grad: torch.Tensor, x: torch.Tensor, taps: torch.Tensor, bias: torch.Tensor | None, *,
             needs_grad: tuple[bool, ...]) -> tuple[torch.Tensor | None, ...]:
    """``(g_x, g_taps, g_bias)`` (``g_taps`` ``(K*K, C)``, as ``taps``), each only where
    ``needs_grad`` asks for it."""
    g_x = g_w = g_b = None
    if needs_grad[0]:
        g_x = _conv(grad, taps, None, flip=1)
    if needs_grad[1] or (bias is not None and needs_grad[2]):
        k = rt.kernels("depthwise_conv2d")
        n, h, w, c = x.shape
        ntaps = k.KS * k.KS
        chunks = min(n * h, _WEIGHT_GRAD_CHUNKS)
        rows = -(-(n * h) // chunks)
        chunks = -(-(n * h) // rows)
        part = torch.empty((chunks, ntaps + 1, c), device=x.device, dtype=rt.acc_dtype(x.dtype))
        rt.launch(k.backward_weight, (chunks, k.KS, c), [rt.arr(x), rt.arr(grad), rt.arr(part), rows,
                                                        rt.acc(x.dtype, 0.0)], x.device)
        total = part.sum(0)
        if needs_grad[1]:
            # a copy: a view would share total's storage with g_b (custom ops refuse aliased outputs)
            g_w = total[:ntaps].to(taps.dtype, copy=True)
        if bias is not None and needs_grad[2]:
            g_b = total[ntaps].to(bias.dtype)
    return g_x, g_w, g_b
