"""The kernels as ``torch.library`` custom ops (``torch.ops.twins_rt.*``, ``twins_rt.ops._wiring``).

``torch.library.opcheck`` checks each op's schema, fake (meta) implementation, autograd
registration and AOT dispatch with the arguments the public functions really pass, for
every op x kernel backend, on the small gradcheck cases of ``twins_rt.verify``. Then
``torch.compile(fullgraph=True)`` traces a Warp-backed lookup + ConvGRU update without a
graph break, forward and backward, and matches eager.
"""

from __future__ import annotations

import pytest
import torch

from twins_rt import ops, verify
from twins_rt.models.geometry import ConvGRU
from twins_rt.ops import _wiring

CASES = [
    pytest.param(case, backend, id=f"{case.op}-{case.id}-{backend}")
    for case in verify.cases("gradcheck")
    for backend in verify.backends_for(case.op)
    if backend in ("warp", "opencl")  # the torch backends call torch ops, not twins_rt ones
]


def _captured_calls(case, backend, monkeypatch, dtype=torch.float64):
    """The (op, args) the public function hands to ``torch.ops.twins_rt.<op>``."""
    calls = []
    real = dict(_wiring._OPS)

    def recorder(op):
        def call(*args):
            calls.append((op, args))
            return real[op](*args)
        return call

    for op in real:
        monkeypatch.setitem(_wiring._OPS, op, recorder(op))
    monkeypatch.setattr(_wiring, "_eager_via_custom_op", lambda: True)  # eager calls skip them otherwise
    inputs = case.build(torch.Generator().manual_seed(0), torch.device("cpu"), dtype)
    for n in case.differentiable:
        inputs[n] = inputs[n].clone().requires_grad_(True)
    case.call(inputs, backend)
    monkeypatch.undo()
    assert calls, f"{case.op} with backend {backend!r} never reached torch.ops.twins_rt"
    return calls


@pytest.mark.parametrize("case,backend", CASES)
def test_opcheck(case, backend, monkeypatch):
    for op, args in _captured_calls(case, backend, monkeypatch):
        torch.library.opcheck(getattr(torch.ops.twins_rt, op).default, args)


def test_every_op_is_registered_with_a_backward():
    for op in ops.OPS:
        assert hasattr(torch.ops.twins_rt, op) and hasattr(torch.ops.twins_rt, f"{op}_backward"), op
    with pytest.raises(ValueError, match="backend must name a kernel backend"):
        _wiring.apply_kernel("torch", "corr_volume", (torch.zeros(1, 1, 1, 1),) * 2, mode="stereo")
    with pytest.raises(ValueError, match="op must be one of"):
        _wiring.apply_kernel("warp", "corr_magic", ())


class _Step(torch.nn.Module):
    """One refinement step: fused lookup (a kernel backend) -> ConvGRU -> state update."""

    def __init__(self, backend: str) -> None:
        super().__init__()
        self.backend = backend
        self.gru = ConvGRU(8, 2 * 5)
        self.head = torch.nn.Conv2d(8, 1, 3, padding=1)

    def forward(self, f1, f2, h, disp, ctx):
        coords = torch.arange(f1.shape[-1], dtype=f1.dtype).view(1, 1, 1, -1) - disp.detach()
        corr = ops.corr_lookup_fused(f1, f2, coords, 2, 2, mode="stereo", backend=self.backend)
        h = self.gru(h, ctx, corr)
        return h, disp + self.head(h)


def _inputs():
    g = torch.Generator().manual_seed(3)
    f1 = torch.randn(2, 6, 5, 24, generator=g, requires_grad=True)
    f2 = torch.randn(2, 6, 5, 24, generator=g, requires_grad=True)
    h = torch.tanh(torch.randn(2, 8, 5, 24, generator=g))
    disp = torch.rand(2, 1, 5, 24, generator=g) * 6
    ctx = (torch.randn(2, 16, 5, 24, generator=g), torch.randn(2, 8, 5, 24, generator=g))
    return f1, f2, h, disp, ctx


@pytest.mark.parametrize("backend", ["warp", "opencl"])
def test_fullgraph_compile_traces_the_kernel_op(backend):
    torch.manual_seed(0)
    step = _Step(backend)
    graphs = []

    def record(gm, example_inputs):
        graphs.append(gm)
        return gm.forward

    compiled = torch.compile(step, fullgraph=True, backend=record)
    f1, f2, h, disp, ctx = _inputs()
    h1, d1 = compiled(f1, f2, h, disp, ctx)
    assert len(graphs) == 1
    targets = [str(n.target) for n in graphs[0].graph.nodes if n.op == "call_function"]
    assert any("twins_rt.corr_lookup_fused" in t for t in targets), targets
    assert not any("pool_targets" in t or "select" in t for t in targets)  # selection stayed outside
    h2, d2 = step(f1, f2, h, disp, ctx)
    torch.testing.assert_close(h1, h2)
    torch.testing.assert_close(d1, d2)


