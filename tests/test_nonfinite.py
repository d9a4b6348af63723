"""Non-finite and huge coordinates in every lookup kernel, and the
empty-size inputs (decision D-01).

The policy (``twins_rt.ops.corr_lookup`` docstring; the torch reference defines it):

- a finite position, however large, is outside every level: 0, and no gradient;
- NaN or +-Inf in x (flow: x or y): every output channel of that pixel is NaN, and the
  pixel passes no gradient (0, not NaN) to the levels / to ``f1`` and ``f2``;
- no coordinate can index out of bounds (the Warp stereo lookup used to segfault).

Every lookup op (``corr_lookup``, ``corr_lookup_fused``) x mode x backend (torch, warp,
opencl) x dtype runs forward and backward on the bad values below and is compared with
the reference, NaN where NaN; the policy itself is asserted too, so the reference cannot
drift. Before the fix the Warp stereo lookup died with SIGSEGV (exit 139) on these inputs
and the Warp flow lookup returned 0 for NaN; ``test_bad_coordinates_do_not_crash`` runs
them in a child process first so a crash is reported as a failure, not a dead test run.
"""

from __future__ import annotations

import math
import subprocess
import sys
import textwrap

import pytest
import torch
from _opencl_probe import opencl_cpu_unusable

from twins_rt import ops

BACKENDS = ("torch", "warp", "opencl")
# the loops below run the backends this machine can run (the parametrised tests skip the
# others with the reason, tests/conftest.py)
USABLE = tuple(b for b in BACKENDS if (opencl_cpu_unusable() if b == "opencl" else ops.BACKENDS[b].unavailable_reason())
               is None)
MODES = ("stereo", "flow")
DTYPES = (torch.float32, torch.float64)
OPS = ("corr_lookup", "corr_lookup_fused")
B, C, H, W = 2, 5, 3, 9


def bad_values(dtype: torch.dtype) -> list[float]:
    """NaN, +-Inf, beyond int32 (3e9), beyond int64 (1e30) and the dtype's +-max."""
    big = torch.finfo(dtype).max
    return [math.nan, math.inf, -math.inf, 3e9, -3e9, 1e30, big, -big]


def make_inputs(op: str, mode: str, dtype: torch.dtype, seed: int = 0) -> tuple[dict, list[tuple[int, int, int]],
                                                                             list[tuple[int, int, int]]]:
    """Random inputs whose coordinates hold every bad value, in x and (flow) in y.

    Returns the inputs, the pixels ``(b, h, w)`` whose coordinates are non-finite and those
    that are finite but far outside."""
    g = torch.Generator().manual_seed(seed)
    nc = 1 if mode == "stereo" else 2
    coords = (torch.rand((B, nc, H, W), generator=g, dtype=torch.float64) * (W + 4) - 2).to(dtype)
    if mode == "flow":
        coords[:, 1] = (torch.rand((B, H, W), generator=g, dtype=torch.float64) * (H + 2) - 1).to(dtype)
    nonfinite, huge = [], []
    flat = [(b, h, w) for b in range(B) for h in range(H) for w in range(W)]
    slots = iter(flat)
    for ch in range(nc):  # each bad value alone in x, then (flow) alone in y
        for val in bad_values(dtype):
            b, h, w = next(slots)
            coords[b, ch, h, w] = val
            (huge if math.isfinite(val) else nonfinite).append((b, h, w))
    if mode == "flow":  # both components bad at once
        for vx, vy in ((math.nan, math.inf), (3e9, -1e30), (math.inf, 5.0)):
            b, h, w = next(slots)
            coords[b, 0, h, w], coords[b, 1, h, w] = vx, vy
            (huge if math.isfinite(vx) and math.isfinite(vy) else nonfinite).append((b, h, w))
    x = {"coords": coords}
    if op == "corr_lookup":
        vol = torch.randn((B, C, H, W), generator=g, dtype=torch.float64).to(dtype)
        vol = ops.corr_volume(vol, torch.randn((B, C, H, W), generator=g, dtype=torch.float64).to(dtype),
                              mode=mode, backend="torch")
        for i, lvl in enumerate(ops.corr_pyramid(vol, 3 if mode == "stereo" else 2, mode=mode)):
            x[f"level{i}"] = lvl.detach()
    else:
        x["f1"] = torch.randn((B, C, H, W), generator=g, dtype=torch.float64).to(dtype)
        x["f2"] = torch.randn((B, C, H, W), generator=g, dtype=torch.float64).to(dtype)
    return x, nonfinite, huge


