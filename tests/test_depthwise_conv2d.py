"""depthwise_conv2d (decision D-53) beyond the generic op matrix: the op's verify cases (odd
sizes, images smaller than the kernel, batch > 1, with and without a bias) already run forward,
every gradient and float64 gradcheck for Warp in ``test_ops.py``; here: the gradients asked for
alone, non-finite inputs, half precision, channels-last views, the argument checks, the other
kernel sizes, the backends that do not implement it, and the encoder's DepthwiseConv module."""

from __future__ import annotations

import re

import pytest
import torch
from torch import nn

from twins_rt import ops, verify
from twins_rt.models.encoder import DepthwiseConv
from twins_rt.ops._registry import BackendError, every_op_on

REF = ops.REFERENCES["depthwise_conv2d"]


def test_the_generic_matrix_holds_its_cases():
    assert {c.id for c in verify.cases("test") if c.op == "depthwise_conv2d"} >= {"N2-11x10-C33-K7",
                                                                                "N1-1x17-C7-K7-nobias"}
    assert verify.backends_for("depthwise_conv2d") == ["warp"]
    # C = 1 with a bias: the weight and bias gradients once shared a storage there
    assert "N2-5x6-C1-K7" in {c.id for c in verify.cases("test") if c.op == "depthwise_conv2d"}
    assert len([c for c in verify.cases("gradcheck") if c.op == "depthwise_conv2d"]) == 3


def test_only_the_touched_gradients_are_computed():
    """A frozen weight and bias: only g_x; a frozen input: only g_weight and g_bias."""
    gen = torch.Generator().manual_seed(2)
    x, w, b = torch.randn((2, 5, 6, 3), generator=gen), torch.randn((3, 1, 7, 7), generator=gen), torch.randn(3)
    xg = x.clone().requires_grad_()
    (gx,) = torch.autograd.grad(ops.depthwise_conv2d(xg, w, b, backend="warp").sum(), [xg])
    (rx,) = torch.autograd.grad(REF(xg, w, b).sum(), [xg])
    torch.testing.assert_close(gx, rx, atol=2e-5, rtol=2e-5)
    wg, bg = w.clone().requires_grad_(), b.clone().requires_grad_()
    got = torch.autograd.grad(ops.depthwise_conv2d(x, wg, bg, backend="warp").sum(), [wg, bg])
    want = torch.autograd.grad(REF(x, wg, bg).sum(), [wg, bg])
    for a, c in zip(got, want):
        torch.testing.assert_close(a, c, atol=2e-5, rtol=2e-5)


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf")])
def test_non_finite_inputs_spread_as_the_reference_spreads_them(bad):
    """A non-finite pixel reaches exactly the outputs whose window holds it (NaN or +-Inf as the
    reference gives them); the zero padding never reads a clamped non-finite neighbour."""
    gen = torch.Generator().manual_seed(3)
    x = torch.randn((2, 9, 11, 4), generator=gen, dtype=torch.float64)
    x[0, 0, 0, 1] = bad  # a corner: the clamped reads of the padding land on it
    x[1, 4, 10, 2] = bad
    w = torch.randn((4, 1, 7, 7), generator=gen, dtype=torch.float64)
    b = torch.randn(4, generator=gen, dtype=torch.float64)
    leaves = [t.clone().requires_grad_() for t in (x, w, b)]
    got = ops.depthwise_conv2d(*leaves, backend="warp")
    want = REF(*[t.detach() for t in leaves])
    assert not torch.isfinite(want).all() and torch.isfinite(want).any()
    torch.testing.assert_close(got, want, equal_nan=True)
    # gradients: finite exactly where the reference's are
    ref_leaves = [t.detach().clone().requires_grad_() for t in (x, w, b)]
    g = torch.randn(want.shape, generator=gen, dtype=torch.float64)
    for a, c in zip(torch.autograd.grad(got, leaves, g), torch.autograd.grad(REF(*ref_leaves), ref_leaves, g)):
        torch.testing.assert_close(a, c, equal_nan=True)


