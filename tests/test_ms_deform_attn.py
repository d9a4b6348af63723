"""ms_deform_attn (decision D-51): the Warp kernels against the grid_sample reference, forward and
every gradient, on shape tables (odd sizes, batch > 1, 1 to 4 levels, positions outside the
maps, positions exactly on pixel centres, non-finite positions), float64 gradcheck, the
argument checks, and the backends that do not implement it."""

from __future__ import annotations

import pytest
import torch

from twins_rt import ops, verify
from twins_rt.ops._registry import BackendError, every_op_on

REF = ops.REFERENCES["ms_deform_attn"]
CASES = [c for c in verify.cases("test") if c.op == "ms_deform_attn"]
GRADCHECK = [c for c in verify.cases("gradcheck") if c.op == "ms_deform_attn"]


def _warp(*args, **kwargs):
    return ops.ms_deform_attn(*args, **kwargs, backend="warp")


def _run(fn, value, locations, weights, shapes):
    leaves = [t.detach().clone().requires_grad_() for t in (value, locations, weights)]
    out = fn(*leaves, shapes=shapes)
    grads = torch.autograd.grad(out, leaves, torch.ones_like(out) + torch.arange(out.numel()).reshape(out.shape) % 3)
    return [out, *grads]


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("case", CASES, ids=[c.id for c in CASES])
def test_warp_matches_the_reference_forward_and_every_gradient(case, dtype):
    gen = torch.Generator().manual_seed(0)
    x = case.build(gen, torch.device("cpu"), dtype)
    leaves = {k: v.detach().requires_grad_() for k, v in x.items()}
    got, want = case.call(leaves, "warp"), case.reference(leaves)
    g = torch.randn(want.shape, generator=gen, dtype=dtype)
    tol = dict(atol=1e-10, rtol=1e-10) if dtype == torch.float64 else dict(atol=2e-5, rtol=2e-5)
    torch.testing.assert_close(got, want, **tol)
    names = case.differentiable
    for name, a, b in zip(names, torch.autograd.grad(got, [leaves[n] for n in names], g),
                          torch.autograd.grad(want, [leaves[n] for n in names], g)):
        torch.testing.assert_close(a, b, **tol, msg=lambda m, name=name: f"g_{name}: {m}")


@pytest.mark.parametrize("case", GRADCHECK, ids=[c.id for c in GRADCHECK])
def test_warp_gradcheck_in_float64(case):
    x = case.build(torch.Generator().manual_seed(1), torch.device("cpu"), torch.float64)
    names = list(case.differentiable)
    leaves = [x[n].detach().requires_grad_() for n in names]
    assert torch.autograd.gradcheck(lambda *t: case.call(dict(zip(names, t)), "warp"), leaves, eps=1e-6, atol=1e-7)


def test_positions_on_pixel_centres_give_the_reference_gradient():
    """Mask2Former's initial sampling points lie exactly on pixel centres plus whole pixels,
    where the bilinear weights' slope changes: the kernel computes the pixel as grid_sample does,
    so it takes the same side and the position gradient is the reference's (not 0.1 apart)."""
    shapes = ((4, 6), (2, 3))
    gen = torch.Generator().manual_seed(2)
    value = torch.randn((1, 30, 2, 3), generator=gen)
    cols = torch.arange(6, dtype=torch.float32)
    x = ((cols[None, :, None, None, None] + 0.5) / 6 + torch.tensor([-1.0, 2.0])[None, None, None, None, :] / 6)
    locations = torch.stack(torch.broadcast_tensors(x.expand(1, 6, 2, 2, 2), torch.full((1, 6, 2, 2, 2), 0.375)), -1)
    weights = torch.rand((1, 6, 2, 2, 2), generator=gen)
    for a, b in zip(_run(_warp, value, locations, weights, shapes), _run(REF, value, locations, weights, shapes)):
        torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf"), 1e30, -3e9])
def test_non_finite_and_huge_positions_follow_the_reference(bad):
    """NaN / +-Inf positions: NaN where grid_sample gives NaN (the (query, head)'s output, its
    weight's gradient, the other coordinate's gradient), finite and equal elsewhere; huge finite
    positions sample 0 (zero padding)."""
    shapes = ((4, 5), (2, 3))
    gen = torch.Generator().manual_seed(3)
    value = torch.randn((2, 26, 2, 3), generator=gen, dtype=torch.float64)
    locations = torch.rand((2, 4, 2, 2, 2, 2), generator=gen, dtype=torch.float64)
    locations[0, 1, 0, 0, 0, 0] = bad
    locations[1, 2, 1, 1, 1, 1] = bad
    weights = torch.rand((2, 4, 2, 2, 2), generator=gen, dtype=torch.float64)
    for i, (a, b) in enumerate(zip(_run(_warp, value, locations, weights, shapes),
                                   _run(REF, value, locations, weights, shapes))):
        assert torch.equal(torch.isfinite(a), torch.isfinite(b)), i
        both = torch.isfinite(a) & torch.isfinite(b)
        torch.testing.assert_close(a[both], b[both], atol=1e-12, rtol=1e-12)