def differentiable(op: str, x: dict) -> list[str]:
    return sorted(k for k in x if k.startswith("level")) if op == "corr_lookup" else ["f1", "f2"]


def call(op: str, mode: str, x: dict, backend: str | None) -> torch.Tensor:
    """``backend=None`` here means the reference (ground truth)."""
    if op == "corr_lookup":
        pyramid = [x[k] for k in differentiable(op, x)]
        fn = ops.REFERENCES["corr_lookup"] if backend is None else ops.corr_lookup
        return fn(pyramid, x["coords"], 2, mode=mode, backend=backend)
    fn = ops.REFERENCES["corr_lookup_fused"] if backend is None else ops.corr_lookup_fused
    return fn(x["f1"], x["f2"], x["coords"], 2, 1, mode=mode, backend=backend)


def run(op: str, mode: str, x: dict, backend: str | None, grad_out: torch.Tensor | None
        ) -> tuple[torch.Tensor, dict[str, torch.Tensor], torch.Tensor]:
    leaves = {k: (v.detach().clone().requires_grad_(k in differentiable(op, x)) if k != "coords" else v)
              for k, v in x.items()}
    out = call(op, mode, leaves, backend)
    if grad_out is None:
        grad_out = torch.randn(out.shape, generator=torch.Generator().manual_seed(1), dtype=torch.float64).to(out.dtype)
    names = differentiable(op, x)
    grads = torch.autograd.grad(out, [leaves[n] for n in names], grad_out)
    return out, dict(zip(names, grads)), grad_out


def tolerance(dtype: torch.dtype) -> dict[str, float]:
    return {"rtol": 1e-4, "atol": 1e-5} if dtype == torch.float32 else {"rtol": 1e-10, "atol": 1e-12}


_CHILD = textwrap.dedent("""
    import sys
    sys.path.insert(0, {tests!r})
    import test_nonfinite as t
    import torch
    for op in t.OPS:
        for mode in t.MODES:
            for backend in t.USABLE:
                for dtype in t.DTYPES:
                    x, _, _ = t.make_inputs(op, mode, dtype)
                    out, grads, _ = t.run(op, mode, x, backend, None)
                    print(op, mode, backend, dtype, "nan outputs:", int(out.isnan().sum()), flush=True)
    print("ALL DONE")
""")


def test_bad_coordinates_do_not_crash() -> None:
    """Every kernel, forward and backward, in a child process: a segfault is a failed test."""
    from pathlib import Path

    script = _CHILD.format(tests=str(Path(__file__).resolve().parent))
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0 and "ALL DONE" in proc.stdout, (
        f"child exited with {proc.returncode} (139 / -11 is a segfault) after:\n{proc.stdout[-2000:]}\n"
        f"{proc.stderr[-2000:]}")


