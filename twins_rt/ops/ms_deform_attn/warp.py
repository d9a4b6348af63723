"""Warp launchers of deformable attention sampling (kernels: ``kernels/warp/ms_deform_attn.py``).

Forward, the ``deform_forward`` switch: ``split4x2`` (the default, D-63: ``sample_cells_t``, a
thread per sample writing its corner factors, weight and rows, then ``forward_split4x2``, a
thread per two channels, four samples a step), ``split`` (D-57: ``sample_cells``, then
``forward_split``, a thread per ``(n, q, m, d)``), ``split4`` (D-60: split's second pass four
samples a step), ``lanes`` (one launch, a thread per ``(n, q, m, d)``) or ``channels`` (a
thread per ``DG`` channels). Backward, each launch only where its
gradient is needed: ``backward_value`` (a thread per ``(n, q, m, d)``, ``g_value`` by
``atomic_add`` into a zeroed accumulator-dtype buffer), ``backward_points`` (a thread per
sample, ``g_loc`` and ``g_wgt`` written once, deterministic); float16 inputs get float32
buffers, cast at the end. At most ``LMAX`` levels (``unsupported``
says so; auto takes the next backend).
"""

from __future__ import annotations

import itertools

import torch

from twins_rt import kernel_config
from twins_rt.ops import _warp_runtime as rt


def _lmax() -> int:
    """The levels a launch takes (``kernels/warp/ms_deform_attn.py``'s ``LMAX``: levels are
    scalar kernel arguments)."""
    return rt.kernels("ms_deform_attn").LMAX


def unsupported(*, levels: int | None = None, **_features: object) -> list[str]:
    """Input limits of the kernels, asked before dispatch."""
    if levels is not None and levels > _lmax():
        return [f"at most {_lmax()} levels (got {levels})"]
    return []


def _level_args(shapes: list[list[int]]) -> list[int]:
    """``h0, w0, .. h3, w3, s0 .. s3``: each level's size and first row of ``value`` (unused
    levels 0)."""
    unused = _lmax() - len(shapes)
    hw = [list(s) for s in shapes] + [[0, 0]] * unused
    starts = list(itertools.accumulate([h * w for h, w in shapes], initial=0))[:len(shapes)]
    return [x for pair in hw for x in pair] + starts + [0] * unused


def _scalars(shapes: list[list[int]], npts: int, dtype: torch.dtype) -> list:
    """The kernels' trailing arguments: the level count, the points per level, each level's size
    and start (:func:`_level_args`) and the accumulator dtype's zero."""
    return [len(shapes), npts, *_level_args(shapes), rt.acc(dtype, 0.0)]


