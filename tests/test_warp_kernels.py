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


@pytest.mark.parametrize("kernel", ["tile", "simt", "px4"])
@pytest.mark.parametrize("nk,b,d,h,w,o,dtype", [
    (12, 1, 1, 8, 8, 64, "float32"),    # the model's K, one output tile, HW = one pixel tile
    (5, 2, 2, 3, 7, 70, "float32"),     # flow D = 2, batch 2, O past one tile, odd HW
    (22, 1, 1, 4, 17, 64, "float64"),   # the benchmark's K, P*D = 231 (not a multiple of 32)
    (16, 1, 2, 2, 9, 3, "float64"),     # K*D = 32 exactly: the largest the tiled kernel takes
    (9, 1, 4, 3, 5, 8, "float32"),      # K*D = 36: the tiled choice falls back to the scalar kernel
])
def test_pairwise_linear_forward_kernels_match_reference(monkeypatch, kernel, nk, b, d, h, w, o, dtype):
    """The Warp paths of ``pairwise_sqdiff_linear`` (tiled GEMM kernels; the scalar or the px4
    forward with the chunked backward) equal the materialise + 1x1 conv reference, forward and
    every gradient; the tiled one is taken exactly when K*D <= 32 and asked for."""
    import torch

    from twins_rt import ops
    from twins_rt.ops.pairwise_sqdiff_linear import warp as impl

    monkeypatch.setattr(impl, "forward_kernel", lambda: kernel)
    taken = []
    real = impl._forward_tile
    monkeypatch.setattr(impl, "_forward_tile", lambda *a: taken.append("fwd") or real(*a))
    real_bwd = impl._backward_tile
    monkeypatch.setattr(impl, "_backward_tile", lambda *a, **kw: taken.append("bwd") or real_bwd(*a, **kw))
    dt = getattr(torch, dtype)
    g = torch.Generator().manual_seed(nk * 100 + o)
    p = nk * (nk - 1) // 2
    preds = (torch.randn(nk, b, d, h, w, generator=g, dtype=dt) * 3).requires_grad_()
    weight = (torch.randn(o, p * d, generator=g, dtype=dt) / p ** 0.5).requires_grad_()
    bias = torch.randn(o, generator=g, dtype=dt).requires_grad_()
    up = torch.randn(b, o, h, w, generator=g, dtype=dt)
    want = ops.REFERENCES["pairwise_sqdiff_linear"](preds, weight, bias)
    got = ops.pairwise_sqdiff_linear(preds, weight, bias, backend="warp")
    tol = dict(rtol=1e-5, atol=1e-4) if dt == torch.float32 else dict(rtol=1e-11, atol=1e-10)
    torch.testing.assert_close(got, want, **tol)
    grads_want = torch.autograd.grad(want, (preds, weight, bias), up)
    grads_got = torch.autograd.grad(got, (preds, weight, bias), up)
    gtol = dict(rtol=1e-4, atol=1e-3) if dt == torch.float32 else dict(rtol=1e-10, atol=1e-9)
    for name, a, c in zip(("preds", "weight", "bias"), grads_got, grads_want):
        torch.testing.assert_close(a, c, **gtol, msg=lambda m, name=name: f"grad {name}: {m}")
    with torch.no_grad():
        torch.testing.assert_close(ops.pairwise_sqdiff_linear(preds, weight, None, backend="warp"),
                                   ops.REFERENCES["pairwise_sqdiff_linear"](preds, weight, None), **tol)
    fits = nk * d <= 32  # the tiled backward serves every forward but the scalar one
    want = ["bwd", "fwd"] if kernel == "tile" else ["bwd"] if kernel == "px4" else []
    assert sorted(set(taken)) == (want if fits else [])


def test_pair_matrix_gives_the_differences_in_weight_order():
    import torch

    from twins_rt.ops.pairwise_sqdiff_linear.warp import pair_matrix

    x = torch.randn(4, 2, 6, dtype=torch.float64)  # K = 4, D = 2, 6 pixels
    e = pair_matrix(4, 2, torch.float64, torch.device("cpu"))
    diffs = (e @ x.reshape(8, 6)).reshape(6, 2, 6)  # (P, D, pixels)
    pairs = [(i, j) for i in range(4) for j in range(i + 1, 4)]
    for p, (i, j) in enumerate(pairs):
        torch.testing.assert_close(diffs[p], x[i] - x[j])


def test_pairwise_forward_switch_is_validated(monkeypatch):
    from twins_rt.ops.pairwise_sqdiff_linear import warp as impl

    from twins_rt import kernel_config

    monkeypatch.setenv("TWINS_RT_PAIRWISE_FORWARD", "fast")
    kernel_config.reload()
    try:
        with pytest.raises(ValueError, match="TWINS_RT_PAIRWISE_FORWARD must be 'wide', 'px4', 'tile' or 'simt', got 'fast'"):
            impl.forward_kernel()
        with kernel_config.kernel_config(pairwise_forward="simt"):  # an override wins over the environment
            assert impl.forward_kernel() == "simt"
    finally:
        monkeypatch.delenv("TWINS_RT_PAIRWISE_FORWARD")
        kernel_config.reload()
    assert impl.forward_kernel() == "wide"


