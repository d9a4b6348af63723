"""Every op x backend x dtype against the pure-PyTorch reference (forward AND gradients).

Shape tables live in ``twins_rt.verify`` (shared with ``twins-rt check``): batch > 1, odd
H and W, W not divisible by 2**levels, coordinates outside and exactly on borders, radius 0
and 4, levels 1 and 3, K = 2, 3, 22, a heads dimension. A backend that is unavailable here
FAILS these tests (it is never skipped): CI must have every backend.
"""

from __future__ import annotations

import zlib

import pytest
import torch

from twins_rt import ops, verify

CPU_DTYPES = (torch.float32, torch.float64)

MATRIX = [
    pytest.param(case, backend, dtype, id=f"{case.op}-{case.id}-{backend}-{str(dtype)[6:]}")
    for case in verify.cases()
    for backend in verify.backends_for(case.op)
    for dtype in CPU_DTYPES
]


@pytest.mark.parametrize("case,backend,dtype", MATRIX)
def test_matches_reference(case, backend, dtype):
    # a stable seed per case (str hash() changes with every process's PYTHONHASHSEED)
    res = verify.compare(case, backend, device="cpu", dtype=dtype, seed=zlib.crc32(case.id.encode()) % 1000)
    assert res.passed, f"{res.message}: {res.errors}"
    assert set(res.errors) == {"out"} | {f"d{n}" for n in case.differentiable}


GRADCHECK = [
    pytest.param(case, backend, id=f"{case.op}-{case.id}-{backend}")
    for case in verify.cases("gradcheck")
    for backend in verify.backends_for(case.op)
]


@pytest.mark.parametrize("case,backend", GRADCHECK)
def test_gradcheck_float64(case, backend):
    gen = torch.Generator().manual_seed(1)
    inputs = case.build(gen, torch.device("cpu"), torch.float64)
    names = list(case.differentiable)

    def fn(*diff):
        x = dict(inputs)
        x.update(zip(names, diff))
        return case.call(x, backend)

    diff = tuple(inputs[n].clone().requires_grad_(True) for n in names)
    assert torch.autograd.gradcheck(fn, diff, eps=1e-6, atol=1e-6, rtol=1e-5)


def _strided(t: torch.Tensor) -> torch.Tensor:
    """Same values, non-contiguous layout (channels-last for 4-D, transposed storage otherwise)."""
    out = t.contiguous(memory_format=torch.channels_last) if t.dim() == 4 else t
    if out.is_contiguous():
        out = torch.stack([t, t], dim=-1)[..., 0]  # every other element of a wider buffer
    assert (t.numel() <= 1 or not out.is_contiguous()) and torch.equal(out, t)
    return out


NONCONTIG = [
    pytest.param(case, backend, id=f"{case.op}-{case.id}-{backend}")
    for case in verify.cases()[::3]
    for backend in verify.backends_for(case.op)
]


@pytest.mark.parametrize("case,backend", NONCONTIG)
def test_non_contiguous_inputs(case, backend):
    gen = torch.Generator().manual_seed(2)
    inputs = case.build(gen, torch.device("cpu"), torch.float64)
    ref_out, _ = verify.run_case(case, inputs, None, None, reference=True)
    grad = torch.randn(ref_out.shape, dtype=torch.float64, generator=gen)
    ref_out, ref_grads = verify.run_case(case, inputs, None, grad, reference=True)
    strided = {n: _strided(t) for n, t in inputs.items()}
    leaves = {n: t.detach().requires_grad_(n in case.differentiable) for n, t in strided.items()}
    out = case.call(leaves, backend)
    grads = torch.autograd.grad(out, [leaves[n] for n in case.differentiable], grad)
    torch.testing.assert_close(out, ref_out, rtol=1e-9, atol=1e-9)
    for n, g in zip(case.differentiable, grads):
        torch.testing.assert_close(g, ref_grads[n], rtol=1e-9, atol=1e-9, msg=f"gradient of {n}")


@pytest.mark.parametrize("backend", [n for n in ops.BACKENDS])
def test_every_backend_is_available_here(backend):
    """CI installs warp-lang, pyopencl and PoCL: a backend missing here is a broken install."""
    assert ops.BACKENDS[backend].unavailable_reason() is None


@pytest.mark.parametrize("backend", ["warp", "opencl"])
def test_no_nan_on_large_but_finite_inputs(backend):
    f1 = torch.randn(1, 8, 3, 9) * 1e3
    coords = torch.full((1, 1, 3, 9), 1e6)  # far outside: reads zeros, never NaN
    out = ops.corr_lookup_fused(f1, f1.clone(), coords, 2, 2, mode="stereo", backend=backend)
    assert torch.isfinite(out).all() and (out == 0).all()
    q = torch.randn(1, 5, 4) * 30
    la = ops.linear_attention(q, q.clone(), torch.randn(1, 5, 3), backend=backend)
    assert torch.isfinite(la).all()
