"""Random inputs shared by the op specs' verify cases and the op benchmarks.

One function per kind of input whose distribution matters (for the errors a case can reveal,
or for the timing), so every case and benchmark draws it the same way and a test can check
it against the model's own distribution.
"""

from __future__ import annotations

import torch


def rand(gen: torch.Generator, shape: tuple[int, ...], device: torch.device, dtype: torch.dtype,
         scale: float = 1.0) -> torch.Tensor:
    """Standard normal values (never zeros) drawn in float64, then moved and cast."""
    return (torch.randn(shape, generator=gen, dtype=torch.float64) * scale).to(device=device, dtype=dtype)


def make_coords(gen: torch.Generator, b: int, h: int, w: int, *, mode: str, radius: int,
                device: torch.device, dtype: torch.dtype) -> torch.Tensor:
    """Positions inside, outside and exactly on the borders of the level-0 image.

    Uniform over ``[-r-3, size+r+2]``; every third position is an exact integer drawn from
    ``{-1, 0, size-1, size, random}`` so zero fractions and border taps are exercised.
    """
    sizes = (w,) if mode == "stereo" else (w, h)
    chans = []
    for size in sizes:
        x = torch.rand((b, h, w), generator=gen, dtype=torch.float64) * (size + 2 * radius + 5) - radius - 3
        specials = torch.tensor([-1.0, 0.0, size - 1.0, float(size)], dtype=torch.float64)
        pick = torch.randint(0, 5, (b, h, w), generator=gen)
        exact = torch.where(pick < 4, specials[pick.clamp(max=3)],
                            torch.randint(0, size, (b, h, w), generator=gen).double())
        mask = (torch.arange(b * h * w).reshape(b, h, w) % 3) == 0
        chans.append(torch.where(mask, exact, x))
    return torch.stack(chans, dim=1).to(device=device, dtype=dtype)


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