def test_float16_is_accumulated_in_float32(warp_float16_on_cpu):
    gen = torch.Generator().manual_seed(4)
    x = torch.randn((1, 12, 19, 40), generator=gen)
    w = torch.randn((40, 1, 7, 7), generator=gen) / 7
    b = torch.randn(40, generator=gen)
    got = ops.depthwise_conv2d(x.half(), w.half(), b.half(), backend="warp")
    assert got.dtype == torch.float16
    want = REF(x.half().double(), w.half().double(), b.half().double())
    # one rounding of the float32 sum to float16
    torch.testing.assert_close(got.double(), want, atol=2e-3, rtol=1e-3)


def test_a_channels_last_view_is_the_input_without_a_copy():
    """The encoder passes ``x.permute(0, 2, 3, 1)`` of a channels-last NCHW tensor: contiguous
    already, and the result equals the one of a contiguous copy."""
    gen = torch.Generator().manual_seed(5)
    nchw = torch.randn((2, 6, 9, 10), generator=gen).contiguous(memory_format=torch.channels_last)
    view = nchw.permute(0, 2, 3, 1)
    assert view.is_contiguous()
    w, b = torch.randn((6, 1, 7, 7), generator=gen), torch.randn(6, generator=gen)
    torch.testing.assert_close(ops.depthwise_conv2d(view, w, b, backend="warp"),
                               ops.depthwise_conv2d(view.contiguous(), w, b, backend="warp"), atol=0, rtol=0)
    torch.testing.assert_close(ops.depthwise_conv2d(view, w, b, backend="warp"), REF(view, w, b), atol=2e-5, rtol=2e-5)


def test_argument_checks_name_the_input():
    x = torch.randn((1, 4, 4, 3))
    with pytest.raises(ValueError, match=r"weight must be \(C, 1, K, K\)"):
        ops.depthwise_conv2d(x, torch.randn((3, 1, 6, 6)))
    with pytest.raises(ValueError, match=r"weight must be \(C, 1, K, K\)"):
        ops.depthwise_conv2d(x, torch.randn((4, 1, 7, 7)))
    with pytest.raises(ValueError, match=r"bias must be \(C,\)"):
        ops.depthwise_conv2d(x, torch.randn((3, 1, 7, 7)), torch.randn(4))
    with pytest.raises(TypeError, match="weight must have the dtype of x"):
        ops.depthwise_conv2d(x, torch.randn((3, 1, 7, 7), dtype=torch.float64))
    with pytest.raises(ValueError, match="x must have 4 dimensions"):
        ops.depthwise_conv2d(x[0], torch.randn((3, 1, 7, 7)))


def test_other_kernel_sizes_run_on_torch_and_warp_says_why_not():
    x, w = torch.randn((1, 5, 5, 2)), torch.randn((2, 1, 3, 3))
    torch.testing.assert_close(ops.depthwise_conv2d(x, w), REF(x, w))
    with pytest.raises(BackendError, match="kernel size 7 only"):
        ops.depthwise_conv2d(x, w, backend="warp")


def test_backends_that_do_not_implement_it_leave_it_to_auto():
    assert "depthwise_conv2d" not in every_op_on("opencl")
    assert every_op_on("warp")["depthwise_conv2d"] == "warp"
    with pytest.raises(BackendError, match="does not implement depthwise_conv2d"):
        ops.depthwise_conv2d(torch.randn((1, 3, 3, 1)), torch.randn((1, 1, 7, 7)), backend="opencl")


def test_auto_takes_warp_on_cuda_for_the_kernel_size_it_has():
    """Measured faster than cuDNN on the H100 (D-53): auto takes Warp on CUDA at kernel size 7 in
    float32 and float16, torch (cuDNN) for other sizes and bfloat16, and torch on the CPU (the
    reference)."""
    for dtype in (torch.float32, torch.float16):
        assert ops.select_backend("depthwise_conv2d", None, torch.device("cuda"), dtype, kernel=7,
                                  channels=96).name == "warp"
        assert ops.select_backend("depthwise_conv2d", None, torch.device("cuda"), dtype, kernel=3,
                                  channels=96).name == "torch"
    assert ops.select_backend("depthwise_conv2d", None, torch.device("cpu"), torch.float32, kernel=7,
                              channels=96).name == "torch"
    # bfloat16 is not a Warp dtype: cuDNN keeps it
    assert ops.select_backend("depthwise_conv2d", None, torch.device("cuda"), torch.bfloat16, kernel=7,
                              channels=96).name == "torch"


