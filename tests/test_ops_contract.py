"""Bad inputs raise the named errors; backend selection follows the contract."""

from __future__ import annotations

import inspect
import logging
import sys

import pytest
import torch

from twins_rt import ops
from twins_rt.ops import _registry


def _feat(*shape, **kw):
    return torch.randn(*shape, **kw)


BAD_CALLS = [
    ("corr_volume rank", lambda: ops.corr_volume(_feat(2, 3, 4), _feat(2, 3, 4), mode="stereo"), ValueError, "f1"),
    ("corr_volume shapes", lambda: ops.corr_volume(_feat(1, 3, 4, 5), _feat(1, 3, 4, 6), mode="stereo"),
     ValueError, "f2 must have the shape"),
    ("corr_volume dtype", lambda: ops.corr_volume(_feat(1, 3, 4, 5), _feat(1, 3, 4, 5).double(), mode="flow"),
     TypeError, "dtype"),
    ("corr_volume device", lambda: ops.corr_volume(_feat(1, 3, 4, 5), _feat(1, 3, 4, 5, device="meta"),
                                                   mode="flow"), ValueError, "device"),
    ("corr_volume int", lambda: ops.corr_volume(torch.ones(1, 3, 4, 5, dtype=torch.int64),
                                                torch.ones(1, 3, 4, 5, dtype=torch.int64), mode="stereo"),
     TypeError, "floating-point"),
    ("corr_volume mode", lambda: ops.corr_volume(_feat(1, 3, 4, 5), _feat(1, 3, 4, 5), mode="depth"),
     ValueError, "mode"),
    ("corr_pyramid levels", lambda: ops.corr_pyramid(_feat(1, 2, 3, 8), 0, mode="stereo"), ValueError,
     "num_levels"),
    ("corr_pyramid too small", lambda: ops.corr_pyramid(_feat(1, 2, 3, 2), 3, mode="stereo"), ValueError,
     "too small"),
    ("corr_lookup radius", lambda: ops.corr_lookup([_feat(1, 2, 3, 3)], _feat(1, 1, 2, 3), -1, mode="stereo"),
     ValueError, "radius"),
    ("corr_lookup coords channels", lambda: ops.corr_lookup([_feat(1, 2, 3, 3)], _feat(1, 2, 2, 3), 1,
                                                            mode="stereo"), ValueError, "coords"),
    ("corr_lookup pyramid type", lambda: ops.corr_lookup(_feat(1, 2, 3, 3), _feat(1, 1, 2, 3), 1, mode="stereo"),
     TypeError, "pyramid"),
    ("corr_lookup pyramid shape", lambda: ops.corr_lookup([_feat(1, 2, 4, 3)], _feat(1, 1, 2, 3), 1,
                                                          mode="stereo"), ValueError, "pyramid[0]"),
    ("corr_lookup_fused levels", lambda: ops.corr_lookup_fused(_feat(1, 2, 3, 8), _feat(1, 2, 3, 8),
                                                               _feat(1, 1, 3, 8), 0, 1, mode="stereo"),
     ValueError, "num_levels"),
    ("corr_lookup_fused radius type", lambda: ops.corr_lookup_fused(_feat(1, 2, 3, 8), _feat(1, 2, 3, 8),
                                                                    _feat(1, 1, 3, 8), 1, 1.5, mode="stereo"),
     TypeError, "radius"),
    ("corr_lookup_fused coords shape", lambda: ops.corr_lookup_fused(_feat(1, 2, 3, 8), _feat(1, 2, 3, 8),
                                                                     _feat(1, 2, 3, 7), 1, 1, mode="flow"),
     ValueError, "coords"),
    ("linear_attention D", lambda: ops.linear_attention(_feat(1, 4, 3), _feat(1, 5, 2), _feat(1, 5, 2)),
     ValueError, "k must have the feature size"),
    ("linear_attention M", lambda: ops.linear_attention(_feat(1, 4, 3), _feat(1, 5, 3), _feat(1, 6, 2)),
     ValueError, "v must have the length"),
    ("linear_attention batch", lambda: ops.linear_attention(_feat(2, 4, 3), _feat(1, 5, 3), _feat(1, 5, 2)),
     ValueError, "leading"),
    ("linear_attention rank", lambda: ops.linear_attention(_feat(4, 3), _feat(5, 3), _feat(5, 2)),
     ValueError, "q must have"),
    ("linear_attention eps", lambda: ops.linear_attention(_feat(1, 4, 3), _feat(1, 5, 3), _feat(1, 5, 2), eps=0.0),
     ValueError, "eps"),
    ("pairwise K", lambda: ops.pairwise_sqdiff(_feat(1, 2, 1, 3, 3)), ValueError, "K >= 2"),
    ("pairwise rank", lambda: ops.pairwise_sqdiff(_feat(2, 1, 3, 3)), ValueError, "preds"),
    ("pairwise_linear weight", lambda: ops.pairwise_sqdiff_linear(_feat(3, 1, 1, 3, 3), _feat(4, 2)),
     ValueError, "weight"),
    ("pairwise_linear bias", lambda: ops.pairwise_sqdiff_linear(_feat(3, 1, 1, 3, 3), _feat(4, 3), _feat(5)),
     ValueError, "bias"),
]