def test_half_values_take_float32_positions_and_other_mixes_are_refused():
    value = torch.randn((1, 6, 1, 2))
    loc = torch.rand((1, 2, 1, 1, 2, 2))
    w = torch.rand((1, 2, 1, 1, 2))
    with pytest.raises(TypeError, match=r"^locations must have the dtype of value \(torch.float32\) or float32"):
        ops.ms_deform_attn(value, loc.double(), w, shapes=[(2, 3)])
    with pytest.raises(TypeError, match="weights must have the dtype of value"):
        ops.ms_deform_attn(value, loc, w.double(), shapes=[(2, 3)])
    out = ops.ms_deform_attn(value.bfloat16(), loc, w.bfloat16(), shapes=[(2, 3)], backend="torch")
    assert out.dtype == torch.bfloat16 and out.shape == (1, 2, 2)


@pytest.mark.parametrize("shapes,loc_shape,match", [
    ([(2, 3)], (1, 2, 1, 1, 2, 2), None),
    ([(2, 2)], (1, 2, 1, 1, 2, 2), r"^value has S = 6 positions, but shapes \[\(2, 2\)\] hold 4$"),
    ([(2, 3), (0, 1)], (1, 2, 1, 2, 2, 2), r"^shapes must hold at least one \(H, W\) with H, W >= 1"),
    ([2, 3], (1, 2, 1, 1, 2, 2), r"^shapes must be a sequence of \(H, W\) pairs"),
    ([(2, 3.0)], (1, 2, 1, 1, 2, 2), r"^shapes must be a sequence of \(H, W\) pairs of ints"),
    ([(2, 3)], (1, 2, 1, 2, 2, 2), r"^locations must be \(N, Q, M, L, P, 2\) = \(N=1, Q, M=1, L=1, P, 2\)"),
])
def test_argument_errors_name_the_argument(shapes, loc_shape, match):
    value = torch.randn((1, 6, 1, 2))
    loc = torch.rand(loc_shape)
    w = torch.rand(loc_shape[:5])
    if match is None:
        assert ops.ms_deform_attn(value, loc, w, shapes=shapes).shape == (1, 2, 2)
    else:
        with pytest.raises(ValueError, match=match):
            ops.ms_deform_attn(value, loc, w, shapes=shapes)


def test_more_levels_than_the_kernels_take_fall_back_to_torch_under_auto():
    shapes = [(1, 1)] * 5
    value = torch.randn((1, 5, 1, 2))
    loc, w = torch.rand((1, 2, 1, 5, 1, 2)), torch.rand((1, 2, 1, 5, 1))
    with pytest.raises(BackendError, match="at most 4 levels"):
        _warp(value, loc, w, shapes=shapes)
    torch.testing.assert_close(ops.ms_deform_attn(value, loc, w, shapes=shapes), REF(value, loc, w, shapes=shapes))


def test_opencl_does_not_implement_it_so_one_backend_everywhere_leaves_it_auto():
    """``set_backend("opencl")`` and ``profile --backend opencl`` mean every op OpenCL
    implements: ms_deform_attn is left to auto selection, not refused."""
    import twins_rt

    assert "ms_deform_attn" not in every_op_on("opencl") and every_op_on("torch")["ms_deform_attn"] == "torch"
    with pytest.raises(BackendError, match="does not implement ms_deform_attn"):
        ops.ms_deform_attn(torch.randn((1, 1, 1, 1)), torch.rand((1, 1, 1, 1, 1, 2)), torch.rand((1, 1, 1, 1, 1)),
                           shapes=[(1, 1)], backend="opencl")
    model = twins_rt.create_model("tiny", geometry="stereo", parsing="semantic", num_classes=3)
    model.set_backend("opencl")
    assert "ms_deform_attn" not in model.op_backends and model.op_backends["corr_volume"] == "opencl"