def _views(locations: torch.Tensor, weights: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    n, q, m, nl, p, _ = locations.shape
    return locations.reshape(n, q * m, nl * p, 2), weights.reshape(n, q * m, nl * p)


_SPLIT_CHOICES = ("split4x2", "split4x4", "split", "split4")


def _split_passes(k, choice: str) -> tuple[object, object, bool, int]:
    """A split forward's two kernels, whether its buffers are ``[n, qm, k, i]`` (a sample's values
    apart, the samples' together: the first pass writes coalesced) rather than ``[n, qm, i, k]``,
    and the second pass's channels a thread."""
    return {"split4x2": (k.sample_cells_t, k.forward_split4x2, True, k.SPLIT_CHANS),
            "split4x4": (k.sample_cells_t, k.forward_split4x4, True, k.VCHANS),
            "split": (k.sample_cells, k.forward_split, False, 1),
            "split4": (k.sample_cells_t, k.forward_split4, True, 1)}[choice]


def forward(value: torch.Tensor, locations: torch.Tensor, weights: torch.Tensor, *,
            shapes: list[list[int]]) -> torch.Tensor:
    k = rt.kernels("ms_deform_attn")
    n, _, m, d = value.shape
    q, p = locations.shape[1], locations.shape[4]
    out = torch.empty((n, q, m * d), device=value.device, dtype=value.dtype)
    loc, wgt = _views(locations.to(rt.acc_dtype(value.dtype)), weights)
    levels = _scalars(shapes, p, value.dtype)
    choice = kernel_config.get("deform_forward")
    if choice == "lanes":
        rt.launch(k.forward, (n, q, m, d), [rt.arr(value), rt.arr(loc), rt.arr(wgt), rt.arr(out), *levels],
                  value.device)
    elif choice == "channels":
        rt.launch(k.forward_channels, (n, q, m, -(-d // k.DG)),
                  [rt.arr(value), rt.arr(loc), rt.arr(wgt), rt.arr(out), *levels], value.device)
    elif choice in _SPLIT_CHOICES:
        if choice == "split4x4" and d % k.VCHANS:  # whole vectors of channels only
            choice = "split4x2"
        samples = loc.shape[2]
        first, second, transposed, chans = _split_passes(k, choice)
        per = (lambda j: (j, samples)) if transposed else (lambda j: (samples, j))
        cw = torch.empty((n, q * m, *per(6)), device=value.device, dtype=loc.dtype)
        cr = torch.empty((n, q * m, *per(4)), device=value.device, dtype=torch.int32)
        # the first pass takes no level count: a sample's level is its index // points per level
        rt.launch(first, (n, q * m, samples), [rt.arr(loc), rt.arr(wgt), rt.arr(cw), rt.arr(cr), *levels[1:]],
                  value.device)
        if choice == "split4x4":
            values = rt.arr_vec(rt.aligned16(value.view(n, value.shape[1], m, d // chans, chans)), chans)
        else:
            values = rt.arr(value)
        rt.launch(second, (n, q, m, -(-d // chans)), [values, rt.arr(cw), rt.arr(cr), rt.arr(out),
                                                    rt.acc(value.dtype, 0.0)], value.device)
    else:
        raise ValueError(f"deform_forward must be {kernel_config.SWITCHES['deform_forward'].expected}, got {choice!r}")
    return out


def backward(grad: torch.Tensor, value: torch.Tensor, locations: torch.Tensor, weights: torch.Tensor, *,
             needs_grad: tuple[bool, ...], shapes: list[list[int]]) -> tuple[torch.Tensor | None, ...]:
    """``(g_value, g_locations, g_weights)``, each only where ``needs_grad`` asks for it."""
    k = rt.kernels("ms_deform_attn")
    n, _, m, d = value.shape
    q, nl, p = locations.shape[1], locations.shape[3], locations.shape[4]
    acc = rt.acc_dtype(value.dtype)
    loc, wgt = _views(locations.to(acc), weights)
    grad = grad.contiguous()
    levels = _scalars(shapes, p, value.dtype)
    g_value = g_loc = g_wgt = None
    if needs_grad[0]:
        g_value = torch.zeros(value.shape, device=value.device, dtype=acc)  # atomic_add target
        rt.launch(k.backward_value, (n, q, m, d), [rt.arr(loc), rt.arr(wgt), rt.arr(grad), rt.arr(g_value), *levels],
                  value.device)
        g_value = g_value.to(value.dtype) if g_value.dtype != value.dtype else g_value
    if needs_grad[1] or needs_grad[2]:
        g_loc = torch.empty(locations.shape, device=value.device, dtype=acc)  # every element written once
        g_wgt = torch.empty(weights.shape, device=value.device, dtype=acc)
        gl, gw = _views(g_loc, g_wgt)
        rt.launch(k.backward_points, (n, q * m, nl * p), [rt.arr(value), rt.arr(loc), rt.arr(wgt), rt.arr(grad),
                                                         rt.arr(gl), rt.arr(gw), *levels], value.device)
        g_loc = g_loc.to(locations.dtype) if g_loc.dtype != locations.dtype else g_loc
        g_wgt = g_wgt.to(weights.dtype) if g_wgt.dtype != weights.dtype else g_wgt
    return (g_value, g_loc if needs_grad[1] else None, g_wgt if needs_grad[2] else None)