def test_inductor_fullgraph_forward_and_backward_match_eager():
    torch.manual_seed(0)
    step = _Step("warp")
    compiled = torch.compile(step, fullgraph=True)
    a = _inputs()
    b = tuple(t.detach().clone().requires_grad_(t.requires_grad) if isinstance(t, torch.Tensor) else t for t in a)
    h1, d1 = compiled(*a)
    (h1.square().sum() + d1.sum()).backward()
    h2, d2 = step(*b)
    torch.testing.assert_close(h1, h2, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(d1, d2, rtol=1e-5, atol=1e-5)
    grads = {n: p.grad.clone() for n, p in step.named_parameters()}
    g1 = (a[0].grad, a[1].grad)
    step.zero_grad()
    (h2.square().sum() + d2.sum()).backward()
    torch.testing.assert_close(g1[0], b[0].grad, rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(g1[1], b[1].grad, rtol=1e-4, atol=1e-5)
    for n, p in step.named_parameters():
        torch.testing.assert_close(grads[n], p.grad, rtol=1e-4, atol=1e-5, msg=lambda m: f"{n}: {m}")


def test_inductor_freezing_keeps_the_kernels_and_matches_eager():
    """``compile_freezing = true`` (deployment profiles): inductor's freezing pass folds the
    parameters into the inference graph as constants (under inductor's global flag, as the
    engine sets it); the Warp custom op stays in the frozen graph (fullgraph) and the output
    equals eager's."""
    import torch._inductor.config as inductor_config

    torch.manual_seed(0)
    step = _Step("warp").eval()
    a = tuple(t.detach() if isinstance(t, torch.Tensor) else t for t in _inputs())
    with torch.inference_mode(), inductor_config.patch(freezing=True):
        ref = step(*a)
        out = torch.compile(step, fullgraph=True, dynamic=False, options={"freezing": True})(*a)
    for x, y in zip(out, ref):
        torch.testing.assert_close(x, y, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("geometry,parsing,corr_impl", [("stereo", "semantic", "fused"), ("flow", "instance", "volume")])
def test_whole_model_traces_as_one_graph(geometry, parsing, corr_impl):
    """No graph break anywhere in the forward (kernels included): what ``compile = true``
    profiles get, and what fuses the refinement loop's elementwise work."""
    import twins_rt

    from test_deploy import SMALL

    kw = {k: v for k, v in SMALL.items() if k != "backbone"}
    torch.manual_seed(0)
    model = twins_rt.create_model("atto", geometry=geometry, parsing=parsing, num_classes=4, backend="warp",
                                  corr_impl=corr_impl, **kw).eval()
    x = torch.rand(1, 3, 64, 96)
    with torch.inference_mode():
        explained = torch._dynamo.explain(model)(x, x.flip(-1), iters=2)
    reasons = [b.reason for b in explained.break_reasons]
    assert explained.graph_count == 1 and explained.graph_break_count == 0, reasons


@pytest.mark.parametrize("via_custom_op", [False, True], ids=["eager-function", "custom-op"])
def test_a_backward_that_uses_the_output_gets_the_saved_one_and_does_not_recompute_it(monkeypatch, via_custom_op):
    """``BACKWARD_USES_OUTPUT`` (Warp linear attention): the forward's output reaches ``backward``
    as ``output=``; ``attend`` runs once (forward), not again in backward; gradients match the
    reference. On both eager paths (``_EagerKernel`` and the custom op)."""
    pytest.importorskip("warp")
    monkeypatch.setattr(_wiring, "_eager_via_custom_op", lambda: via_custom_op)
    from twins_rt.ops.linear_attention import warp as la_warp
    assert la_warp.BACKWARD_USES_OUTPUT
    calls = []
    real_attend = la_warp._attend
    monkeypatch.setattr(la_warp, "_attend", lambda *a, **kw: calls.append(1) or real_attend(*a, **kw))
    seen = []
    real_backward = la_warp.backward
    monkeypatch.setattr(la_warp, "backward", lambda *a, **kw: seen.append(kw.get("output")) or real_backward(*a, **kw))
    gen = torch.Generator().manual_seed(3)
    q, k, v = (torch.randn(s, generator=gen, dtype=torch.float64) for s in ((2, 37, 5), (2, 29, 5), (2, 29, 7)))
    leaves = [t.clone().requires_grad_() for t in (q, k, v)]
    out = ops.linear_attention(*leaves, backend="warp")
    g = torch.randn(out.shape, generator=gen, dtype=torch.float64)
    grads = torch.autograd.grad(out, leaves, g)
    assert len(calls) == 1 and len(seen) == 1 and seen[0] is not None
    torch.testing.assert_close(seen[0], out.detach())
    ref_leaves = [t.clone().requires_grad_() for t in (q, k, v)]
    ref = ops.linear_attention(*ref_leaves, backend="torch")
    for got, want in zip(grads, torch.autograd.grad(ref, ref_leaves, g)):
        torch.testing.assert_close(got, want)


def test_whole_model_gradients_with_warp_kernels_match_torch():
    """The Warp kernels inside the full model (stereo + semantic, fused lookup, linear attention,
    pairwise layer): forward and every parameter gradient agree with the torch backends."""
    pytest.importorskip("warp")
    import twins_rt

    from test_deploy import SMALL

    kw = {k: v for k, v in SMALL.items() if k != "backbone"}
    x = torch.rand((1, 3, 64, 96), generator=torch.Generator().manual_seed(3))
    runs = {}
    for backend in ("warp", "torch"):
        torch.manual_seed(0)
        model = twins_rt.create_model("atto", geometry="stereo", parsing="semantic", num_classes=4, backend=backend,
                                      corr_impl="fused", **kw)
        out = model(x, x.flip(-1), iters=3)
        loss = sum(p.abs().mean() for p in out["geometry"]) + out["uncertainty"].mean() + out["pred_logits"].abs().mean()
        loss.backward()
        runs[backend] = (out["geometry"][-1].detach(), {n: p.grad for n, p in model.named_parameters()})
    torch.testing.assert_close(runs["warp"][0], runs["torch"][0], rtol=1e-5, atol=1e-5)
    got, want = runs["warp"][1], runs["torch"][1]
    assert set(got) == set(want)
    scale = max(g.abs().max().item() for g in want.values() if g is not None)
    for name, g in want.items():
        assert (got[name] is None) == (g is None), name
        if g is not None:  # relative to the largest gradient: some biases feed a normalisation (gradient ~0)
            assert (got[name] - g).abs().max().item() <= 1e-5 * scale, name


@pytest.mark.parametrize("case,backend", CASES)
def test_eager_function_path_equals_the_custom_op_path(case, backend, monkeypatch):
    """``_EagerKernel`` (eager calls) and ``torch.ops.twins_rt`` (compiled calls, or
    ``TWINS_RT_EAGER_CUSTOM_OP=1``) run the same launchers: bitwise equal outputs and
    gradients, the same ``None`` gradients, and no double backward on either."""
    def run(via_custom_op):
        monkeypatch.setattr(_wiring, "_eager_via_custom_op", lambda: via_custom_op)
        inputs = case.build(torch.Generator().manual_seed(0), torch.device("cpu"), torch.float64)
        leaves = [n for n in case.differentiable]
        for n in leaves:
            inputs[n] = inputs[n].clone().requires_grad_(True)
        out = case.call(inputs, backend)
        g = torch.randn(out.shape, generator=torch.Generator().manual_seed(1), dtype=out.dtype)
        grads = torch.autograd.grad(out, [inputs[n] for n in leaves], g, allow_unused=True, create_graph=True)
        for gr in grads:
            if gr is not None and gr.requires_grad:
                with pytest.raises(RuntimeError):
                    torch.autograd.grad(gr.sum(), [inputs[n] for n in leaves], allow_unused=True)
        return out.detach(), [None if gr is None else gr.detach() for gr in grads]

    out_f, grads_f = run(False)
    out_c, grads_c = run(True)
    assert torch.equal(out_f, out_c)
    for a, b in zip(grads_f, grads_c):
        assert (a is None) == (b is None)
        if a is not None:
            assert torch.equal(a, b)


def test_fullgraph_compile_traces_the_torch_backend_as_torch_ops():
    """The torch backend runs its module like any backend, and under ``torch.compile`` the graph
    holds that module's torch ops (no ``torch.ops.twins_rt`` call, no graph break), for an
    explicit ``backend="torch"`` and for auto on the CPU, and matches eager."""
    g = torch.Generator().manual_seed(4)
    f1, f2 = torch.randn(1, 4, 5, 8, generator=g), torch.randn(1, 4, 5, 8, generator=g)
    coords = torch.rand(1, 2, 5, 8, generator=g) * 6
    q, k, v = (torch.randn(1, 2, n, 4, generator=g) for n in (6, 7, 7))

    def fn(f1, f2, coords, q, k, v):
        fused = ops.corr_lookup_fused(f1, f2, coords, 2, 1, mode="flow", backend="torch")
        return fused.sum() + ops.linear_attention(q, k, v).sum()

    graphs = []

    def record(gm, example_inputs):
        graphs.append(gm)
        return gm.forward

    out = torch.compile(fn, fullgraph=True, backend=record)(f1, f2, coords, q, k, v)
    assert len(graphs) == 1
    targets = [str(n.target) for n in graphs[0].graph.nodes if n.op == "call_function"]
    assert not any("twins_rt" in t for t in targets), targets
    assert any("gather" in t for t in targets) and any("einsum" in t for t in targets), targets
    torch.testing.assert_close(out, fn(f1, f2, coords, q, k, v))