@pytest.mark.parametrize("backend", [None, "warp"])
def test_the_model_samples_as_before_on_torch_and_bfloat16_in_float32_on_warp(backend):
    """MSDeformAttn under bfloat16 autocast (value bfloat16, positions float32): with the torch
    backend (auto on the CPU) the op gets what the grid_sample core got before the op existed
    (bfloat16 values, float32 positions, which its reference rounds); on Warp (no bfloat16
    kernel) float32 values and weights, the result cast back to bfloat16."""
    from twins_rt.models.mask2former import MSDeformAttn

    torch.manual_seed(0)
    attn = MSDeformAttn(dim=16, levels=2, heads=2, points=2).eval()
    attn.backends = {} if backend is None else {"ms_deform_attn": backend}
    shapes = [(3, 4), (2, 2)]
    src = torch.randn(1, 16, 16)
    query = torch.randn(1, 16, 16)
    reference = torch.rand(1, 16, 2, 2)
    captured = {}
    real = ops.ms_deform_attn

    def spy(value, loc, weights, **kw):
        captured.update(value=value, loc=loc, weights=weights)
        return real(value, loc, weights, **kw)

    with pytest.MonkeyPatch.context() as mp, torch.autocast("cpu", dtype=torch.bfloat16):
        mp.setattr(ops, "ms_deform_attn", spy)
        out = attn(query, reference, src, shapes)
    assert out.dtype == torch.bfloat16 and captured["loc"].dtype == torch.float32
    if backend is None:
        assert captured["value"].dtype == captured["weights"].dtype == torch.bfloat16
    else:
        assert captured["value"].dtype == torch.float32 and captured["weights"].dtype == torch.float32


@pytest.mark.parametrize("need", [(True, False, False), (False, True, False), (False, False, True),
                                  (False, True, True)], ids=["value", "locations", "weights", "locations+weights"])
def test_the_backward_computes_and_launches_only_what_is_asked(need, warp_launches):
    """Each gradient alone matches the reference; ``backward_value`` runs only for ``value``'s
    gradient and ``backward_points`` only for the positions' or the weights'."""

    taken = warp_launches
    case = CASES[0]
    x = case.build(torch.Generator().manual_seed(4), torch.device("cpu"), torch.float64)
    names = case.differentiable
    assert len(names) == len(need) == 3, names
    want_grads, got_grads = [], []
    for fn, sink in ((case.reference, want_grads), (lambda leaves: case.call(leaves, "warp"), got_grads)):
        leaves = {n: x[n].detach().clone().requires_grad_(k) for n, k in zip(names, need)}
        out = fn(leaves)
        sink.extend(torch.autograd.grad(out, [t for t in leaves.values() if t.requires_grad], torch.ones_like(out)))
    for got, want in zip(got_grads, want_grads, strict=True):
        torch.testing.assert_close(got, want, atol=1e-10, rtol=1e-10)
    assert ("backward_value" in taken) == need[0] and ("backward_points" in taken) == (need[1] or need[2]), taken


@pytest.mark.parametrize("choice,kernel", [("channels", "forward_channels"), ("split", "forward_split"),
                                           ("split4", "forward_split4"), ("split4x2", "forward_split4x2"),
                                           ("split4x4", "forward_split4x4")])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64, torch.float16])
def test_the_other_forwards_match_the_reference_and_the_lane_forward(dtype, choice, kernel, request, warp_launches):
    """``deform_forward = "channels"`` (a thread per 8 channels, opt-in) and ``"split"`` (a pass
    per sample, then a thread per channel; the default): every case of the table (channel counts below, at
    and past 8: the last group of ``channels`` reads channel D-1 and writes nothing past D)
    against the reference, and against the default ``lanes`` kernel, which computes the same
    sums term for term; float16 as CUDA runs it (the registry keeps float16 off Warp's CPU
    backend; allowed here), against the float32 reference."""
    from twins_rt.kernel_config import kernel_config

    if dtype == torch.float16:
        request.getfixturevalue("warp_float16_on_cpu")
    launched = warp_launches
    channels = {c.build(torch.Generator().manual_seed(0), torch.device("cpu"), torch.float32)["value"].shape[3]
                for c in CASES}
    assert {d % 8 == 0 for d in channels} == {True, False} and max(channels) > 8  # partial and several groups
    for case in CASES:
        x = case.build(torch.Generator().manual_seed(0), torch.device("cpu"), dtype)
        with torch.no_grad():
            with kernel_config(deform_forward="lanes"):
                lanes = case.call(x, "warp")
            with kernel_config(deform_forward=choice):
                got = case.call(x, "warp")
            want = case.reference({k: v.float() if v.is_floating_point() else v for k, v in x.items()})
        tol = {torch.float64: 1e-12, torch.float32: 1e-6, torch.float16: 2e-3}[dtype]
        torch.testing.assert_close(got, lanes, atol=tol, rtol=tol, msg=lambda m, c=case.id: f"{c}: {m}")
        torch.testing.assert_close(got.float(), want.float(), atol=max(tol, 2e-5) * 5, rtol=max(tol, 2e-5) * 5,
                                   msg=lambda m, c=case.id: f"{c}: {m}")
    assert kernel in launched and "forward" in launched


