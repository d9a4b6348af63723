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