@pytest.mark.parametrize("call,error,match", [pytest.param(c, e, m, id=i) for i, c, e, m in BAD_CALLS])
def test_bad_input_raises_named_error(call, error, match):
    with pytest.raises(error, match=match.replace("[", r"\[").replace("]", r"\]")):
        call()


def test_unknown_backend_lists_choices():
    with pytest.raises(ValueError, match="backend must be one of"):
        ops.pairwise_sqdiff(_feat(2, 1, 1, 3, 3), backend="cuda")


def test_explicit_backend_that_cannot_run_raises_with_reasons():
    x = _feat(2, 1, 1, 3, 3, dtype=torch.bfloat16)
    with pytest.raises(ops.BackendError, match="bfloat16 not supported"):
        ops.pairwise_sqdiff(x, backend="warp")


def test_env_backend_is_used(monkeypatch):
    seen = []
    real = _registry.select_backend

    def spy(*args, **kwargs):
        chosen = real(*args, **kwargs)
        seen.append(chosen.name)
        return chosen

    # every public op selects through _wiring.dispatch
    monkeypatch.setattr(sys.modules["twins_rt.ops._wiring"], "select_backend", spy)
    monkeypatch.setenv("TWINS_RT_BACKEND", "warp")  # auto picks torch for it on the CPU
    ops.pairwise_sqdiff(_feat(2, 1, 1, 3, 3))
    assert seen == ["warp"]


def test_env_backend_unknown_raises(monkeypatch):
    monkeypatch.setenv("TWINS_RT_BACKEND", "nope")
    with pytest.raises(ValueError, match="TWINS_RT_BACKEND"):
        ops.pairwise_sqdiff(_feat(2, 1, 1, 3, 3))


def test_auto_falls_back_with_one_warning(monkeypatch, caplog):
    monkeypatch.setenv("TWINS_RT_BACKEND", "warp")
    _registry._warn_once.cache_clear()
    x = _feat(2, 1, 1, 3, 3, dtype=torch.bfloat16)  # warp does not take bfloat16 on the CPU
    with caplog.at_level(logging.WARNING, logger="twins_rt.ops"):
        a = ops.pairwise_sqdiff(x)
        b = ops.pairwise_sqdiff(x)
    assert torch.equal(a, b)
    warnings = [r for r in caplog.records if "falls back" in r.getMessage()]
    assert len(warnings) == 1 and "'torch'" in warnings[0].getMessage()


def test_auto_on_cpu_picks_torch():
    chosen = ops.select_backend("corr_volume", None, torch.device("cpu"), torch.float32)
    assert chosen.name == "torch"


def test_op_backends_context_is_strict_and_scoped():
    x = _feat(2, 1, 1, 3, 3, dtype=torch.bfloat16)
    with ops.op_backends({"pairwise_sqdiff": "warp"}):
        with pytest.raises(ops.BackendError):
            ops.pairwise_sqdiff(x)
    assert ops.pairwise_sqdiff(x).dtype == torch.bfloat16  # auto again outside the block
    with pytest.raises(ValueError, match="unknown op"):
        with ops.op_backends({"corr": "warp"}):
            pass
    with pytest.raises(ValueError, match="op_backends\\['corr_volume'\\]"):
        with ops.op_backends({"corr_volume": "cuda"}):
            pass


def test_linear_attention_reference_does_not_overflow_in_half():
    q = torch.randn(1, 4096, 16).to(torch.bfloat16)
    k = (torch.randn(1, 4096, 16) + 3).to(torch.bfloat16)  # phi(k) ~ 4: sums ~ 1.6e4 per feature
    v = torch.randn(1, 4096, 8).to(torch.bfloat16) * 100
    out = ops.linear_attention(q, k, v, backend="torch")
    ref = ops.linear_attention(q.float(), k.float(), v.float(), backend="torch")
    assert out.dtype == torch.bfloat16 and torch.isfinite(out).all()
    torch.testing.assert_close(out.float(), ref, rtol=2e-2, atol=2e-1)