def _conv(c: int = 5, k: int = 7) -> nn.Conv2d:
    torch.manual_seed(6)
    return nn.Conv2d(c, c, k, padding=k // 2, groups=c)


def test_depthwise_conv_module_keeps_the_parameters_and_the_result():
    conv = _conv()
    mod = DepthwiseConv.of(conv)
    assert mod.weight is conv.weight and mod.bias is conv.bias
    assert list(mod.state_dict()) == list(conv.state_dict())
    x = torch.randn((2, 5, 9, 12))
    torch.testing.assert_close(mod(x), conv(x), atol=0, rtol=0)  # torch backend: the same F.conv2d call
    mod.backends = {"depthwise_conv2d": "warp"}
    out = mod(x)
    assert out.shape == x.shape and out.permute(0, 2, 3, 1).is_contiguous()
    torch.testing.assert_close(out, conv(x), atol=2e-5, rtol=2e-5)


def test_depthwise_conv_module_follows_conv2d_autocast_policy(warp_float16_on_cpu):
    conv = _conv()
    mod = DepthwiseConv.of(conv)
    x = torch.randn((1, 5, 8, 8))
    with torch.autocast("cpu", dtype=torch.bfloat16):
        want = conv(x)
        got = mod(x)
    assert got.dtype == want.dtype == torch.bfloat16
    torch.testing.assert_close(got, want, atol=0, rtol=0)
    mod.backends = {"depthwise_conv2d": "warp"}
    with torch.autocast("cpu", dtype=torch.float16):
        got = mod(x)
    assert got.dtype == torch.float16
    torch.testing.assert_close(got.float(), conv(x), atol=3e-2, rtol=3e-2)
    # bfloat16 on Warp (no bfloat16 kernel): convolved in float32, the result cast back
    with torch.autocast("cpu", dtype=torch.bfloat16):
        got = mod(x)
    assert got.dtype == torch.bfloat16
    torch.testing.assert_close(got, DepthwiseConv.of(conv)(x.bfloat16().float()).bfloat16(), atol=1e-2, rtol=1e-2)


@pytest.mark.parametrize("conv", [nn.Conv2d(4, 4, 7, padding=3), nn.Conv2d(4, 4, 7, padding=2, groups=4),
                                  nn.Conv2d(4, 4, 7, padding=3, groups=4, stride=2),
                                  nn.Conv2d(4, 4, (7, 5), padding=3, groups=4)])
def test_depthwise_conv_refuses_other_convolutions(conv):
    with pytest.raises(ValueError, match="not a depthwise same-size convolution"):
        DepthwiseConv.of(conv)


def test_one_channel_gradients_do_not_share_storage():
    """C = 1: the weight gradient's transpose is contiguous already; it must still be a copy, or
    g_weight and g_bias share one storage (the custom op path, as under create_graph, refuses that)."""
    gen = torch.Generator().manual_seed(7)
    x = torch.randn((1, 4, 5, 1), generator=gen, dtype=torch.float64)
    w = torch.randn((1, 1, 7, 7), generator=gen, dtype=torch.float64, requires_grad=True)
    b = torch.randn(1, generator=gen, dtype=torch.float64, requires_grad=True)
    g = torch.randn((1, 4, 5, 1), generator=gen, dtype=torch.float64)
    gw, gb = torch.autograd.grad(ops.depthwise_conv2d(x, w, b, backend="warp"), (w, b), g, create_graph=True)
    assert gw.untyped_storage().data_ptr() != gb.untyped_storage().data_ptr()
    rw, rb = torch.autograd.grad(REF(x, w, b), (w, b), g)
    torch.testing.assert_close(gw, rw)
    torch.testing.assert_close(gb, rb)


class _Block(nn.Module):
    """A ConvNeXt block's shape: a convolution, the Warp depthwise convolution, the permute to
    channels-last, LayerNorm and a linear layer, the permute back and the residual."""

    def __init__(self) -> None:
        super().__init__()
        torch.manual_seed(0)
        self.pw = nn.Conv2d(16, 32, 1)
        self.dw = DepthwiseConv.of(nn.Conv2d(32, 32, 7, padding=3, groups=32))
        self.dw.backends = {"depthwise_conv2d": "warp"}
        self.ln, self.fc = nn.LayerNorm(32), nn.Linear(32, 32)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.pw(x)
        y = self.fc(self.ln(self.dw(x).permute(0, 2, 3, 1))).permute(0, 3, 1, 2)
        return x + y


def test_compiled_the_op_reads_a_channels_last_convolution_output_without_a_copy(monkeypatch):
    """Under inductor's layout optimisation (always on for CPU convolutions with mkldnn, on CUDA
    where inductor's heuristic picks it; forced here) a convolution's output is channels-last, so
    the block's ``permute(0, 2, 3, 1)`` of it is already the op's contiguous (N, H, W, C) input.
    The ops' input layout tag (D-56) lets the compiled graph hand that view to the op as it is:
    with inductor's default for custom ops (the strides eager tracing saw) it copied the view
    into NCHW order first, and the launcher then copied it back."""
    import re

    import torch._inductor.config as inductor_config
    from torch._inductor.utils import run_and_get_code

    from twins_rt.ops import _wiring

    assert _wiring.INPUT_LAYOUT in torch.ops.twins_rt.depthwise_conv2d.default.tags
    monkeypatch.setattr(inductor_config, "force_layout_optimization", True)
    monkeypatch.setattr(inductor_config, "fx_graph_cache", False)  # its key does not hold the ops' tags
    torch._dynamo.reset()
    block, x = _Block().eval(), torch.randn(2, 16, 20, 24)
    with torch.no_grad():
        want = block(x)
        got, codes = run_and_get_code(torch.compile(block, fullgraph=True), x)
    torch._dynamo.reset()
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-5)
    code = "\n".join(codes)
    conv = re.search(r"(buf\d+) = extern_kernels\.convolution\(", code)
    call = re.search(r"torch\.ops\.twins_rt\.depthwise_conv2d\.default\('warp', \[([^,]+)", code)
    assert conv and call, code[-3000:]
    assert call.group(1) == f"reinterpret_tensor({conv.group(1)}", call.group(0)  # a view of it, no copy


