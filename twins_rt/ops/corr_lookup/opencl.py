"""OpenCL launchers of the pyramid lookup (kernels: ``kernels/opencl/corr_lookup.cl``).

One launch per level on one in-order queue, each writing its channel slice of the output.

- forward: one work-item per pixel loops over the window (``2r+1`` / ``(2r+1)**2``
  linear / bilinear samples, zeros outside the level).
- backward: a deterministic gather, no atomics: one work-item per level element collects
  the gradient of every window offset whose taps land on it. Only the pixel's own row
  (stereo) / image (flow) of a level is read by that pixel, and its taps are at
  ``floor(x + k)``, so at most 4 candidate offsets per axis are tested, recomputed with
  the forward's exact arithmetic.

``coords`` is a constant (no gradient), as the spec says.
"""

from __future__ import annotations

import torch

from twins_rt.ops import _checks
from twins_rt.ops import _opencl_runtime as rt
from twins_rt.ops.corr_lookup.reference import check_levels

_PROGRAM = "corr_lookup"


def _setup(coords: torch.Tensor, levels: tuple[torch.Tensor, ...], radius: int, mode: str) -> tuple:
    """Sizes both directions use: ``win`` window taps per level, ``ct`` output channels."""
    _checks.mode(mode)
    check_levels(levels, mode)
    b, _, h, w = coords.shape
    n = 2 * radius + 1
    win = n if mode == "stereo" else n * n
    return b, h, w, win, len(levels) * win, rt.Launch(coords.device, coords.dtype, _PROGRAM)


def forward(coords: torch.Tensor, *levels: torch.Tensor, radius: int, mode: str) -> torch.Tensor:
    """``coords`` ``(B, 1|2, H, W)``, levels ``(B, H, W, [Hl,] Wl)`` -> ``(B, L*win, H, W)``."""
    b, h, w, win, ct, launch = _setup(coords, levels, radius, mode)
    out = launch.output((b, ct, h, w))
    cbuf = launch.input(coords)
    for lvl, v in enumerate(levels):
        scale = 1.0 / 2**lvl
        if mode == "stereo":
            launch.run_1d("lookup_stereo_fwd", b * h * w, launch.input(v), cbuf, out,
                          b, h, w, v.shape[3], radius, lvl * win, ct, scale)
        else:
            launch.run_1d("lookup_flow_fwd", b * h * w, launch.input(v), cbuf, out,
                          b, h, w, v.shape[3], v.shape[4], radius, lvl * win, ct, scale)
    launch.finish()
    return out.tensor


def backward(grad: torch.Tensor, coords: torch.Tensor, *levels: torch.Tensor, needs_grad: tuple[bool, ...],
             radius: int, mode: str) -> tuple[torch.Tensor | None, ...]:
    """``grad`` ``(B, L*win, H, W)`` -> ``(None, g_level_0, ..., g_level_{L-1})``."""
    b, h, w, win, ct, launch = _setup(coords, levels, radius, mode)
    gbuf, cbuf = launch.input(grad), launch.input(coords)
    outs: list[rt.Output | None] = []
    for lvl, v in enumerate(levels):
        if not needs_grad[1 + lvl]:
            outs.append(None)
            continue
        out = launch.output(tuple(v.shape))
        outs.append(out)
        scale = 1.0 / 2**lvl
        if mode == "stereo":
            launch.run_1d("lookup_stereo_bwd", v.numel(), gbuf, cbuf, out,
                          b, h, w, v.shape[3], radius, lvl * win, ct, scale)
        else:
            launch.run_1d("lookup_flow_bwd", v.numel(), gbuf, cbuf, out,
                          b, h, w, v.shape[3], v.shape[4], radius, lvl * win, ct, scale)
    launch.finish()
    return (None, *(None if o is None else o.tensor for o in outs))


def unsupported(*, device: torch.device, dtype: torch.dtype, mode: str, radius: int, num_levels: int) -> list[str]:
    """No input-specific limits beyond the device's (work-group of 64)."""
    return rt.device_reasons(device, dtype)