def test_auto_priority_on_cuda_follows_the_measurements():
    table = _registry._AUTO_PRIORITY["cuda"]
    assert set(table) == set(ops.OPS)
    assert all("torch" in order for order in table.values())  # and torch is the final fallback anyway
    # dispatch itself (host-side; no CUDA tensor needed): what auto picks for CUDA inputs
    picked = {op: ops.select_backend(op, None, torch.device("cuda"), torch.float32).name for op in ops.OPS}
    assert picked == {"corr_volume": "torch", "corr_lookup": "warp", "corr_lookup_fused": "warp",
                      "linear_attention": "torch", "pairwise_sqdiff": "warp", "pairwise_sqdiff_linear": "torch",
                      "ms_deform_attn": "warp",  # as timed on the H100 (D-51)
                      "depthwise_conv2d": "warp"}  # as timed on the H100 (D-53)
    # a kernel size the Warp depthwise convolution does not take falls back to torch (cuDNN)
    assert ops.select_backend("depthwise_conv2d", None, torch.device("cuda"), torch.float16, kernel=5).name == "torch"
    # the torch pairwise layer materialises P*D channels: auto moves to warp above the budget
    big = dict(k=22, d=1, o=64, pixels=2048 * 1024, itemsize=4)  # 1.8 GiB of pair channels
    small = dict(k=22, d=1, o=64, pixels=640 * 320, itemsize=4)  # 180 MiB
    assert ops.select_backend("pairwise_sqdiff_linear", None, torch.device("cuda"), torch.float32, **big).name == "warp"
    assert ops.select_backend("pairwise_sqdiff_linear", None, torch.device("cuda"), torch.float32,
                              **small).name == "torch"
    # without autograd the torch layer materialises in bounded row chunks: it stays the choice
    assert ops.select_backend("pairwise_sqdiff_linear", None, torch.device("cuda"), torch.float32,
                              **big, needs_grad=False).name == "torch"
    # bfloat16 is not a warp dtype: the lookups fall back to torch
    assert ops.select_backend("corr_lookup_fused", None, torch.device("cuda"), torch.bfloat16).name == "torch"


EMPTY_CALLS = [
    ("linear_attention-M0", lambda be: ops.linear_attention(_feat(1, 5, 4), _feat(1, 0, 4), _feat(1, 0, 3), backend=be),
     (1, 5, 3)),
    ("linear_attention-N0", lambda be: ops.linear_attention(_feat(1, 0, 4), _feat(1, 3, 4), _feat(1, 3, 3), backend=be),
     (1, 0, 3)),
    ("pairwise_sqdiff-B0", lambda be: ops.pairwise_sqdiff(_feat(3, 0, 1, 4, 4), backend=be), (0, 3, 4, 4)),
    ("pairwise_sqdiff_linear-B0", lambda be: ops.pairwise_sqdiff_linear(_feat(3, 0, 1, 4, 4), _feat(5, 3), backend=be),
     (0, 5, 4, 4)),
    ("corr_lookup_fused-B0", lambda be: ops.corr_lookup_fused(_feat(0, 4, 4, 8), _feat(0, 4, 4, 8),
                                                               torch.zeros(0, 2, 4, 8), 2, 1, mode="flow", backend=be),
     (0, 18, 4, 8)),
    ("corr_volume-B0", lambda be: ops.corr_volume(_feat(0, 4, 4, 8), _feat(0, 4, 4, 8), mode="stereo", backend=be),
     (0, 4, 8, 8)),
]


@pytest.mark.parametrize("backend", ["torch", "warp", "opencl"])
@pytest.mark.parametrize("call,shape", [pytest.param(c, s, id=i) for i, c, s in EMPTY_CALLS])
def test_empty_inputs_give_empty_or_exact_outputs(call, shape, backend):
    out = call(backend)
    assert tuple(out.shape) == shape and torch.isfinite(out).all()
    if shape == (1, 5, 3):  # no keys: the numerator and normaliser are 0, the output is 0
        assert (out == 0).all()