def test_compiled_with_freezing_the_taps_are_a_constant(monkeypatch):
    """The Warp launcher takes the weight as its ``(K*K, C)`` taps, transposed in the public
    function (D-71): compiled, that transpose is a graph op, so inductor's freezing folds it
    into a constant (the op's second input is a frozen parameter and no kernel copies it);
    without freezing the graph copies it, where the launcher did before. Same results."""
    import torch._inductor.config as inductor_config
    from torch._inductor.utils import run_and_get_code

    monkeypatch.setattr(inductor_config, "fx_graph_cache", False)
    block, x = _Block().eval(), torch.randn(2, 16, 20, 24)
    calls = {}
    for freezing in (False, True):
        torch._dynamo.reset()
        with torch.inference_mode(), inductor_config.patch(freezing=freezing):
            want = block(x)
            got, codes = run_and_get_code(torch.compile(block, fullgraph=True, options={"freezing": freezing}), x)
        torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-5)
        code = "\n".join(codes)
        call = re.search(r"torch\.ops\.twins_rt\.depthwise_conv2d\.default\('warp', \[(.*)\], '", code)
        assert call, code[-3000:]
        taps = call.group(1).rsplit(", ", 2)[-2]  # the inputs: x's view, the taps, the bias
        copies = re.findall(r"^\s*(\w*fused\w*depthwise_conv2d\w*)\(", code, flags=re.M)  # a kernel feeding the op
        calls[freezing] = (taps, copies)
    torch._dynamo.reset()
    assert calls[True][0].startswith("_frozen_param") and not calls[True][1], calls[True]
    assert not calls[False][0].startswith("_frozen_param") and calls[False][1], calls[False]


