"""Inputs shared by the op benchmarks (``benchmarks/bench_ops.py``, ``op_memory.py``, ``ncu_ops.py``).

One function per kind of input whose distribution matters for the timing, so every benchmark
draws it the same way and a test can check it against the model's own distribution.
"""

from __future__ import annotations

import torch


def lookup_centres(cdim: int, h: int, w: int, *, device: str | torch.device = "cpu",
                   generator: torch.Generator | None = None) -> torch.Tensor:
    """Lookup centres ``(1, cdim, h, w)`` spread over the image as the model's are: x uniform in
    ``[0, w)`` and, for flow (``cdim == 2``), y uniform in ``[0, h)``.

    Decision: y is scaled by the height. A version that scaled y by the width put half of
    every flow window outside the image (reading zeros), which made the fused flow lookups
    look up to about 2x faster than on the model's coordinates."""
    if cdim not in (1, 2):
        raise ValueError(f"cdim must be 1 (stereo: x) or 2 (flow: x, y), got {cdim!r}")
    scale = torch.tensor([float(w), float(h)][:cdim], dtype=torch.float32).view(1, cdim, 1, 1)
    u = torch.rand(1, cdim, h, w, generator=generator)
    return (u * scale).to(device)