@pytest.mark.parametrize("mode", ["stereo", "flow"])
def test_float32_coords_with_half_features(mode):
    """Half-precision features take float32 positions (sampled in float32); other mixes are refused."""
    g = torch.Generator().manual_seed(3)
    f1, f2 = torch.randn(1, 8, 4, 300, generator=g), torch.randn(1, 8, 4, 300, generator=g)
    coords = torch.rand(1, 1 if mode == "stereo" else 2, 4, 300, generator=g) * 3 + 280.3  # x near 281..283
    if mode == "flow":
        coords[:, 1] = coords[:, 1] - 280.0  # y inside the 4 rows
    ref = ops.REFERENCES["corr_lookup_fused"](f1, f2, coords, 2, 2, mode=mode)
    half = ops.corr_lookup_fused(f1.bfloat16(), f2.bfloat16(), coords, 2, 2, mode=mode, backend="torch")
    coarse = ops.corr_lookup_fused(f1.bfloat16(), f2.bfloat16(), coords.bfloat16(), 2, 2, mode=mode, backend="torch")
    err_fp32_coords = (half.float() - ref).abs().max()
    err_half_coords = (coarse.float() - ref).abs().max()
    assert err_fp32_coords < err_half_coords  # bf16 positions are 2 px coarse at x = 281
    pyr = ops.corr_pyramid(ops.corr_volume(f1.bfloat16(), f2.bfloat16(), mode=mode), 2, mode=mode)
    ops.corr_lookup(pyr, coords, 2, mode=mode, backend="torch")  # accepted
    with pytest.raises(TypeError, match="or float32 for half-precision"):
        ops.corr_lookup_fused(f1.double(), f2.double(), coords, 2, 2, mode=mode)


def test_backend_capabilities_are_fields_and_missing_ops_are_reasons():
    import dataclasses

    from twins_rt.ops._registry import BACKENDS, Backend

    assert BACKENDS["warp"].graph_capturable and not BACKENDS["warp"].host_staged
    assert not BACKENDS["opencl"].graph_capturable and BACKENDS["opencl"].host_staged
    partial = dataclasses.replace(BACKENDS["warp"], name="warp", ops=("corr_volume",))
    assert isinstance(partial, Backend)
    reasons = partial.not_supported_reasons("linear_attention", torch.device("cpu"), torch.float32)
    assert reasons == ["backend 'warp' does not implement linear_attention"]
    with pytest.raises(ops.BackendError, match="does not implement linear_attention"):
        partial.module("linear_attention")
    assert partial.not_supported_reasons("corr_volume", torch.device("cpu"), torch.float32, mode="stereo",
                                         shape=(1, 2, 3, 4)) == []


def test_dispatch_runs_every_backend_through_its_module(monkeypatch):
    """``_wiring.dispatch`` treats the backends alike: it builds the KernelCall for the chosen
    backend (post applied) and runs that backend's module on it, ``torch`` (directly, autograd
    by torch) as well as a kernel backend (through ``torch.ops.twins_rt``); a tensor from
    ``call`` means nothing to launch."""
    from twins_rt.ops._wiring import KernelCall, dispatch

    preds = _feat(3, 2, 1, 4, 5)
    calls = []
    torch_module = _registry.backend_module("pairwise_sqdiff", "torch")
    real_forward = torch_module.forward
    monkeypatch.setattr(torch_module, "forward", lambda *a, **k: calls.append("torch module") or real_forward(*a, **k))

    def call(chosen):
        calls.append(f"call {chosen}")
        return KernelCall((preds,), post=lambda out: out * 2)

    common = dict(device=preds.device, dtype=preds.dtype, features=dict(k=3, d=1), call=call)
    want = ops.REFERENCES["pairwise_sqdiff"](preds)
    torch.testing.assert_close(dispatch("pairwise_sqdiff", "torch", **common), 2 * want)
    assert calls == ["call torch", "torch module"]
    calls.clear()
    torch.testing.assert_close(dispatch("pairwise_sqdiff", "warp", **common), 2 * want)
    assert calls == ["call warp"]  # the kernel call is built for the chosen backend, the torch module idle
    empty = torch.zeros(0)
    assert dispatch("pairwise_sqdiff", "warp", **{**common, "call": lambda _chosen: empty}) is empty
    # no backend is special in dispatch: torch runs a module like the others
    src = inspect.getsource(dispatch)
    assert '"torch"' not in src and "'torch'" not in src