@pytest.mark.parametrize("dtype", DTYPES, ids=lambda d: str(d)[6:])
@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("op", OPS)
def test_reference_follows_the_policy(op: str, mode: str, dtype: torch.dtype) -> None:
    """The ground truth itself: NaN rows at non-finite pixels, exact zeros at huge ones,
    finite everywhere else, and finite gradients with no contribution from either."""
    x, nonfinite, huge = make_inputs(op, mode, dtype)
    out, grads, _ = run(op, mode, x, None, None)
    bad = set(nonfinite) | set(huge)
    for b in range(B):
        for h in range(H):
            for w in range(W):
                px = out[b, :, h, w]
                if (b, h, w) in nonfinite:
                    assert px.isnan().all(), f"pixel {(b, h, w)} coords {x['coords'][b, :, h, w]} gave {px}"
                elif (b, h, w) in huge:
                    assert (px == 0).all(), f"pixel {(b, h, w)} coords {x['coords'][b, :, h, w]} gave {px}"
                else:
                    assert torch.isfinite(px).all()
    assert out[:, :, :, :].isnan().sum() == len(nonfinite) * out.shape[1]
    for name, g in grads.items():
        assert torch.isfinite(g).all(), f"gradient of {name} is not finite"
    # a bad pixel reads nothing, so it passes no gradient: its own level row / f1 pixel is 0
    for b, h, w in bad:
        if op == "corr_lookup":
            for name, g in grads.items():
                assert (g[b, h, w] == 0).all(), f"{name}[{b}, {h}, {w}] got gradient from a bad coordinate"
        else:
            assert (grads["f1"][b, :, h, w] == 0).all(), f"f1[{b}, :, {h}, {w}] got gradient from a bad coordinate"
    assert any((g != 0).any() for g in grads.values())  # the good pixels still pass gradients


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("dtype", DTYPES, ids=lambda d: str(d)[6:])
@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("op", OPS)
def test_backend_equals_reference_on_bad_coordinates(op: str, mode: str, dtype: torch.dtype, backend: str) -> None:
    x, nonfinite, _ = make_inputs(op, mode, dtype)
    ref, ref_grads, grad_out = run(op, mode, x, None, None)
    out, grads, _ = run(op, mode, x, backend, grad_out)
    assert out.isnan().sum() == len(nonfinite) * out.shape[1]  # NaN exactly where the policy says
    torch.testing.assert_close(out, ref, equal_nan=True, **tolerance(dtype))
    for name in ref_grads:
        assert torch.isfinite(grads[name]).all(), f"{backend} gradient of {name} is not finite"
        torch.testing.assert_close(grads[name], ref_grads[name], **tolerance(dtype),
                                   msg=lambda m, n=name: f"{backend} gradient of {n}: {m}")


def test_far_coordinates_in_every_level_group() -> None:
    """More than four levels (two Warp launch groups) and r = 0: the clamps hold per group."""
    g = torch.Generator().manual_seed(5)
    f1, f2 = torch.randn(1, 3, 2, 64, generator=g), torch.randn(1, 3, 2, 64, generator=g)
    coords = torch.rand(1, 1, 2, 64, generator=g) * 64
    coords[0, 0, 0, :8] = torch.tensor([math.nan, math.inf, -math.inf, 3e9, -3e9, 1e30, 3.4e38, -3.4e38])
    pyr = ops.corr_pyramid(ops.corr_volume(f1, f2, mode="stereo"), 6, mode="stereo")
    ref = ops.REFERENCES["corr_lookup"](pyr, coords, 0, mode="stereo")
    ref_f = ops.REFERENCES["corr_lookup_fused"](f1, f2, coords, 6, 0, mode="stereo")
    for backend in USABLE:
        torch.testing.assert_close(ops.corr_lookup(pyr, coords, 0, mode="stereo", backend=backend), ref,
                                   equal_nan=True)
        torch.testing.assert_close(ops.corr_lookup_fused(f1, f2, coords, 6, 0, mode="stereo", backend=backend),
                                   ref_f, equal_nan=True, rtol=1e-4, atol=1e-5)
    assert ref[0, :, 0, :3].isnan().all() and (ref[0, :, 0, 3:8] == 0).all()


