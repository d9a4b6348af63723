"""The size-driving arguments of the ops are bounded by their input (``_checks.radius``,
``_checks.num_levels``): an absurd ``radius`` or ``num_levels`` is refused at once with a
``ValueError`` naming the argument and the limit, before anything is allocated, while every
sensible call (RAFT's radius 4 and levels 4, the model's, and any radius up to the input's
target size) still runs. Before the bound, ``corr_lookup_fused(f1, f2, co, 1, 10**6)`` on a
4x6 input ran for minutes and reached gigabytes."""

from __future__ import annotations

import time

import pytest
import torch

from twins_rt import ops
from twins_rt.ops import _checks

B, C, H, W = 1, 3, 4, 6


def _inputs(mode: str, h: int = H, w: int = W) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(0)
    f1, f2 = torch.randn(B, C, h, w, generator=g), torch.randn(B, C, h, w, generator=g)
    coords = torch.rand(B, 1 if mode == "stereo" else 2, h, w, generator=g) * (w - 1)
    return f1, f2, coords


def _pyramid(mode: str, levels: int) -> tuple[list[torch.Tensor], torch.Tensor]:
    f1, f2, coords = _inputs(mode)
    return ops.corr_pyramid(ops.corr_volume(f1, f2, mode=mode, backend="torch"), levels, mode=mode), coords


REFUSED = [
    # (id, call, argument named, limit named)
    ("fused stereo radius 10**6", lambda: ops.corr_lookup_fused(*_inputs("stereo"), 1, 10**6, mode="stereo",
                                                                backend="torch"), "radius", "<= 6"),
    ("fused flow radius 10**6", lambda: ops.corr_lookup_fused(*_inputs("flow"), 1, 10**6, mode="flow",
                                                              backend="torch"), "radius", "<= 6"),
    ("fused stereo radius W+1", lambda: ops.corr_lookup_fused(*_inputs("stereo"), 1, W + 1, mode="stereo",
                                                              backend="torch"), "radius", "<= 6"),
    ("fused tiny radius 5", lambda: ops.corr_lookup_fused(*_inputs("stereo", 2, 2), 1, 5, mode="stereo",
                                                          backend="torch"), "radius", "<= 4"),
    ("fused stereo levels 10**6", lambda: ops.corr_lookup_fused(*_inputs("stereo"), 10**6, 1, mode="stereo",
                                                                backend="torch"), "num_levels", "<= 3"),
    ("fused flow levels", lambda: ops.corr_lookup_fused(*_inputs("flow"), 4, 1, mode="flow", backend="torch"),
     "num_levels", "<= 3"),
    ("lookup stereo radius 10**6", lambda: ops.corr_lookup(*_pyramid("stereo", 1), 10**6, mode="stereo",
                                                           backend="torch"), "radius", "<= 6"),
    ("lookup flow radius 7", lambda: ops.corr_lookup(*_pyramid("flow", 2), 7, mode="flow", backend="torch"),
     "radius", "<= 6"),
    ("pyramid levels 10**9", lambda: ops.corr_pyramid(ops.corr_volume(*_inputs("stereo")[:2], mode="stereo"),
                                                      10**9, mode="stereo"), "num_levels", "<= 3"),
    ("pyramid flow levels 4", lambda: ops.corr_pyramid(ops.corr_volume(*_inputs("flow")[:2], mode="flow"),
                                                       4, mode="flow"), "num_levels", "<= 3"),
]


@pytest.mark.parametrize("call,arg,limit", [pytest.param(c, a, lim, id=i) for i, c, a, lim in REFUSED])
def test_size_driving_argument_is_refused_fast(call, arg, limit) -> None:
    start = time.perf_counter()
    with pytest.raises(ValueError) as info:
        call()
    elapsed = time.perf_counter() - start
    msg = str(info.value)
    assert msg.startswith(f"{arg} must be") and limit in msg, msg
    assert elapsed < 1.0, f"refusing took {elapsed:.2f} s"


@pytest.mark.parametrize("backend", ("torch", "warp", "opencl"))
@pytest.mark.parametrize("mode", ("stereo", "flow"))
def test_sensible_calls_still_run(mode: str, backend: str) -> None:
    """RAFT's radius 4 with levels up to the limit, the largest radius allowed, and radius 4
    on an input narrower than 4 (the floor), in every backend, equal the reference."""
    ref = ops.REFERENCES["corr_lookup_fused"]
    for (h, w), levels, radius in (((H, W), 3, 4), ((H, W), 1, W), ((2, 3), 2, 4), ((8, 16), 4, 4)):
        f1, f2, coords = _inputs(mode, h, w)
        got = ops.corr_lookup_fused(f1, f2, coords, levels, radius, mode=mode, backend=backend)
        win = 2 * radius + 1
        assert got.shape == (B, levels * (win if mode == "stereo" else win ** 2), h, w)
        torch.testing.assert_close(got, ref(f1, f2, coords, levels, radius, mode=mode), rtol=1e-4, atol=1e-5)
    pyr, coords = _pyramid(mode, 3)
    got = ops.corr_lookup(pyr, coords, W, mode=mode, backend=backend)
    torch.testing.assert_close(got, ops.REFERENCES["corr_lookup"](pyr, coords, W, mode=mode), rtol=1e-4, atol=1e-5)


def test_limits_are_the_documented_ones() -> None:
    assert _checks.RADIUS_FLOOR == 4  # RAFT's radius: never refused
    assert [_checks.num_levels(n, sizes=(8,), what="w") for n in (1, 4)] == [1, 4]
    with pytest.raises(ValueError, match="num_levels must be <= 4"):
        _checks.num_levels(5, sizes=(8,), what="w")
    assert _checks.radius(4, extent=1, what="w") == 4 and _checks.radius(9, extent=9, what="w") == 9
    with pytest.raises(ValueError, match="radius must be <= 9"):
        _checks.radius(10, extent=9, what="w")