def test_pairwise_linear_torch_path_chunks_rows_without_autograd(monkeypatch):
    """Over the materialisation budget and without autograd, the torch pairwise layer runs in
    row chunks (each within the budget) and gives the whole-image result; with autograd it
    materialises once and its gradients are the reference's."""
    from twins_rt.ops.pairwise_sqdiff_linear import reference as pref
    from twins_rt.ops.pairwise_sqdiff_linear import torch as torch_backend

    gen = torch.Generator().manual_seed(2)
    preds = torch.randn((5, 2, 1, 7, 6), generator=gen, dtype=torch.float64)
    weight = torch.randn((4, 10), generator=gen, dtype=torch.float64)
    bias = torch.randn((4,), generator=gen, dtype=torch.float64)
    want = pref.pairwise_sqdiff_linear(preds, weight, bias)
    row_bytes = 10 * 2 * 6 * 8  # P*D channels of one image row, both images, float64
    monkeypatch.setattr(torch_backend, "AUTO_MATERIALISE_BUDGET_BYTES", 3 * row_bytes)
    shapes = []
    real = pref.pairwise_sqdiff_linear
    monkeypatch.setattr(pref, "pairwise_sqdiff_linear", lambda p, *a: shapes.append(p.shape[3]) or real(p, *a))
    with torch.no_grad():
        got = ops.pairwise_sqdiff_linear(preds, weight, bias, backend="torch")
    assert shapes == [3, 3, 1]  # 7 rows in chunks of 3
    # Not bit equality: a chunk is another matmul size, and BLAS may sum the P*D = 10 products
    # in another order for it (3.6e-15 apart on an AMD EPYC). Ten float64 products of O(10)
    # values round to within ~1e-14; 1e-12 leaves room and still catches a wrong chunk.
    torch.testing.assert_close(got, want, rtol=1e-12, atol=1e-12)
    shapes.clear()
    w = weight.clone().requires_grad_()
    out = ops.pairwise_sqdiff_linear(preds, w, bias, backend="torch")
    assert shapes == [7]
    (g,) = torch.autograd.grad(out.sum(), [w])
    w2 = weight.clone().requires_grad_()
    (g2,) = torch.autograd.grad(real(preds, w2, bias).sum(), [w2])
    torch.testing.assert_close(g, g2)


def test_a_volume_past_warps_32_bit_offsets_is_a_reason_for_warp():
    """Warp's kernels index with 32-bit byte offsets: a flow volume of 2**29 float32 entries
    (2 GiB, under the old entry-count limit of 2**31) is a reason for Warp, so auto selection
    takes the next backend and never launches a GEMM that would wrap around; float16 halves
    the bytes and fits."""
    pytest.importorskip("warp")
    warp = ops.BACKENDS["warp"]
    cpu = torch.device("cpu")
    shape = (1, 8, 128, 128)  # flow: HW = 16384 -> 2**28 entries, 1 GiB float32
    assert warp.not_supported_reasons("corr_volume", cpu, torch.float32, mode="flow", shape=shape) == []
    big = (2, 8, 128, 128)  # two images: 2**29 entries, 2 GiB float32
    (reason,) = warp.not_supported_reasons("corr_volume", cpu, torch.float32, mode="flow", shape=big)
    assert "2.0 GiB" in reason and "32-bit offsets" in reason
    cuda = torch.device("cuda")  # where Warp takes float16 (only the reasons are asked: no device needed)
    assert warp.not_supported_reasons("corr_volume", cuda, torch.float16, mode="flow", shape=big) == []


def test_the_trace_time_constants_carry_dynamos_mark_without_importing_it():
    """The backend choice, the kernel parameters' encoding and the lookup's level layout are
    constants to ``torch.compile`` (``_registry.assume_constant_result``): marked as
    ``torch.compiler.assume_constant_result`` marks a function, which is that one attribute
    (if a torch changes its decorator, this fails), and without importing dynamo, which a
    process that never compiles does not load (checked in a fresh interpreter)."""
    import subprocess
    from pathlib import Path

    import torch._dynamo  # noqa: F401  (the decorator's own import, here on purpose)

    def plain():
        return 0

    marked = torch.compiler.assume_constant_result(plain)
    assert marked is plain and vars(plain) == {"_dynamo_marked_constant": True}
    import importlib

    from twins_rt.ops import _wiring

    fused = importlib.import_module("twins_rt.ops.corr_lookup_fused")  # the package, not the op
    constants = [_registry._select_at_trace_time, _wiring._encode, fused._levels_layout]
    assert all(vars(f).get("_dynamo_marked_constant") is True for f in constants)
    root = Path(__file__).resolve().parents[1]
    code = ("import sys, torch, twins_rt.ops, twins_rt.deploy.aot_package, twins_rt.deploy, twins_rt.models\n"
            "print(sorted(m for m in ('torch._dynamo', 'timm', 'torchvision', 'twins_rt.deploy.engine') if m in sys.modules))")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, cwd=root,
                         env={**__import__("os").environ, "PYTHONPATH": str(root)})
    assert res.returncode == 0 and res.stdout.strip() == "[]", (res.stdout, res.stderr[-2000:])