@pytest.mark.parametrize("choice", ["channels", "split", "split4", "split4x2", "split4x4", "lanes"])
@pytest.mark.parametrize("bad", [float("nan"), float("inf"), 1e30])
@pytest.mark.parametrize("chans", [11, 8])  # 11: a partial group (split4x4 runs split4x2); 8: two vectors
def test_the_other_forwards_spread_non_finite_positions_as_the_reference(bad, choice, chans):
    from twins_rt.kernel_config import kernel_config

    shapes = ((4, 5), (2, 3))
    gen = torch.Generator().manual_seed(3)
    value = torch.randn((2, 26, 2, chans), generator=gen, dtype=torch.float64)
    value[1, 3, 0, 4] = float("nan")  # a non-finite value at a clamped corner stays out where unsampled
    locations = torch.rand((2, 4, 2, 2, 2, 2), generator=gen, dtype=torch.float64)
    locations[0, 1, 0, 0, 0, 0] = bad
    weights = torch.rand((2, 4, 2, 2, 2), generator=gen, dtype=torch.float64)
    with kernel_config(deform_forward=choice):
        got = _warp(value, locations, weights, shapes=shapes)
    want = REF(value, locations, weights, shapes=shapes)
    assert torch.equal(torch.isfinite(got), torch.isfinite(want))
    both = torch.isfinite(got)
    torch.testing.assert_close(got[both], want[both], atol=1e-12, rtol=1e-12)


@pytest.mark.parametrize("choice,chans", [("split4", 5), ("split4x2", 5), ("split4x4", 8), ("split4x4", 5)])
@pytest.mark.parametrize("levels,points", [(1, 7), (2, 3), (3, 2), (1, 2)])
def test_split4_steps_and_tail_add_the_samples_in_order(levels, points, choice, chans, warp_launches):
    """``deform_forward = "split4"``, ``"split4x2"`` and ``"split4x4"``: four samples a step, then
    the rest one by one (7, 6, 6 and 2 samples: a step and a tail, a tail alone); split4x2 two
    channels a thread over 5 channels (the last pair half past the head's end), split4x4 four
    over 8 (two vectors), and over 5 (not whole vectors: it runs split4x2); float64 against
    the ``split`` forward, whose sums they add in the same order, and against the reference."""
    from twins_rt.kernel_config import kernel_config

    launched = warp_launches
    sizes = ((5, 6), (3, 4), (2, 1))[:levels]
    gen = torch.Generator().manual_seed(levels * 10 + points)
    value = torch.randn((2, sum(h * w for h, w in sizes), 3, chans), generator=gen, dtype=torch.float64)
    locations = torch.rand((2, 4, 3, levels, points, 2), generator=gen, dtype=torch.float64) * 1.2 - 0.1
    weights = torch.rand((2, 4, 3, levels, points), generator=gen, dtype=torch.float64)
    with kernel_config(deform_forward=choice):
        got = _warp(value, locations, weights, shapes=sizes)
    with kernel_config(deform_forward="split"):
        split = _warp(value, locations, weights, shapes=sizes)
    torch.testing.assert_close(got, split, atol=1e-12, rtol=1e-12)
    ran = "split4x2" if choice == "split4x4" and chans % 4 else choice
    assert launched == ["sample_cells_t", f"forward_{ran}", "sample_cells", "forward_split"], launched
    torch.testing.assert_close(got, REF(value, locations, weights, shapes=sizes), atol=1e-10, rtol=1e-10)


def test_split4x4_reads_a_value_view_that_is_not_16_byte_aligned():
    """A ``value`` that is a slice of a larger tensor (its first element one float past an
    allocation's start) is copied to an aligned buffer for the vector reads, and gives
    ``split``'s result."""
    from twins_rt.kernel_config import kernel_config

    sizes = ((5, 6), (3, 4))
    gen = torch.Generator().manual_seed(4)
    big = torch.randn(2 * 42 * 3 * 8 + 1, generator=gen)
    value = big[1:].view(2, 42, 3, 8)
    assert value.is_contiguous() and value.data_ptr() % 16
    locations = torch.rand((2, 4, 3, 2, 2, 2), generator=gen) * 1.2 - 0.1
    weights = torch.rand((2, 4, 3, 2, 2), generator=gen)
    with kernel_config(deform_forward="split4x4"):
        got = _warp(value, locations, weights, shapes=sizes)
    with kernel_config(deform_forward="split"):
        want = _warp(value, locations, weights, shapes=sizes)
    torch.testing.assert_close(got, want, atol=1e-6, rtol=1e-6)