# ---------------------------------------------------------------------------- item 8: empty sizes
def _zero_channel_calls() -> list:
    f = torch.randn(1, 0, 4, 6)
    return [
        ("corr_volume-stereo", lambda be: ops.corr_volume(f, f, mode="stereo", backend=be)),
        ("corr_volume-flow", lambda be: ops.corr_volume(f, f, mode="flow", backend=be)),
        ("corr_lookup_fused-stereo", lambda be: ops.corr_lookup_fused(f, f, torch.rand(1, 1, 4, 6) * 5, 2, 1,
                                                                      mode="stereo", backend=be)),
        ("corr_lookup_fused-flow", lambda be: ops.corr_lookup_fused(f, f, torch.rand(1, 2, 4, 6) * 3, 2, 1,
                                                                    mode="flow", backend=be)),
    ]


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("name", [n for n, _ in _zero_channel_calls()])
def test_zero_channels_raise_the_same_value_error(name: str, backend: str) -> None:
    """C = 0: used to be ZeroDivisionError (torch, warp), a pooling RuntimeError or zeros (opencl)."""
    fn = dict(_zero_channel_calls())[name]
    with pytest.raises(ValueError, match=r"C >= 1 channels .*got shape \(1, 0, 4, 6\)"):
        fn(backend)
    with pytest.raises(ValueError, match="C >= 1"):
        fn(None)  # auto


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("mode,empty", [("stereo", (1, 2, 5, 0)), ("flow", (1, 2, 5, 1, 0)), ("flow", (1, 2, 5, 0, 2))])
def test_empty_pyramid_level_raises_the_same_value_error(mode: str, empty: tuple[int, ...], backend: str) -> None:
    """A zero-width (or zero-height) level: used to be IndexError in torch, silent values in warp / opencl."""
    nc = 1 if mode == "stereo" else 2
    level0 = torch.randn((1, 2, 5, 5) if mode == "stereo" else (1, 2, 5, 2, 5))
    coords = torch.rand(1, nc, 2, 5) * 4
    with pytest.raises(ValueError, match=r"pyramid\[1\] must have a non-empty target dimension \((W|H)_l >= 1\)"):
        ops.corr_lookup([level0, torch.randn(empty)], coords, 1, mode=mode, backend=backend)


@pytest.mark.parametrize("backend", BACKENDS)
def test_empty_image_still_gives_an_empty_output(backend: str) -> None:
    """W = 0 means nothing is sampled: an empty result, not the empty-level error."""
    out = ops.corr_lookup([torch.randn(1, 2, 0, 0)], torch.zeros(1, 1, 2, 0), 1, mode="stereo", backend=backend)
    assert tuple(out.shape) == (1, 3, 2, 0)


# ---------------------------------------------------------------------------------------------
# Non-finite and overflowing FEATURES / PREDICTIONS (not coordinates), every backend, forward
# and backward, against the reference.
#
# The policy is the reference's, with one rule made explicit: where a float32 sum holds
# products that overflow with both signs, +Inf + -Inf (NaN) or an Inf that a fused multiply-add
# rounded an overflowing product into (+-Inf) depends on the summation's contraction, and the
# reference itself gives either (torch's stereo and flow volumes take different BLAS paths:
# NaN for one, Inf for the other on this CPU). So a value is compared as: finite where the
# reference is finite (and close to it), non-finite where the reference is non-finite, the same
# sign where both are infinite, and NaN wherever the reference is NaN because an input was NaN.
# Features at 1e30 overflow to Inf in float32: that overflow is the policy, never a finite value.
# ---------------------------------------------------------------------------------------------


def assert_policy(got: torch.Tensor, ref: torch.Tensor, what: str, *, nan_exact: bool = False,
                  **tol: float) -> None:
    assert got.shape == ref.shape and got.dtype == ref.dtype, what
    fin_r, fin_g = torch.isfinite(ref), torch.isfinite(got)
    assert torch.equal(fin_g, fin_r), (f"{what}: non-finite at {int((~fin_g).sum())} entries, the reference at "
                                       f"{int((~fin_r).sum())}; differing at {(fin_g != fin_r).nonzero()[:5].tolist()}")
    both_inf = got.isinf() & ref.isinf()
    assert torch.equal(got[both_inf], ref[both_inf]), f"{what}: an infinity has the wrong sign"
    if nan_exact:
        assert torch.equal(got.isnan(), ref.isnan()), f"{what}: NaN where the reference is not (or not NaN where it is)"
    torch.testing.assert_close(got[fin_r], ref[fin_r], **tol, msg=lambda m: f"{what}: {m}")