@pytest.mark.parametrize("rows", [4, 2])
def test_rows_forward_matches_the_reference(rows, warp_launches):
    """``dwconv_forward = "rows4"`` / ``"rows2"`` (D-62: that kernel at every size): the op's
    table, forward and every gradient (the input gradient runs the same kernel, flipped) by
    ``verify.compare``, float64 gradcheck, and non-finite pixels at a corner and inside, where a
    block's clamped rows and columns read them."""
    from twins_rt.kernel_config import kernel_config

    cases = [c for c in verify.cases("test") if c.op == "depthwise_conv2d"]
    gen = torch.Generator().manual_seed(8)
    with kernel_config(dwconv_forward=f"rows{rows}"):
        results = [verify.compare(case, "warp", device="cpu", dtype=torch.float32) for case in cases]
        leaves = [torch.randn(s, generator=gen, dtype=torch.float64).requires_grad_()
                  for s in ((2, 6, 9, 3), (3, 1, 7, 7), (3,))]
        assert torch.autograd.gradcheck(lambda a, b, c: ops.depthwise_conv2d(a, b, c, backend="warp"), leaves,
                                        eps=1e-6, atol=1e-7)
        x = torch.randn((2, 9, 11, 4), generator=gen, dtype=torch.float64)
        x[0, 0, 0, 1], x[1, 5, 10, 2], x[1, 8, 3, 0] = float("nan"), float("inf"), -float("inf")
        w, b = torch.randn((4, 1, 7, 7), generator=gen, dtype=torch.float64), torch.randn(4, generator=gen,
                                                                                         dtype=torch.float64)
        torch.testing.assert_close(ops.depthwise_conv2d(x, w, b, backend="warp"), REF(x, w, b), equal_nan=True)
    failed = [f"{r.case}: {r.message or r.worst_rel}" for r in results if not r.passed]
    assert not failed and len(results) == len(cases) >= 6, failed
    assert set(warp_launches) >= {f"forward_rows{rows}"} and "forward" not in warp_launches, sorted(set(warp_launches))


def test_rows_forward_takes_fewer_rows_where_the_launch_would_be_small(monkeypatch):
    """The launcher's pick under ``rows`` (the default): 4 rows a thread while the launch keeps
    ``_ROWS_MIN_THREADS`` threads, else the strips kernel, for ConvNeXt-T's four stages at batch 2,
    640x320 as the module constant's comment says (and 2 rows a thread where ``ROWS`` offers
    them); ``strips``, ``rows4`` and ``rows2`` whatever the size."""
    from twins_rt import kernel_config as kc
    from twins_rt.kernel_config import kernel_config
    from twins_rt.ops.depthwise_conv2d import warp as impl

    k = impl.rt.kernels("depthwise_conv2d")
    stages = [(2, 80, 160, 96), (2, 40, 80, 192), (2, 20, 40, 384), (2, 10, 20, 768)]
    with kernel_config(dwconv_forward="rows"):
        picks = [impl._forward_kernel(k, n, h, -(-w // k.XT), c) for n, h, w, c in stages]
    assert [(kern.key, rows) for kern, rows in picks] == [("forward_rows4", 4), ("forward_rows4", 4),
                                                        ("forward_rows4", 4), ("forward", 1)]
    assert kc.current().dwconv_forward == "rows"
    monkeypatch.setattr(k, "ROWS", (4, 2))
    with kernel_config(dwconv_forward="rows"):  # stage 4: 13,824 threads of 4 rows, 23,040 of 2
        assert impl._forward_kernel(k, 2, 10, 3, 768) == (k.forward_rows2, 2)
        assert impl._forward_kernel(k, 2, 80, 20, 96) == (k.forward_rows4, 4)
    for choice, want in (("strips", (k.forward, 1)), ("rows4", (k.forward_rows4, 4)),
                         ("rows2", (k.forward_rows2, 2))):
        with kernel_config(dwconv_forward=choice):
            assert impl._forward_kernel(k, 2, 80, 20, 96) == want
            assert impl._forward_kernel(k, 1, 3, 1, 2) == want


def test_rows_forward_in_float16_as_cuda_runs_it(warp_float16_on_cpu):
    """The float16 overload of the rows kernel (accumulated in float32) against the reference in
    float64 on the same float16 inputs: one rounding to float16 apart."""
    from twins_rt.kernel_config import kernel_config

    gen = torch.Generator().manual_seed(9)
    x = torch.randn((2, 13, 19, 24), generator=gen).half()
    w, b = (torch.randn((24, 1, 7, 7), generator=gen) / 7).half(), torch.randn(24, generator=gen).half()
    with kernel_config(dwconv_forward="rows4"):
        got = ops.depthwise_conv2d(x, w, b, backend="warp")
    assert got.dtype == torch.float16
    torch.testing.assert_close(got.double(), REF(x.double(), w.double(), b.double()), atol=2e-3, rtol=1e-3)
