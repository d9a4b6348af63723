"""Warp-specific checks: kernel modules stay plain Warp, launches live in launchers only."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
# a call, not a mention in a docstring (``wp.from_torch``)
_INTEROP = re.compile(r"(?<!`)\bwp\.(launch|launch_tiled|from_torch|to_torch)\(")


def test_kernel_modules_are_plain_warp() -> None:
    for path in sorted((ROOT / "kernels" / "warp").glob("*.py")):
        text = path.read_text()
        assert "import torch" not in text, f"{path.name} imports torch"
        assert not _INTEROP.search(text), f"{path.name} launches or converts tensors"


def test_interop_only_in_launchers() -> None:
    allowed = {ROOT / "twins_rt" / "ops" / "_warp_runtime.py"} | set((ROOT / "twins_rt" / "ops").glob("*/warp.py"))
    for path in sorted((ROOT / "twins_rt").rglob("*.py")):
        if path not in allowed:
            assert not _INTEROP.search(path.read_text()), f"{path} uses wp.launch / wp.from_torch"


def test_warp_available() -> None:
    pytest.importorskip("warp")
    from twins_rt.ops import _warp_runtime

    assert _warp_runtime.unavailable_reason() is None


def test_pairwise_linear_backward_over_several_pixel_chunks():
    """The Warp pairwise layer's backward runs chunk by chunk of pixels (here 3 chunks per
    image, the last one shorter, two images): every gradient equals the reference's."""
    import torch

    from twins_rt import ops
    from twins_rt.ops.pairwise_sqdiff_linear import warp as launcher

    k, b, d, h, w, o = 4, 2, 2, 24, 24, 5
    pd = k * (k - 1) // 2 * d
    m = launcher._chunk_pixels(h * w, pd, 8)
    assert 1 < -(-h * w // m) and (h * w) % m != 0  # several chunks, a shorter last one
    g = torch.Generator().manual_seed(3)
    preds = torch.randn(k, b, d, h, w, dtype=torch.float64, generator=g, requires_grad=True)
    weight = torch.randn(o, pd, dtype=torch.float64, generator=g, requires_grad=True)
    bias = torch.randn(o, dtype=torch.float64, generator=g, requires_grad=True)
    up = torch.randn(b, o, h, w, dtype=torch.float64, generator=g)
    ins = (preds, weight, bias)
    want = torch.autograd.grad((ops.REFERENCES["pairwise_sqdiff_linear"](*ins) * up).sum(), ins)
    got = torch.autograd.grad((ops.pairwise_sqdiff_linear(*ins, backend="warp") * up).sum(), ins)
    for a, r in zip(got, want):
        torch.testing.assert_close(a, r, rtol=1e-10, atol=1e-10)