def _grads(fn, inputs: dict, diff: tuple[str, ...], grad_out: torch.Tensor | None = None):
    leaves = {k: (v.detach().clone().requires_grad_(k in diff) if isinstance(v, torch.Tensor) else v)
              for k, v in inputs.items()}
    out = fn(**leaves)
    if grad_out is None:
        grad_out = torch.randn(out.shape, generator=torch.Generator().manual_seed(3), dtype=torch.float64).to(out.dtype)
    return out, dict(zip(diff, torch.autograd.grad(out, [leaves[k] for k in diff], grad_out))), grad_out


def _feature_pair(dtype: torch.dtype, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return (torch.randn((B, C, H, W), generator=g, dtype=torch.float64).to(dtype),
            torch.randn((B, C, H, W), generator=g, dtype=torch.float64).to(dtype))


def _huge_features(dtype: torch.dtype) -> list[tuple[str, torch.Tensor, torch.Tensor]]:
    """Features at 1e30: products 1e60 overflow float32 (finite in float64)."""
    f1, f2 = _feature_pair(dtype)
    one1, one2 = f1.clone(), f2.clone()
    one1[0, :, 1, 2] = 1e30
    one2[0, :, 1, 3], one2[1, 0, 2, 1] = 1e30, -1e30
    return [("1e30 everywhere, mixed signs", torch.full_like(f1, 1e30), f2 * 1e30), ("1e30 at a few pixels", one1, one2)]


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("dtype", DTYPES, ids=lambda d: str(d)[6:])
@pytest.mark.parametrize("mode", MODES)
def test_corr_volume_with_features_at_1e30(mode: str, dtype: torch.dtype, backend: str) -> None:
    """Before: the Warp and OpenCL volumes gave +-Inf where the stereo reference gives NaN
    (+Inf + -Inf of two overflowing products; their GEMMs fuse the multiply-add)."""
    for what, f1, f2 in _huge_features(dtype):
        x = {"f1": f1, "f2": f2}
        ref, ref_g, go = _grads(lambda **a: ops.REFERENCES["corr_volume"](a["f1"], a["f2"], mode=mode), x, ("f1", "f2"))
        out, got_g, _ = _grads(lambda **a: ops.corr_volume(a["f1"], a["f2"], mode=mode, backend=backend), x,
                               ("f1", "f2"), go)
        if dtype == torch.float32:
            assert not torch.isfinite(ref).all()  # the overflow is the policy
        assert_policy(out, ref, f"{backend} {what} forward", **tolerance(dtype))
        for name in ref_g:
            assert_policy(got_g[name], ref_g[name], f"{backend} {what} gradient of {name}", **tolerance(dtype))


def _lookup_inputs(mode: str, dtype: torch.dtype) -> dict:
    g = torch.Generator().manual_seed(4)
    nc = 1 if mode == "stereo" else 2
    coords = (torch.rand((B, nc, H, W), generator=g, dtype=torch.float64) * (W - 1)).to(dtype)
    if mode == "flow":
        coords[:, 1] = (torch.rand((B, H, W), generator=g, dtype=torch.float64) * (H - 1)).to(dtype)
    coords[0, 0, 0, :] = W - 1.5  # windows that run off the right edge: outside taps clamp-read column W-1
    f1, f2 = _feature_pair(dtype, seed=5)
    return {"f1": f1, "f2": f2, "coords": coords}


def _bad_features(mode: str, dtype: torch.dtype) -> list[tuple[str, dict]]:
    cases = []
    for what, name, where, val in (("NaN in f1", "f1", (0, 1, 1, 2), math.nan),
                                   ("NaN in f2", "f2", (1, 2, 2, 4), math.nan),
                                   ("Inf in f2's last column (outside taps read it clamped)", "f2", (0, 0, 0, W - 1),
                                    math.inf),
                                   ("-Inf in f2's last column", "f2", (0, 3, 0, W - 1), -math.inf)):
        x = _lookup_inputs(mode, dtype)
        x[name][where] = val
        cases.append((what, x))
    return cases


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("dtype", DTYPES, ids=lambda d: str(d)[6:])
@pytest.mark.parametrize("mode", MODES)
def test_fused_lookup_with_nonfinite_features(mode: str, dtype: torch.dtype, backend: str) -> None:
    """Forward: exactly the reference, NaN where NaN (before: the Warp kernels multiplied
    outside taps by a 0 mask, so a NaN or Inf feature read by a clamped outside tap gave NaN
    where the reference's zero padding gives 0).

    Backward: the reference differentiates through the dense volume, so ``0 * Inf`` at every
    volume entry the window never samples makes whole gradient rows NaN; a fused backend
    touches only the sampled positions (the volume's zero gradients are not multiplied out).
    So: a backend's gradient is non-finite only where the reference's is, and equal wherever
    the reference's is finite."""
    ref_fn = ops.REFERENCES["corr_lookup_fused"]
    for what, x in _bad_features(mode, dtype):
        def call(fn, **kw):
            return lambda **a: fn(a["f1"], a["f2"], a["coords"], 2, 1, mode=mode, **kw)
        ref, ref_g, go = _grads(call(ref_fn), x, ("f1", "f2"))
        out, got_g, _ = _grads(call(ops.corr_lookup_fused, backend=backend), x, ("f1", "f2"), go)
        assert out.isnan().any() or "Inf" in what
        torch.testing.assert_close(out, ref, equal_nan=True, **tolerance(dtype),
                                   msg=lambda m, w=what: f"{backend} {w} forward: {m}")
        for name in ref_g:
            bad = ~torch.isfinite(got_g[name])
            assert not (bad & torch.isfinite(ref_g[name])).any(), (
                f"{backend} {what}: gradient of {name} non-finite where the reference's is finite")
            fin = torch.isfinite(ref_g[name])
            torch.testing.assert_close(got_g[name][fin], ref_g[name][fin], **tolerance(dtype),
                                       msg=lambda m, w=what, n=name: f"{backend} {w} gradient of {n}: {m}")


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("dtype", DTYPES, ids=lambda d: str(d)[6:])
@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf, 1e30], ids=["nan", "inf", "-inf", "1e30"])
@pytest.mark.parametrize("nk,d", [(3, 1), (5, 2)])
def test_pairwise_linear_with_nonfinite_predictions(nk: int, d: int, value: float, dtype: torch.dtype,
                                                    backend: str) -> None:
    """One bad prediction touches only its own pairs, as in the reference. Before: the Warp
    tiled kernels formed the differences as ``E @ X``, whose 0 entries times a NaN / Inf
    prediction made every pair of that pixel (and, for D = 2, the other channel) NaN: the
    weight gradient's columns of untouched pairs and the Inf forward disagreed."""
    g = torch.Generator().manual_seed(6)
    p = nk * (nk - 1) // 2 * d
    preds = torch.randn((nk, B, d, H, W), generator=g, dtype=torch.float64).to(dtype)
    preds[1, 0, d - 1, 1, 2] = value
    x = {"preds": preds, "weight": torch.randn((4, p), generator=g, dtype=torch.float64).to(dtype),
         "bias": torch.randn((4,), generator=g, dtype=torch.float64).to(dtype)}
    diff = ("preds", "weight", "bias")
    ref, ref_g, go = _grads(lambda **a: ops.REFERENCES["pairwise_sqdiff_linear"](a["preds"], a["weight"], a["bias"]),
                            x, diff)
    out, got_g, _ = _grads(lambda **a: ops.pairwise_sqdiff_linear(a["preds"], a["weight"], a["bias"],
                                                                  backend=backend), x, diff, go)
    nan_in = math.isnan(value)
    assert not torch.isfinite(ref).all() or dtype == torch.float64
    assert_policy(out, ref, f"{backend} forward", nan_exact=nan_in, **tolerance(dtype))
    for name in diff:
        assert_policy(got_g[name], ref_g[name], f"{backend} gradient of {name}", **tolerance(dtype))
    assert torch.isfinite(got_g["weight"]).any()  # the untouched pairs' columns stay finite