def test_split_reductions_match_reference_on_the_cpu(monkeypatch):
    """The split-K / split-pixel partial sums that only CUDA launches use (linear attention's
    state, the tiled pairwise weight gradient), forced on the CPU: 3 splits, the last one
    shorter, equal the unsplit reference."""
    import torch

    from twins_rt import ops
    from twins_rt.ops import _warp_runtime as rt

    calls = []

    def three(steps_total, blocks, device):
        calls.append(steps_total)
        steps = -(-steps_total // 3)
        return -(-steps_total // steps), steps

    monkeypatch.setattr(rt, "split_reduction", three)
    g = torch.Generator().manual_seed(3)
    nk, p, o = 6, 15, 5
    preds = torch.randn(nk, 2, 1, 5, 61, generator=g, dtype=torch.float64).requires_grad_()  # 5 pixel tiles of 64
    weight = torch.randn(o, p, generator=g, dtype=torch.float64).requires_grad_()
    up = torch.randn(2, o, 5, 61, generator=g, dtype=torch.float64)
    got = torch.autograd.grad(ops.pairwise_sqdiff_linear(preds, weight, None, backend="warp"), weight, up)[0]
    want = torch.autograd.grad(ops.REFERENCES["pairwise_sqdiff_linear"](preds, weight, None), weight, up)[0]
    torch.testing.assert_close(got, want, rtol=1e-10, atol=1e-9)
    q, k, v = (torch.randn(2, 200, 8, generator=g, dtype=torch.float64) for _ in range(3))  # 7 steps of 32 rows
    torch.testing.assert_close(ops.linear_attention(q, k, v, backend="warp"),
                               ops.REFERENCES["linear_attention"](q, k, v), rtol=1e-10, atol=1e-10)
    assert 5 in calls and 7 in calls, calls


def test_tiled_pairwise_float16_overloads_on_the_cpu():
    """The float16 overloads of the tiled pairwise kernels and of ``lin_fwd_px4`` (used on CUDA only: the registry
    keeps float16 off Warp's CPU backend) run here through the launchers directly: half
    inputs, float32 pair matrix and accumulation, half outputs, within half precision of
    the float64 reference, forward and every gradient."""
    import torch

    from twins_rt.ops import REFERENCES
    from twins_rt.ops.pairwise_sqdiff_linear import warp as impl

    g = torch.Generator().manual_seed(7)
    nk, b, d, h, w, o = 12, 2, 1, 3, 70, 64
    p = nk * (nk - 1) // 2
    preds = (torch.randn(nk, b, d, h, w, generator=g) * 2).half()
    weight = (torch.randn(o, p * d, generator=g) / p ** 0.5).half()
    bias = torch.randn(o, generator=g).half()
    up = torch.randn(b, o, h, w, generator=g).half()
    ref_in = [t.double().requires_grad_() for t in (preds, weight, bias)]
    want = REFERENCES["pairwise_sqdiff_linear"](*ref_in)
    want_grads = torch.autograd.grad(want, ref_in, up.double())
    got = impl._forward_tile(preds, weight, bias)
    got_grads = impl.backward(up, preds, weight, bias, needs_grad=(True, True, True))  # K*D = 12: the tiled path
    assert got.dtype == torch.float16 and all(gr.dtype == torch.float16 for gr in got_grads)
    px4 = impl._forward_px4(preds, weight, bias)  # float32 weights and sums; 210 pixels, not a multiple of 4
    assert px4.dtype == torch.float16
    for name, a, c in zip(("out", "g_preds", "g_weight", "g_bias", "px4 out"), (got, *got_grads, px4),
                          (want, *want_grads, want)):
        err = (a.double() - c).abs().max() / c.abs().max()
        assert err < 5e-3, f"{name}: relative error {err:.2e}"


def test_px4_pairwise_forward_reads_a_view_that_is_not_16_byte_aligned():
    """Predictions that are a slice of a larger tensor (their first element 7 floats past an
    allocation's start) are copied to an aligned buffer for the kernel's vector reads."""
    import torch

    from twins_rt.ops import REFERENCES
    from twins_rt.ops.pairwise_sqdiff_linear import warp as impl

    g = torch.Generator().manual_seed(9)
    nk, o = 6, 20
    big = torch.randn(nk + 1, 1, 1, 1, 7, generator=g)
    preds = big[1:]
    assert preds.is_contiguous() and preds.data_ptr() % 16
    weight = torch.randn(o, nk * (nk - 1) // 2, generator=g)
    torch.testing.assert_close(impl._forward_px4(preds, weight, None),
                               REFERENCES["pairwise_sqdiff_linear"](preds, weight, None), rtol=1e-5, atol=1e-4)


def test_warp_float16_matrix_on_the_cpu(warp_float16_on_cpu):
    """CUDA's float16 Warp path, emulated: the registry keeps float16 off Warp's CPU backend,
    but the float16 kernel overloads and the launchers' dtype handling are the same code on
    both devices. Allowed here for the test, every Warp case of the correctness matrix passes
    in float16 against the float32 reference (forward and every gradient), so a dtype bug of
    that path fails CI rather than only ``twins-rt check --devices cuda``."""
    import torch

    from twins_rt import verify

    results = [verify.compare(case, "warp", device="cpu", dtype=torch.float16)
               for case in verify.cases("test") if "warp" in verify.backends_for(case.op)]
    assert len(results) >= 20
    failed = [f"{r.op}/{r.case}: {r.message or r.worst_rel}" for r in results if not r.passed]
    assert not failed, failed


@pytest.mark.parametrize("choice", [dict(stereo_forward="window"), dict(pairwise_forward="px4")])
def test_opt_in_forwards_in_float16_as_cuda_runs_them(choice, warp_float16_on_cpu):
    """The float16 overloads of the window stereo forward (D-66: float16 features, the padded
    levels and the sums in float32) and of the px4 pairwise forward (D-65), as CUDA runs them:
    every case of their op in the correctness matrix, forward and gradients, against the
    float32 reference (the emulation of the matrix test above)."""
    import torch

    from twins_rt import verify
    from twins_rt.kernel_config import kernel_config

    op = "corr_lookup_fused" if "stereo_forward" in choice else "pairwise_sqdiff_linear"
    with kernel_config(**choice):
        results = [verify.compare(case, "warp", device="cpu", dtype=torch.float16)
                   for case in verify.cases("test") if case.op == op]
    failed = [f"{r.case}: {r.message or r.worst_rel}" for r in results if not r.passed]
    assert not failed and len(results) >= 3, failed


@pytest.mark.parametrize("row_max", [1024, 8])
def test_fused_stereo_backward_row_tiles_and_atomic_fallback(monkeypatch, row_max, warp_launches):
    """The stereo fused lookup's backward: a block per target row (``fused_tile.grad_rows``) up
    to ``ROW_TILE_MAX`` positions, global atomics (``fused.grad_pooled``) above; both match the
    reference's gradients, with NaN / huge coordinates and 5 levels (one launch for all). The
    switch asks for ``strips``, whose window 5 levels overflow (``auto`` would take ``levels``)."""
    import torch

    from twins_rt import ops
    from twins_rt.kernel_config import kernel_config
    from twins_rt.ops.corr_lookup_fused import warp as impl

    monkeypatch.setattr(impl, "ROW_TILE_MAX", row_max)
    taken = warp_launches
    gen = torch.Generator().manual_seed(5)
    b, c, h, w, levels, radius = 2, 6, 3, 37, 5, 2
    f1, f2 = (torch.randn((b, c, h, w), generator=gen, dtype=torch.float64) for _ in range(2))
    x = torch.rand((b, 1, h, w), generator=gen, dtype=torch.float64) * (w + 8) - 4
    x[0, 0, 0, 3], x[1, 0, 2, 5], x[1, 0, 0, 0] = float("nan"), 1e30, -3e9
    grads = {}
    for backend in ("warp", "torch"):
        leaves = [f1.clone().requires_grad_(), f2.clone().requires_grad_()]
        with kernel_config(stereo_backward="strips"):
            out = ops.corr_lookup_fused(*leaves, x, levels, radius, mode="stereo", backend=backend)
            grads[backend] = torch.autograd.grad(out, leaves, torch.ones_like(out))
    assert ("grad_rows" in taken) == (w <= row_max) and ("grad_pooled" in taken) == (w > row_max)
    for got, want in zip(grads["warp"], grads["torch"]):
        assert torch.isfinite(got).all()
        torch.testing.assert_close(got, want)


def test_tile_kernels_with_cooperative_cpu_lanes(monkeypatch):
    """The tile kernels' lane logic as CUDA runs it: with ``wp.config.enable_cpu_blocks`` Warp's
    CPU backend runs 8 cooperative lanes per block (fibers) instead of one, so per-lane work
    splits, partial last passes and every thread reaching the cooperative calls
    (``tile_scatter_add``, ``tile_matmul``) are exercised here. Every case of the ops with
    tiled Warp kernels passes against the reference, forward and every gradient."""
    import torch
    import warp as wp

    from twins_rt import verify
    from twins_rt.kernel_config import kernel_config

    monkeypatch.setattr(wp.config, "enable_cpu_blocks", True)
    tiled = ("corr_volume", "corr_lookup_fused", "linear_attention", "pairwise_sqdiff_linear")
    with kernel_config(cpu_tile_block_dim=8):
        results = [verify.compare(case, "warp", device="cpu", dtype=torch.float32)
                   for case in verify.cases("test") if case.op in tiled]
    assert len(results) == 22
    failed = [f"{r.op}/{r.case}: {r.message or r.worst_rel}" for r in results if not r.passed]
    assert not failed, failed


def test_linear_attention_fp16_backward_keeps_gext_in_float32() -> None:
    """float16 I/O at N = M = 12800 rows: ``g / den`` is about 1e-6, subnormal in float16. The
    Warp backward (CPU backend, float16 kernels) must match a float64 reference to float16's
    precision; with ``Gext`` stored in float16 the gradients lost most of their bits."""
    import torch
    import torch.nn.functional as F

    from twins_rt.ops.linear_attention import reference as lref
    from twins_rt.ops.linear_attention import warp as lwarp

    g = torch.Generator().manual_seed(0)
    n, d, e = 12800, 8, 8
    q, k, v = (torch.randn((1, n, d), generator=g) * 0.5 for _ in range(3))
    grad = torch.randn((1, n, e), generator=g)
    q16, k16, v16, g16 = (t.half() for t in (q, k, v, grad))
    leaves = [t.double().requires_grad_() for t in (q16, k16, v16)]
    want = torch.autograd.grad(lref.linear_attention(*leaves, eps=1e-6), leaves, g16.double())
    den = (F.elu(q16.double()) + 1) @ (F.elu(k16.double()) + 1).sum(1).unsqueeze(-1)
    assert (g16.double().abs() / den).median() < 6.1e-5  # g / den is subnormal in float16
    got = lwarp.backward(g16, q16, k16, v16, needs_grad=(True, True, True), eps=1e-6)
    for name, a, b in zip("qkv", got, want):
        assert a.dtype == torch.float16
        err = ((a.double() - b).norm() / b.norm()).item()
        assert err < 5e-3, f"g{name}: relative error {err:.2e} against the float64 reference"


@pytest.mark.parametrize("lanes", [1, 8])
def test_every_stereo_kernel_choice_matches_the_reference(monkeypatch, lanes, warp_launches):
    """The fused stereo lookup's forward (``stereo_forward``: ``gather``, the default, ``taps``,
    ``window``, ``rows`` or ``pooled``) and backward (``stereo_backward``: ``auto``, the default, ``strips``, ``levels``,
    ``chunks``, ``matrix``, ``gather`` or ``rows``) kernels: each pair
    passes every stereo case of the op's table against the reference, forward and gradients,
    with one lane per block and with 8 cooperative CPU lanes (partial strips, every thread at
    every barrier). Each choice launches the kernel it names where the case fits its limits."""
    import torch
    import warp as wp

    from twins_rt import verify
    from twins_rt.kernel_config import kernel_config

    monkeypatch.setattr(wp.config, "enable_cpu_blocks", lanes > 1)
    taken = warp_launches
    cases = [c for c in verify.cases("test") if c.op == "corr_lookup_fused" and c.id.startswith("stereo")]
    expect = {("gather", "auto"): {"stereo_lookup_levels", "stereo_grad_levels", "stereo_unpool_grad"},
              ("gather", "strips"): {"stereo_pool_levels", "stereo_lookup_levels", "stereo_grad_strips"},
              ("gather", "gather"): {"stereo_lookup_levels", "stereo_grad_levels", "stereo_grad_f2_rows"},
              ("gather", "levels"): {"stereo_lookup_levels", "stereo_grad_levels", "stereo_unpool_grad"},
              ("taps", "levels"): {"stereo_pool_levels", "stereo_lookup_taps", "stereo_grad_levels"},
              ("window", "levels"): {"stereo_pool_window", "stereo_lookup_window", "stereo_grad_levels"},
              ("gather", "chunks"): {"stereo_lookup_levels", "stereo_grad_chunks", "stereo_unpool_grad"},
              ("gather", "matrix"): {"stereo_lookup_levels", "stereo_grad_matrix"},
              ("rows", "strips"): {"stereo_lookup_rows", "stereo_grad_strips"},
              ("pooled", "rows"): {"stereo_lookup_pooled", "grad_rows"}}
    for (fwd, bwd), kernels in expect.items():
        taken.clear()
        with kernel_config(cpu_tile_block_dim=lanes, stereo_forward=fwd, stereo_backward=bwd):
            results = [verify.compare(case, "warp", device="cpu", dtype=torch.float32) for case in cases]
        failed = [f"{r.case}: {r.message or r.worst_rel}" for r in results if not r.passed]
        assert not failed and len(results) == len(cases) >= 5, (fwd, bwd, failed)
        assert kernels <= set(taken), (fwd, bwd, sorted(set(taken)))
        others = {"gather": ("stereo_lookup_rows", "stereo_lookup_pooled", "stereo_lookup_taps"),
                  "taps": ("stereo_lookup_rows", "stereo_lookup_pooled", "stereo_lookup_levels"),
                  "window": ("stereo_lookup_rows", "stereo_lookup_levels", "stereo_lookup_taps"),  # past WLEVELS: pooled
                  "rows": ("stereo_lookup_levels", "stereo_lookup_taps"),  # rows past WROW run pooled
                  "pooled": ("stereo_lookup_rows", "stereo_lookup_levels", "stereo_lookup_taps",
                             "stereo_grad_strips")}[fwd]
        # a gather backward past its limits runs the next kernel that fits (strips, then rows)
        others += {"gather": ("stereo_unpool_grad", "stereo_grad_chunks"),
                   "levels": ("stereo_grad_f2_rows", "stereo_grad_strips", "stereo_grad_chunks"),
                   "chunks": ("stereo_grad_f2_rows", "stereo_grad_strips", "stereo_grad_levels"),
                   # the table's row past MATRIX_WMAX runs chunks, the next that fits
                   "matrix": ("stereo_grad_f2_rows", "stereo_grad_strips", "stereo_grad_levels", "grad_rows"),
                   "auto": ("stereo_grad_f2_rows", "stereo_grad_strips", "stereo_grad_chunks"),
                   "strips": ("stereo_grad_f2_rows", "stereo_unpool_grad", "stereo_grad_chunks"),
                   "rows": ("stereo_grad_f2_rows", "stereo_unpool_grad", "stereo_grad_chunks")}[bwd]
        if bwd != "matrix":
            others += ("stereo_grad_matrix",)
        assert not set(others) & set(taken), (fwd, bwd, sorted(set(taken)))


@pytest.mark.parametrize("w2,levels,radius", [(37, 4, 4), (160, 4, 4), (13, 3, 2), (9, 4, 1)])
def test_stereo_window_forward_equals_the_taps_forward(w2, levels, radius):
    """``stereo_forward = "window"`` (D-66) gives the taps forward's outputs in float64 (the same
    products in the same channel order; the pooled levels' sums nested in pairs), and the
    reference's: a width not a multiple of 8 (the pooling's last thread), levels down to one
    or two positions, 11 channels (a partial channel step), windows past both ends and far
    outside (clamped once), NaN and infinite coordinates, and a NaN feature in ``f1`` (only
    its own pixel's outputs are NaN: the padding's zeros times it are selected away)."""
    import torch

    from twins_rt import ops
    from twins_rt.kernel_config import kernel_config
    from twins_rt.ops.corr_lookup_fused import reference

    gen = torch.Generator().manual_seed(w2 + levels)
    f1 = torch.randn((2, 11, 3, w2), generator=gen, dtype=torch.float64)
    f2 = torch.randn((2, 11, 3, w2), generator=gen, dtype=torch.float64)
    x = torch.rand((2, 1, 3, w2), generator=gen, dtype=torch.float64) * (w2 + 40) - 20
    x[0, 0, 0, 0], x[0, 0, 0, 1], x[1, 0, 2, 5] = float("nan"), float("inf"), -1e30
    x[1, 0, 1, 3], x[1, 0, 1, 4] = 3.0 * w2, -3.0 * w2
    f1[1, 4, 2, 6] = float("nan")
    outs = {}
    for fwd in ("taps", "window"):
        with kernel_config(stereo_forward=fwd):
            outs[fwd] = ops.corr_lookup_fused(f1, f2, x, levels, radius, mode="stereo", backend="warp")
    want = reference.corr_lookup_fused(f1, f2, x, levels, radius, mode="stereo")
    assert torch.equal(outs["window"].isnan(), want.isnan()) and outs["window"].isnan().any()
    torch.testing.assert_close(outs["window"], outs["taps"], rtol=1e-12, atol=1e-12, equal_nan=True)
    torch.testing.assert_close(outs["window"], want, rtol=1e-10, atol=1e-10, equal_nan=True)


@pytest.mark.parametrize("w2,levels", [(37, 4), (16, 4), (9, 3), (8, 1)])
def test_stereo_pool_window_writes_every_position_of_its_buffer(w2, levels):
    """``stereo_pool_window`` over a buffer filled with NaN: every position ends up written, each
    level row the floor pooling of ``f2`` by ``2**l`` between ``PAD`` zeros on both sides (the
    layout ``stereo_lookup_window`` reads), for widths not a multiple of 8."""
    import torch
    import torch.nn.functional as F

    from twins_rt.ops import _warp_runtime as rt

    k = rt.kernels("corr_lookup_fused")
    gen = torch.Generator().manual_seed(w2)
    f2 = torch.randn((2, 3, 2, w2), generator=gen, dtype=torch.float64)
    total = sum((w2 >> l) + 2 * k.PAD for l in range(levels))
    pyr = torch.full((2, 3, 2, total), float("nan"), dtype=torch.float64)
    rt.launch(k.stereo_pool_window, (2, 3, 2, -(-w2 // 8)), [rt.arr(f2), rt.arr(pyr), levels, rt.acc(f2.dtype, 1.0)],
              f2.device)
    rows, level = [], f2
    for l in range(levels):
        if l:
            level = F.avg_pool2d(level, (1, 2))  # floor pooling, nested as the reference's pyramid
        pad = torch.zeros((2, 3, 2, k.PAD), dtype=torch.float64)
        rows += [pad, level, pad]
    torch.testing.assert_close(pyr, torch.cat(rows, dim=3), rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("dtype_name", ["float32", "float64"])
@pytest.mark.parametrize("forward", ["gather", "taps", "window", "rows", "pooled"])
def test_stereo_target_levels_pool_once_for_many_lookups(forward, dtype_name, warp_launches):
    """D-70: ``corr_lookup_fused_levels`` builds, in torch ops, the buffer the stereo forward
    pools into at every call (gather and taps: ``stereo_pool_levels``' packed levels, window:
    ``stereo_pool_window``'s padded ones, up to its 4 levels; rows and pooled read none, nor
    gather and taps below 3 levels), bit for bit what the kernel pools (its width from the
    kernels' constants), and a lookup given it launches no pooling kernel and gives the same
    output and gradients, bit for bit, on every stereo case of the op's table and three of 4
    levels (odd and even widths), with a NaN feature and a NaN coordinate; the levels backward
    reads given packed levels too. A buffer made under another forward choice is not read:
    that call pools itself and is still right."""
    import torch

    from twins_rt import ops, verify
    from twins_rt.kernel_config import kernel_config
    from twins_rt.ops import _warp_runtime as rt
    from twins_rt.ops.corr_lookup_fused import warp as impl

    dtype = getattr(torch, dtype_name)
    k = rt.kernels("corr_lookup_fused")
    pools = {"stereo_pool_levels", "stereo_pool_window"}
    shapes = [tuple(int(p[1:]) for p in c.id.split("-")[1:]) for c in verify.cases("test")
              if c.op == "corr_lookup_fused" and c.id.startswith("stereo")]
    shapes += [(1, 3, 2, 37, 4, 3), (2, 4, 3, 16, 4, 4), (1, 2, 2, 13, 4, 0)]  # the window's 4 levels
    exact = dict(rtol=0, atol=0, equal_nan=True)
    built = 0
    for b, c, h, w2, levels, radius in shapes:
        gen = torch.Generator().manual_seed(w2 * 10 + levels)
        f1, f2 = (torch.randn((b, c, h, w2), generator=gen, dtype=dtype) for _ in range(2))
        coords = torch.rand((b, 1, h, w2), generator=gen, dtype=dtype) * (w2 + 6) - 3
        f2[0, 0, 0, 0] = float("nan")
        coords[-1, 0, -1, -1] = float("nan")
        f1, f2 = f1.requires_grad_(), f2.requires_grad_()
        case = f"B{b}-C{c}-H{h}-W{w2}-L{levels}-r{radius}"
        if forward in ("gather", "taps"):
            width = sum(w2 >> l for l in range(k.PACK0, levels)) if levels > k.PACK0 else 0
        elif forward == "window" and levels <= k.WLEVELS:
            width = sum((w2 >> l) + 2 * k.PAD for l in range(levels))
        else:
            width = 0
        with kernel_config(stereo_forward=forward):
            buf = ops.corr_lookup_fused_levels(f2, levels, radius, mode="stereo", backend="warp")
            assert (buf is None) == (width == 0), case
            warp_launches.clear()
            want = ops.corr_lookup_fused(f1, f2, coords, levels, radius, mode="stereo", backend="warp")
            pooled_at_call = pools & set(warp_launches)
            warp_launches.clear()
            got = ops.corr_lookup_fused(f1, f2, coords, levels, radius, mode="stereo", backend="warp",
                                        target_levels=buf)
            assert not pools & set(warp_launches), (case, warp_launches)
            g = torch.randn(want.shape, generator=gen, dtype=dtype)
            grads_want = torch.autograd.grad(want, [f1, f2], g)
            warp_launches.clear()
            grads_got = torch.autograd.grad(got, [f1, f2], g)
            # the levels backward's g_f1 reads the packed levels: given ones are not pooled again
            if buf is not None and forward in ("gather", "taps"):
                assert "stereo_grad_levels" in warp_launches and "stereo_pool_levels" not in warp_launches
        torch.testing.assert_close(got, want, **exact, msg=lambda m: f"{case}: {m}")
        for a, b_ in zip(grads_got, grads_want):
            torch.testing.assert_close(a, b_, **exact, msg=lambda m: f"{case}: {m}")
        if buf is None:
            continue
        built += 1
        assert not buf.requires_grad and pooled_at_call  # the call without it pooled
        assert buf.shape == (b, c, h, width), (case, tuple(buf.shape))
        if forward == "window":
            pyr = torch.full((b, c, h, width), float("nan"), dtype=dtype)
            rt.launch(k.stereo_pool_window, (b, c, h, -(-w2 // 8)),
                      [rt.arr(f2.detach()), rt.arr(pyr), levels, rt.acc(dtype, 1.0)], f2.device)
        else:
            pyr = impl._packed_levels(f2.detach(), levels)
        torch.testing.assert_close(buf, pyr, **exact, msg=lambda m: f"{case}: {m}")
        other = "window" if forward != "window" else "taps"
        with kernel_config(stereo_forward=other):
            warp_launches.clear()
            again = ops.corr_lookup_fused(f1, f2, coords, levels, radius, mode="stereo", backend="warp",
                                          target_levels=buf)
            other_reads = impl.levels_layout(radius, levels, w2)[2]
        assert bool(pools & set(warp_launches)) == bool(other_reads), (case, warp_launches)
        tol = 1e-10 if dtype == torch.float64 else 1e-5
        torch.testing.assert_close(again, want, rtol=tol, atol=tol, equal_nan=True)
    assert built >= (6 if forward in ("gather", "taps", "window") else 0), built


def test_stereo_target_levels_where_no_kernel_reads_them(warp_float16_on_cpu):
    """``corr_lookup_fused_levels`` is None on the torch backend and for flow (whose levels the
    lookup's torch pooling gives), a lookup on torch ignores a Warp buffer, a buffer of another
    image's shape is refused naming ``target_levels``, and float16 features get a float32
    buffer (the kernels' accumulator dtype) that the float16 lookup reads."""
    import torch

    from twins_rt import ops
    from twins_rt.kernel_config import kernel_config
    from twins_rt.ops.corr_lookup_fused import reference

    gen = torch.Generator().manual_seed(7)
    f1, f2 = (torch.randn((1, 4, 3, 40), generator=gen) for _ in range(2))
    coords = torch.rand((1, 1, 3, 40), generator=gen) * 40
    assert ops.corr_lookup_fused_levels(f2, 4, 4, mode="stereo", backend="torch") is None
    assert ops.corr_lookup_fused_levels(f2, 2, 4, mode="flow", backend="warp") is None
    with kernel_config(stereo_forward="taps"):
        buf = ops.corr_lookup_fused_levels(f2, 4, 4, mode="stereo", backend="warp")
        assert buf is not None and buf.dtype == torch.float32
        torch.testing.assert_close(ops.corr_lookup_fused(f1, f2, coords, 4, 4, mode="stereo", backend="torch",
                                                         target_levels=buf),
                                   ops.corr_lookup_fused(f1, f2, coords, 4, 4, mode="stereo", backend="torch"))
        with pytest.raises(ValueError, match="target_levels must be"):
            ops.corr_lookup_fused(f1, f2, coords, 4, 4, mode="stereo", backend="warp", target_levels=buf[:, :2])
        half = [t.half() for t in (f1, f2)]
        hbuf = ops.corr_lookup_fused_levels(half[1], 4, 4, mode="stereo", backend="warp")
        assert hbuf.dtype == torch.float32
        got = ops.corr_lookup_fused(*half, coords, 4, 4, mode="stereo", backend="warp", target_levels=hbuf)
    want = reference.corr_lookup_fused(*[t.float() for t in half], coords, 4, 4, mode="stereo")
    assert got.dtype == torch.float16
    torch.testing.assert_close(got.float(), want, atol=2e-3, rtol=2e-3)


@pytest.mark.parametrize("dtype_name", ["float32", "float64"])
def test_stereo_chunks_backward_sums_as_the_levels_backward(dtype_name):
    """``stereo_backward = "chunks"`` (a thread per 8 channels) adds the same terms in the same
    order as ``levels`` (a thread per channel): 11 channels (a partial chunk), batch 2, 4 levels
    (two packed), coordinates past both ends, NaN and infinite ones (their taps fall outside
    every level: no gradient) and a non-finite feature outside every window."""
    import torch

    from twins_rt import ops
    from twins_rt.kernel_config import kernel_config

    dtype = getattr(torch, dtype_name)
    gen = torch.Generator().manual_seed(5)
    f1, f2 = (torch.randn((2, 11, 3, 37), generator=gen, dtype=dtype) for _ in range(2))
    x = torch.rand((2, 1, 3, 37), generator=gen, dtype=dtype) * 50 - 8
    x[0, 0, 1, 3], x[1, 0, 2, 30] = float("nan"), float("inf")
    g = torch.randn((2, 4 * 7, 3, 37), generator=gen, dtype=dtype)
    grads = {}
    for bwd in ("levels", "chunks"):
        a, b = f1.clone().requires_grad_(), f2.clone().requires_grad_()
        with kernel_config(stereo_backward=bwd):
            out = ops.corr_lookup_fused(a, b, x, 4, 3, mode="stereo", backend="warp")
            grads[bwd] = torch.autograd.grad(out, [a, b], torch.where(torch.isfinite(out), g, torch.zeros_like(g)))
    tol = {torch.float32: 1e-5, torch.float64: 1e-12}[dtype]
    for want, got in zip(grads["levels"], grads["chunks"]):
        assert torch.isfinite(got).all()
        torch.testing.assert_close(got, want, atol=tol, rtol=tol)


@pytest.mark.parametrize("fwd,bwd", [("gather", "strips"), ("rows", "strips"), ("gather", "gather"), ("gather", "levels"),
                                     ("taps", "levels"), ("window", "levels"), ("gather", "chunks"),
                                     ("gather", "matrix")])
def test_stereo_kernels_gradcheck_in_float64(fwd, bwd):
    """float64 gradcheck of the stereo kernels (the ``gather`` forward, the default, ``taps`` or
    ``stereo_lookup_rows``; the ``stereo_grad_strips`` backward, the default, the ``gather`` or the
    ``levels`` one) at an odd width with coordinates past both ends, 3 levels (one of them packed by
    ``stereo_pool_levels``)."""
    import torch

    from twins_rt import ops
    from twins_rt.kernel_config import kernel_config

    gen = torch.Generator().manual_seed(3)
    f1, f2 = (torch.randn((2, 5, 2, 11), generator=gen, dtype=torch.float64).requires_grad_() for _ in range(2))
    x = (torch.rand((2, 1, 2, 11), generator=gen, dtype=torch.float64) * 17 - 3).requires_grad_(False)
    x = x + 0.37  # away from integer positions, where the interpolation has a kink
    with kernel_config(stereo_forward=fwd, stereo_backward=bwd):
        assert torch.autograd.gradcheck(
            lambda a, b: ops.corr_lookup_fused(a, b, x, 3, 2, mode="stereo", backend="warp"), (f1, f2),
            eps=1e-6, atol=1e-7)


def test_every_pairwise_forward_choice_matches_the_reference(warp_launches):
    """``pairwise_forward``: ``wide`` (the default: 64 register accumulators a thread, vec4
    weights), ``px4`` (4 pixels x 16 outputs a thread), ``tile`` and ``simt`` each pass every case of the op's table against the
    reference (forward and gradients), and each launches the kernel it names where it fits."""
    import torch

    from twins_rt import verify
    from twins_rt.kernel_config import kernel_config

    taken = warp_launches
    cases = [c for c in verify.cases("test") if c.op == "pairwise_sqdiff_linear"]
    for choice, kernel in (("wide", "lin_fwd_wide"), ("px4", "lin_fwd_px4"), ("tile", None), ("simt", "lin_fwd")):
        taken.clear()
        with kernel_config(pairwise_forward=choice):
            results = [verify.compare(case, "warp", device="cpu", dtype=torch.float32) for case in cases]
        failed = [f"{r.case}: {r.message or r.worst_rel}" for r in results if not r.passed]
        assert not failed and len(results) == len(cases) >= 3, (choice, failed)
        if kernel:
            assert kernel in taken, (choice, sorted(set(taken)))
        assert ("lin_fwd_wide" in taken) == (choice == "wide"), (choice, sorted(set(taken)))


@pytest.mark.parametrize("choice", ["wide", "px4"])
def test_wide_pairwise_forward_at_many_outputs_and_non_finite_predictions(choice):
    """``lin_fwd_wide`` past one block of 64 outputs (O = 70: a padded second block; ``lin_fwd_px4``:
    five blocks of 16, the last padded, and 21 pixels an image: 4 a thread, the last thread's
    last pixels past the image) and with a NaN and an Inf prediction, against the float64
    reference (NaN where the reference has NaN)."""
    import torch

    from twins_rt import ops
    from twins_rt.kernel_config import kernel_config
    from twins_rt.ops.pairwise_sqdiff_linear import reference

    gen = torch.Generator().manual_seed(1)
    k, b, d, h, w, o = 5, 2, 2, 3, 7, 70
    preds = torch.randn((k, b, d, h, w), generator=gen)
    preds[1, 0, 0, 1, 2], preds[3, 1, 1, 2, 6] = float("nan"), float("inf")
    weight = torch.randn((o, k * (k - 1) // 2 * d), generator=gen)
    bias = torch.randn(o, generator=gen)
    with kernel_config(pairwise_forward=choice):
        got = ops.pairwise_sqdiff_linear(preds, weight, bias, backend="warp")
    want = reference.pairwise_sqdiff_linear(preds.double(), weight.double(), bias.double())
    assert torch.equal(got.isnan(), want.isnan()) and got.isnan().any()
    torch.testing.assert_close(got.double().nan_to_num(0), want.nan_to_num(0), rtol=1e-5, atol=1e-4)


def _stereo_grads(f1, f2, x, g, levels, radius, bwd, wrt=(0, 1)):
    """``(g_f1, g_f2)`` of the Warp stereo lookup with ``stereo_backward = bwd`` (None where not asked)."""
    import torch

    from twins_rt import ops
    from twins_rt.kernel_config import kernel_config

    leaves = [t.clone().requires_grad_(i in wrt) for i, t in enumerate((f1, f2))]
    with kernel_config(stereo_backward=bwd):
        out = ops.corr_lookup_fused(*leaves, x, levels, radius, mode="stereo", backend="warp")
        got = torch.autograd.grad(out, [leaves[i] for i in wrt], torch.where(torch.isfinite(out), g, 0 * g))
    grads = [None, None]
    for i, v in zip(wrt, got):
        grads[i] = v
    return grads


@pytest.mark.parametrize("dtype_name", ["float32", "float64"])
@pytest.mark.parametrize("budget", [None, 1], ids=["one-chunk", "row-chunks"])
def test_stereo_matrix_backward_equals_the_levels_backward(monkeypatch, dtype_name, budget, warp_launches):
    """``stereo_backward = "matrix"`` (D-72: each row's coefficient matrix, then two GEMMs) gives the
    ``levels`` backward's gradients: 11 channels, batch 2, odd widths, 4 levels (down to two
    positions) and a radius past the coarse levels' width, coordinates past both ends, NaN and
    infinite ones (no gradient from them), in one chunk of rows and in one row a chunk
    (``MATRIX_BYTES``), to one input or both. Past ``MATRIX_WMAX`` the next backward runs."""
    import torch

    from twins_rt.ops.corr_lookup_fused import warp as impl

    dtype = getattr(torch, dtype_name)
    if budget is not None:
        monkeypatch.setattr(impl, "MATRIX_BYTES", budget)
    tol = {torch.float32: 2e-5, torch.float64: 1e-12}[dtype]
    for (b, c, h, w, levels, radius) in ((2, 11, 3, 37, 4, 3), (1, 5, 4, 16, 3, 4), (2, 3, 2, 9, 4, 1)):
        gen = torch.Generator().manual_seed(w + levels)
        f1, f2 = (torch.randn((b, c, h, w), generator=gen, dtype=dtype) for _ in range(2))
        x = torch.rand((b, 1, h, w), generator=gen, dtype=dtype) * (w + 13) - 8
        x[0, 0, 1, 3], x[-1, 0, -1, w - 2], x[-1, 0, 0, 1] = float("nan"), float("inf"), -1e30
        g = torch.randn((b, levels * (2 * radius + 1), h, w), generator=gen, dtype=dtype)
        want = _stereo_grads(f1, f2, x, g, levels, radius, "levels")
        for wrt in ((0, 1), (0,), (1,)):
            warp_launches.clear()
            got = _stereo_grads(f1, f2, x, g, levels, radius, "matrix", wrt)
            assert "stereo_grad_matrix" in warp_launches and "stereo_grad_levels" not in warp_launches
            assert warp_launches.count("stereo_grad_matrix") == (h if budget == 1 else 1)
            for i in range(2):
                if i not in wrt:
                    assert got[i] is None
                    continue
                assert torch.isfinite(got[i]).all()
                torch.testing.assert_close(got[i], want[i], atol=tol, rtol=tol)
    for limit, runs in ((w, True), (w - 1, False)):  # rows of exactly MATRIX_WMAX positions run it
        monkeypatch.setattr(impl, "MATRIX_WMAX", limit)
        warp_launches.clear()
        _stereo_grads(f1, f2, x, g, levels, radius, "matrix")
        assert ("stereo_grad_matrix" in warp_launches) == runs and ("stereo_grad_chunks" in warp_launches) != runs


@pytest.mark.parametrize("channels,budget_rows,launches", [(3, 2, 3), (3, 1.99, 5), (40, 0, 1)])
def test_stereo_matrix_backward_chunks_rows_within_its_budget(monkeypatch, warp_launches, channels, budget_rows,
                                                               launches):
    """The ``matrix`` backward's chunks: as many rows as ``MATRIX_BYTES`` holds of the padded
    ``(B, W, W_2p)`` row matrices (float64: 2 * 9 * 16 * 8 bytes a row here), or as ``f1``'s size
    holds where that is larger (40 channels: every row in one chunk with a budget of 0 bytes);
    the gradients the same either way."""
    import torch

    from twins_rt.ops.corr_lookup_fused import warp as impl

    b, h, w, levels, radius = 2, 5, 9, 2, 1
    monkeypatch.setattr(impl, "MATRIX_BYTES", int(budget_rows * b * w * 16 * 8))
    gen = torch.Generator().manual_seed(channels)
    f1, f2 = (torch.randn((b, channels, h, w), generator=gen, dtype=torch.float64) for _ in range(2))
    x = torch.rand((b, 1, h, w), generator=gen, dtype=torch.float64) * (w + 4) - 2
    g = torch.randn((b, levels * (2 * radius + 1), h, w), generator=gen, dtype=torch.float64)
    want = _stereo_grads(f1, f2, x, g, levels, radius, "levels")
    warp_launches.clear()
    got = _stereo_grads(f1, f2, x, g, levels, radius, "matrix")
    assert warp_launches.count("stereo_grad_matrix") == launches
    for a, ref in zip(got, want):
        torch.testing.assert_close(a, ref, atol=1e-12, rtol=1e-12)


def test_stereo_matrix_backward_in_float16_and_with_nonfinite_features(warp_float16_on_cpu):
    """The ``matrix`` backward with float16 features (float32 coordinates, as the model calls it on
    CUDA; float32 matrix and GEMMs, float16 gradients) against the float64 reference; and with a
    NaN in ``f2`` and an Inf in ``f1``: its gradients are non-finite exactly where the
    reference's are (whose dense volume's gradient, zero outside the windows, multiplies every
    feature of the row: ``0 * NaN``) and equal to it elsewhere."""
    import torch

    from twins_rt.ops.corr_lookup_fused import reference

    gen = torch.Generator().manual_seed(9)
    b, c, h, w, levels, radius = 2, 6, 3, 24, 3, 2
    f1, f2 = (torch.randn((b, c, h, w), generator=gen, dtype=torch.float64) for _ in range(2))
    x = (torch.rand((b, 1, h, w), generator=gen, dtype=torch.float64) * (w + 6) - 3)
    g = torch.randn((b, levels * (2 * radius + 1), h, w), generator=gen, dtype=torch.float64)

    def ref_grads(a, bb):
        a, bb = a.clone().requires_grad_(), bb.clone().requires_grad_()
        out = reference.corr_lookup_fused(a, bb, x, levels, radius, mode="stereo")
        return torch.autograd.grad(out, [a, bb], torch.where(torch.isfinite(out), g, 0 * g))  # as _stereo_grads

    want = ref_grads(f1, f2)
    got = _stereo_grads(f1.half(), f2.half(), x.float(), g.half(), levels, radius, "matrix")
    for a, ref in zip(got, want):
        assert a.dtype == torch.float16
        err = ((a.double() - ref).norm() / ref.norm()).item()
        assert err < 2e-3, err
    # the launcher itself hands back the I/O dtype (what the op's fake implementation promises;
    # eager autograd would cast a float32 gradient silently)
    from twins_rt.kernel_config import kernel_config
    from twins_rt.ops.corr_lookup_fused import warp as impl

    gd = torch.randn((b, levels * (2 * radius + 1), h, w), generator=gen).half()
    with kernel_config(stereo_backward="matrix"):
        raw = impl.backward(gd, f1.half(), x.float(), f2.half(), needs_grad=(True, False, True), radius=radius,
                            mode="stereo", num_levels=levels)
    assert raw[1] is None and raw[0].dtype == raw[2].dtype == torch.float16
    f1[1, 2, 0, 5], f2[0, 4, 2, 11] = float("inf"), float("nan")
    want = ref_grads(f1, f2)
    got = _stereo_grads(f1, f2, x, g, levels, radius, "matrix")
    for a, ref in zip(got, want):
        assert not torch.isfinite(ref).all()
        assert torch.equal(torch.isfinite(a), torch.isfinite(ref))
        fin = torch.isfinite(ref)
        torch.testing.assert_close(a[fin], ref[fin], atol=1e-10, rtol=1e-10)


def test_stereo_backward_auto_is_levels_unless_torch_is_asked_for_determinism():
    """``stereo_backward = "auto"`` (the default) takes ``levels``, whose ``g_f2`` atomics add in no
    fixed order on CUDA, and ``strips`` (no atomics) while ``torch.use_deterministic_algorithms``
    is on; an explicit choice is kept either way, and past ``levels``' limits the next kernel
    that fits runs (decision D-55)."""
    import torch

    from twins_rt.kernel_config import kernel_config
    from twins_rt.ops.corr_lookup_fused import warp as impl

    tile = impl.rt.kernels("corr_lookup_fused_tile")
    was = torch.are_deterministic_algorithms_enabled()
    try:
        for deterministic, want in ((False, "levels"), (True, "strips")):
            torch.use_deterministic_algorithms(deterministic)
            assert impl.stereo_backward_kernel(4, 4, 160, tile) == want
            with kernel_config(stereo_backward="levels"):
                assert impl.stereo_backward_kernel(4, 4, 160, tile) == "levels"
            with kernel_config(stereo_backward="chunks"):
                assert impl.stereo_backward_kernel(4, 5, 160, tile) == "chunks"
        torch.use_deterministic_algorithms(False)
        # a radius past levels' (and gather's) taps: strips where its window fits, else rows
        big = tile.TAPS // 2
        assert impl.stereo_backward_kernel(big, 1, 160, tile) in ("strips", "rows")
        with pytest.raises(Exception, match="stereo_backward"), kernel_config(stereo_backward="bogus"):
            impl.stereo_backward_kernel(4, 4, 160, tile)
    finally:
        torch.use_deterministic_algorithms(was)


@pytest.mark.parametrize("rows", [None, 4])
def test_simt_linear_attention_forward_matches_the_reference(monkeypatch, rows, warp_launches):
    """``attention_forward = "simt"`` (D-61): every case of the op's table (odd sizes, batch > 1,
    heads) against the reference, forward and gradients (the backward is the tile one), with
    one row chunk and with chunks of 4 rows (several partials summed); it launches
    ``state_simt`` and ``attend_simt`` and no concatenated ``[V | 1]``."""
    import torch

    from twins_rt import verify
    from twins_rt.kernel_config import kernel_config
    from twins_rt.ops.linear_attention import warp as impl

    monkeypatch.setattr(impl, "SIMT_ROWS", rows)
    taken, cats = warp_launches, []
    real_cat = impl._ones_col
    monkeypatch.setattr(impl, "_ones_col", lambda v: cats.append(v.shape) or real_cat(v))
    cases = [c for c in verify.cases("test") if c.op == "linear_attention"]
    with kernel_config(attention_forward="simt"):
        with torch.no_grad():
            for case in cases:
                x = case.build(torch.Generator().manual_seed(0), torch.device("cpu"), torch.float64)
                got = case.call(x, "warp")
                torch.testing.assert_close(got, case.reference(x), atol=1e-10, rtol=1e-10, msg=lambda m: f"{case.id}: {m}")
        assert {"state_simt", "attend_simt"} <= set(taken) and not {"state", "attend"} & set(taken), sorted(set(taken))
        assert not cats  # the forward makes no [V | 1] copy
        results = [verify.compare(case, "warp", device="cpu", dtype=torch.float32) for case in cases]
    failed = [f"{r.case}: {r.message or r.worst_rel}" for r in results if not r.passed]
    assert not failed and len(results) == len(cases) >= 4, failed


@pytest.mark.parametrize("rows", [None, 4])
def test_vec_linear_attention_forward_matches_the_reference(monkeypatch, rows, warp_launches):
    """``attention_forward = "vec"`` (D-68): every case of the op's table against the reference,
    forward and gradients (the backward is the tile one), in float64 to 1e-10 and through the
    op's float32 comparison, with the default row chunks and chunks of 4 rows (several partials
    summed). Cases whose D and E are multiples of 8 (batch > 1, N not a multiple of the 4 rows
    a thread) launch ``state_vec`` and ``attend_vec``; the rest fall back to the tile kernels."""
    import torch

    from twins_rt import verify
    from twins_rt.kernel_config import kernel_config
    from twins_rt.ops.linear_attention import warp as impl

    monkeypatch.setattr(impl, "VEC_ROWS", rows)
    cases = [c for c in verify.cases("test") if c.op == "linear_attention"]
    vec_cases = 0
    with kernel_config(attention_forward="vec"):
        with torch.no_grad():
            for case in cases:
                x = case.build(torch.Generator().manual_seed(0), torch.device("cpu"), torch.float64)
                warp_launches.clear()
                got = case.call(x, "warp")
                torch.testing.assert_close(got, case.reference(x), atol=1e-10, rtol=1e-10, msg=lambda m: f"{case.id}: {m}")
                fits = x["q"].shape[-1] % 8 == 0 and x["v"].shape[-1] % 8 == 0
                vec_cases += fits
                want = ["state_vec", "attend_vec"] if fits else ["state", "attend"]
                assert warp_launches == want, (case.id, warp_launches)
        results = [verify.compare(case, "warp", device="cpu", dtype=torch.float32) for case in cases]
    failed = [f"{r.case}: {r.message or r.worst_rel}" for r in results if not r.passed]
    assert not failed and len(results) == len(cases) >= 4, failed
    assert vec_cases >= 2


def test_vec_linear_attention_operands_strided_unaligned_float16_and_non_finite(monkeypatch, warp_float16_on_cpu):
    """The vec forward (D-68) on operands it cannot view as they are (a transposed key, a value
    sliced out of a wider tensor, a query one element into its storage: not 16-byte aligned)
    gives the contiguous result; float16 as CUDA runs it (accumulated in float32) against the
    float32 reference; and non-finite inputs: a NaN key makes every output NaN, a NaN or
    infinite query only its own row, as in the reference."""
    import torch

    from twins_rt import ops
    from twins_rt.kernel_config import kernel_config
    from twins_rt.ops.linear_attention import reference, warp as impl

    monkeypatch.setattr(impl, "VEC_ROWS", 8)
    gen = torch.Generator().manual_seed(3)
    q, k = (torch.randn((2, 21, 16), generator=gen) for _ in range(2))
    v = torch.randn((2, 21, 24), generator=gen)
    with kernel_config(attention_forward="vec"):
        want = ops.linear_attention(q, k, v, backend="warp")
        torch.testing.assert_close(want, reference.linear_attention(q, k, v), atol=1e-5, rtol=1e-5)
        q_off = torch.randn(2 * 21 * 16 + 1, generator=gen)
        q_off[1:] = q.flatten()
        q_un = q_off[1:].view(2, 21, 16)
        k_t = k.transpose(1, 2).contiguous().transpose(1, 2)
        v_wide = torch.cat([v, torch.randn((2, 21, 5), generator=gen)], dim=2)[:, :, :24]
        assert q_un.data_ptr() % 16 and k_t.stride(-1) != 1 and not v_wide.is_contiguous()
        torch.testing.assert_close(ops.linear_attention(q_un, k_t, v_wide, backend="warp"), want, atol=1e-6, rtol=1e-6)
        got = ops.linear_attention(q.half(), k.half(), v.half(), backend="warp")
        assert got.dtype == torch.float16
        torch.testing.assert_close(got.float(), reference.linear_attention(q.half().float(), k.half().float(),
                                                                         v.half().float()), atol=2e-3, rtol=2e-3)
        for name, (b, n, d), bad in (("q", (1, 4, 2), float("nan")), ("q", (0, 7, 9), float("inf")),
                                     ("q", (0, 3, 1), float("-inf")), ("k", (1, 3, 0), float("nan"))):
            x = {"q": q.clone(), "k": k.clone(), "v": v}
            x[name][b, n, d] = bad
            got = ops.linear_attention(x["q"], x["k"], x["v"], backend="warp")
            want_bad = reference.linear_attention(x["q"], x["k"], x["v"])
            assert torch.equal(torch.isfinite(got), torch.isfinite(want_bad)), name
            both = torch.isfinite(got)
            torch.testing.assert_close(got[both], want_bad[both], atol=1e-5, rtol=1e-5)
        # phi(q) . z underflows and a subnormal eps: the denominator's reciprocal is infinite, and
        # the kernel divides as the reference does (0, where a multiply by it gave NaN)
        low = torch.full_like(q, -200.0)
        got = ops.linear_attention(low, low, v, eps=1e-39, backend="warp")
        assert torch.equal(got, reference.linear_attention(low, low, v, eps=1e-39))


def _attention_gradcheck(d: int, e: int):
    """float64 gradcheck of the Warp linear attention (the kernel switches the caller set) on
    ``(2, 9, d)`` queries and keys and ``(2, 9, e)`` values; returns those inputs."""
    import torch

    from twins_rt import ops

    gen = torch.Generator().manual_seed(4)
    q, k = (torch.randn((2, 9, d), generator=gen, dtype=torch.float64).requires_grad_() for _ in range(2))
    v = torch.randn((2, 9, e), generator=gen, dtype=torch.float64).requires_grad_()
    assert torch.autograd.gradcheck(lambda a, b, c: ops.linear_attention(a, b, c, backend="warp"), (q, k, v),
                                    eps=1e-6, atol=1e-7)
    return q, k, v


@pytest.mark.parametrize("rows", [None, 4])
def test_vec_linear_attention_backward_matches_the_reference(monkeypatch, rows, warp_launches):
    """``attention_backward = "vec"`` (D-69): every case of the op's table, gradients against the
    reference in float64 to 1e-10 (cases whose D and E are multiples of 8 run ``rowstats_vec``,
    ``grad_rows_vec``, ``state_vec_w`` and ``rows_phi_vec`` and none of the tile backward's
    kernels; the rest the tile ones) and through ``verify.compare`` in float32, with the default
    row chunks and chunks of 4; a gradient to one input runs only its kernels; float64
    gradcheck; strided and expanded gradients."""
    import torch

    from twins_rt import ops, verify
    from twins_rt.kernel_config import kernel_config
    from twins_rt.ops.linear_attention import reference, warp as impl

    monkeypatch.setattr(impl, "VEC_ROWS", rows)
    cases = [c for c in verify.cases("test") if c.op == "linear_attention"]
    vec_cases = 0
    with kernel_config(attention_backward="vec"):
        for case in cases:
            x = case.build(torch.Generator().manual_seed(1), torch.device("cpu"), torch.float64)
            leaves = [x[n].detach().requires_grad_() for n in ("q", "k", "v")]
            out = ops.linear_attention(*leaves, backend="warp")
            g = torch.randn(out.shape, generator=torch.Generator().manual_seed(2), dtype=torch.float64)
            warp_launches.clear()
            got = torch.autograd.grad(out, leaves, g)
            fits = x["q"].shape[-1] % 8 == 0 and x["v"].shape[-1] % 8 == 0
            vec_cases += fits
            kernels = set(warp_launches)
            if fits:
                assert {"state_vec", "rowstats_vec", "grad_rows_vec", "state_vec_w", "rows_phi_vec"} == kernels, kernels
            else:
                assert not any(k.endswith("_vec") or k.endswith("_vec_w") for k in kernels), kernels
            refs = [t.detach().requires_grad_() for t in leaves]
            want = torch.autograd.grad(reference.linear_attention(*refs), refs, g)
            for name, a, b in zip("qkv", got, want):
                torch.testing.assert_close(a, b, atol=1e-10, rtol=1e-10, msg=lambda m: f"{case.id} g{name}: {m}")
        results = [verify.compare(case, "warp", device="cpu", dtype=torch.float32) for case in cases]
        q, k, v = _attention_gradcheck(8, 16)
        gen = torch.Generator().manual_seed(5)
        warp_launches.clear()
        gq, = torch.autograd.grad(ops.linear_attention(q, k.detach(), v.detach(), backend="warp"), [q],
                                  torch.randn((2, 9, 16), generator=gen, dtype=torch.float64))
        assert "state_vec_w" not in warp_launches and "rows_phi_vec" not in warp_launches, warp_launches
        for g in (torch.randn((2, 16, 9), generator=gen, dtype=torch.float64).transpose(1, 2),  # strided
                  torch.ones((), dtype=torch.float64).expand(2, 9, 16)):  # expanded (a sum's gradient)
            out = ops.linear_attention(q, k, v, backend="warp")
            got = torch.autograd.grad(out, [q, k, v], g)
            want = torch.autograd.grad(reference.linear_attention(q, k, v), [q, k, v], g)
            for a, b in zip(got, want):
                torch.testing.assert_close(a, b, atol=1e-10, rtol=1e-10)
    failed = [f"{r.case}: {r.message or r.worst_rel}" for r in results if not r.passed]
    assert not failed and len(results) == len(cases) >= 4, failed
    assert vec_cases >= 2


def test_vec_linear_attention_backward_in_float16_as_cuda_runs_it(warp_float16_on_cpu):
    """float16 I/O through the vec forward and backward (float32 ``g / den`` into ``grad_rows_vec``
    and ``state_vec_w``: their mixed overloads) against the float32 reference's gradients, and
    a NaN key: every gradient NaN, as in the reference."""
    import torch

    from twins_rt import ops
    from twins_rt.kernel_config import kernel_config
    from twins_rt.ops.linear_attention import reference

    gen = torch.Generator().manual_seed(6)
    base = [torch.randn(s, generator=gen) * 0.5 for s in ((1, 21, 16), (1, 17, 16), (1, 17, 8))]
    g = torch.randn((1, 21, 8), generator=gen)
    half = [t.half().requires_grad_() for t in base]
    full = [t.half().float().requires_grad_() for t in base]
    with kernel_config(attention_forward="vec", attention_backward="vec"):
        got = torch.autograd.grad(ops.linear_attention(*half, backend="warp"), half, g.half())
        want = torch.autograd.grad(reference.linear_attention(*full), full, g)
        for a, b in zip(got, want):
            assert a.dtype == torch.float16
            torch.testing.assert_close(a.float(), b, atol=5e-3, rtol=5e-3)
        bad = [t.detach().clone().requires_grad_() for t in base]
        with torch.no_grad():
            bad[1][0, 3, 0] = float("nan")
        got = torch.autograd.grad(ops.linear_attention(*bad, backend="warp"), bad, g)
    refs = [t.detach().clone().requires_grad_() for t in bad]
    want = torch.autograd.grad(reference.linear_attention(*refs), refs, g)
    for a, b in zip(got, want):
        assert torch.equal(torch.isfinite(a), torch.isfinite(b)) and not torch.isfinite(b).all()


def test_simt_linear_attention_float16_and_non_finite_inputs(monkeypatch, warp_float16_on_cpu):
    """float16 as CUDA runs it (accumulated in float32; the registry keeps float16 off Warp's CPU
    backend, allowed here) against the float32 reference, and non-finite inputs: a NaN key
    makes every output NaN, a NaN or infinite query only its own row, as in the reference."""
    import torch

    from twins_rt import ops
    from twins_rt.kernel_config import kernel_config
    from twins_rt.ops.linear_attention import reference, warp as impl

    monkeypatch.setattr(impl, "SIMT_ROWS", 8)
    gen = torch.Generator().manual_seed(2)
    q, k = (torch.randn((2, 19, 10), generator=gen) for _ in range(2))
    v = torch.randn((2, 19, 13), generator=gen)
    with kernel_config(attention_forward="simt"):
        got = ops.linear_attention(q.half(), k.half(), v.half(), backend="warp")
        want = reference.linear_attention(q.half().float(), k.half().float(), v.half().float())
        assert got.dtype == torch.float16
        torch.testing.assert_close(got.float(), want, atol=2e-3, rtol=2e-3)
        for name, (b, n, d), bad in (("q", (1, 4, 2), float("nan")), ("q", (0, 7, 9), float("inf")),
                                     ("k", (1, 3, 0), float("nan"))):
            x = {"q": q.clone(), "k": k.clone(), "v": v}
            x[name][b, n, d] = bad
            got = ops.linear_attention(x["q"], x["k"], x["v"], backend="warp")
            want = reference.linear_attention(x["q"], x["k"], x["v"])
            assert torch.equal(torch.isfinite(got), torch.isfinite(want)) and not torch.isfinite(want).all(), name
            both = torch.isfinite(got)
            torch.testing.assert_close(got[both], want[both], atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("rows", [None, 4])
def test_simt_linear_attention_backward_matches_the_reference(monkeypatch, rows, warp_launches):
    """``attention_backward = "simt"`` (D-61): every case of the op's table, gradients against the
    reference (``verify.compare``), with one row chunk and with chunks of 4 rows; it launches
    ``state_simt`` and ``gemm_simt`` and none of the backward's tile GEMMs; and float64 gradcheck."""
    import torch

    from twins_rt import verify
    from twins_rt.kernel_config import kernel_config
    from twins_rt.ops.linear_attention import warp as impl

    monkeypatch.setattr(impl, "SIMT_ROWS", rows)
    taken = warp_launches
    cases = [c for c in verify.cases("test") if c.op == "linear_attention"]
    with kernel_config(attention_backward="simt"):
        results = [verify.compare(case, "warp", device="cpu", dtype=torch.float32) for case in cases]
        _attention_gradcheck(5, 6)
    failed = [f"{r.case}: {r.message or r.worst_rel}" for r in results if not r.passed]
    assert not failed and len(results) == len(cases) >= 4, failed
    assert {"state_simt", "gemm_simt", "rowstats4"} <= set(taken), sorted(set(taken))
    assert not {"gemm_nt_dphi", "gemm_phi_nn"} & set(taken), sorted(set(taken))  # (the forward is the tile one)


def test_simt_linear_attention_backward_in_float16_as_cuda_runs_it(warp_float16_on_cpu):
    """float16 I/O through the simt backward (a float32 ``Gext`` into ``gemm_simt`` and
    ``state_simt``: their mixed overloads) against the float32 reference's gradients."""
    import torch

    from twins_rt import ops
    from twins_rt.kernel_config import kernel_config
    from twins_rt.ops.linear_attention import reference

    gen = torch.Generator().manual_seed(6)
    base = [torch.randn(s, generator=gen) * 0.5 for s in ((1, 21, 10), (1, 17, 10), (1, 17, 12))]
    g = torch.randn((1, 21, 12), generator=gen)
    half = [t.half().requires_grad_() for t in base]
    full = [t.half().float().requires_grad_() for t in base]
    with kernel_config(attention_backward="simt"):
        got = torch.autograd.grad(ops.linear_attention(*half, backend="warp"), half, g.half())
    want = torch.autograd.grad(reference.linear_attention(*full), full, g)
    for a, b in zip(got, want):
        assert a.dtype == torch.float16
        torch.testing.assert_close(a.float(), b, atol=5e-3, rtol=5e-3)
