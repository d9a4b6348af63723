"""OpenCL runtime: platform / device selection, caches, the host-staging and chunked paths.

The correctness matrix of the op kernels is ``tests/test_ops.py``; this file covers what
only the OpenCL backend has: environment overrides, clear errors for bad values, the copy
path CUDA tensors take (exercised on the CPU through the ``opencl_stage_cpu_tensors`` switch), profiling
events and the multi-chunk reductions that small test shapes would not reach.
"""

from __future__ import annotations

import importlib
import warnings

import pytest
import torch

from twins_rt import ops
from twins_rt.ops import _opencl_runtime as rt
from twins_rt.ops import _registry


@pytest.fixture(autouse=True)
def _fresh_probes(monkeypatch):
    """The registry caches backend probes per process: a probe taken under a bad
    environment override in one test must not leak into the next."""
    monkeypatch.setattr(_registry, "_PROBES", {})


def _module(op: str):
    return importlib.import_module(f"twins_rt.ops.{op}.opencl")


def test_default_cpu_device_is_pocl():
    dev = rt.select_device("cpu")
    assert dev.platform.name.strip() == rt.POCL_PLATFORM
    assert dev.type & 2  # CL_DEVICE_TYPE_CPU
    assert rt.unavailable_reason() is None
    assert "cpu tensors -> 'Portable Computing Language'" in rt.describe()


def test_platform_substring_is_case_insensitive(monkeypatch):
    monkeypatch.setenv(rt.PLATFORM_ENV, "portable computing")
    assert rt.select_device("cpu").platform.name.strip() == rt.POCL_PLATFORM
    monkeypatch.setenv(rt.DEVICE_ENV, "0")
    assert rt.select_device("cpu").platform.name.strip() == rt.POCL_PLATFORM


def test_unknown_platform_raises_and_names_the_variable(monkeypatch):
    monkeypatch.setenv(rt.PLATFORM_ENV, "no-such-platform")
    with pytest.raises(rt.OpenCLSelectionError, match=f"{rt.PLATFORM_ENV}='no-such-platform' matches no"):
        rt.select_device("cpu")
    f = torch.randn(1, 2, 3, 4)
    with pytest.raises(ops.BackendError, match="no-such-platform"):
        ops.corr_volume(f, f, mode="stereo", backend="opencl")


@pytest.mark.parametrize("value,match", [("abc", "non-negative integer"), ("-1", "non-negative integer"),
                                         ("99", "out of range")])
def test_bad_device_index_raises(monkeypatch, value, match):
    monkeypatch.setenv(rt.DEVICE_ENV, value)
    with pytest.raises(rt.OpenCLSelectionError, match=match):
        rt.select_device("cpu")


def test_unknown_tensor_device_raises():
    with pytest.raises(rt.OpenCLSelectionError, match="'cpu' or 'cuda'"):
        rt.select_device("mps")


def test_programs_and_kernels_are_built_once():
    dev = rt.select_device("cpu")
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # RepeatedKernelRetrieval would be an error
        first = rt.kernels("corr_volume", dev, torch.float32)
        f = torch.randn(1, 3, 2, 5)
        for _ in range(3):
            ops.corr_volume(f, f, mode="flow", backend="opencl")
    assert rt.kernels("corr_volume", dev, torch.float32) is first


def test_profiling_reports_kernels_and_no_transfers_for_zero_copy():
    f = torch.randn(1, 4, 3, 5)
    with rt.profiling() as log:
        ops.corr_volume(f, f, mode="stereo", backend="opencl")
    assert [name for name, _ in log.kernels] == ["gemm_strided"]
    assert log.kernel_seconds() > 0 and log.transfers == []
    timing = rt.time_launches(lambda: ops.corr_volume(f, f, mode="stereo", backend="opencl"), repeat=2, warmup=1)
    assert timing["kernel_s"] > 0 and timing["transfer_s"] == 0


@pytest.mark.parametrize("levels", [1, 4])
def test_fused_stereo_lookup_pools_in_its_kernels(levels):
    """Stereo pools f2 inside the OpenCL kernels: 2 launches forward and 3 backward whatever
    the number of levels, no torch pooling of f2 (its autograd would add AvgPool backward
    nodes), and the gradient still reaches f2."""
    gen = torch.Generator().manual_seed(0)
    f1, f2 = (torch.randn((2, 3, 4, 19), generator=gen).requires_grad_() for _ in range(2))
    x = torch.rand((2, 1, 4, 19), generator=gen) * 23 - 2
    with rt.profiling() as log:
        out = ops.corr_lookup_fused(f1, f2, x, levels, 2, mode="stereo", backend="opencl")
    assert [name for name, _ in log.kernels] == ["fused_stereo_dots_pooled", "fused_stereo_interp_pooled"]
    nodes, stack = set(), [out.grad_fn]
    while stack:
        node = stack.pop()
        if node is not None and node not in nodes:
            nodes.add(node)
            stack.extend(n for n, _ in node.next_functions)
    assert not any("Pool" in type(n).__name__ for n in nodes), sorted(type(n).__name__ for n in nodes)
    with rt.profiling() as log:
        g1, g2 = torch.autograd.grad(out, [f1, f2], torch.ones_like(out))
    assert [name for name, _ in log.kernels] == ["fused_stereo_adjoint_pooled", "fused_stereo_grad_f1_pooled",
                                                 "fused_stereo_grad_f2_pooled"]
    r1, r2 = torch.autograd.grad(ops.REFERENCES["corr_lookup_fused"](f1, f2, x, levels, 2, mode="stereo"),
                                 [f1, f2], torch.ones_like(out))
    torch.testing.assert_close((g1, g2), (r1, r2), rtol=1e-4, atol=1e-5)


def _check_all_ops(gen: torch.Generator) -> None:
    """Forward + every gradient of each op vs the reference on tiny float32 inputs."""
    def close(got, want):
        torch.testing.assert_close(got, want, rtol=1e-4, atol=1e-5)

    def both(fn_k, fn_r, inputs):
        leaves_k = [t.clone().requires_grad_(True) for t in inputs]
        leaves_r = [t.clone().requires_grad_(True) for t in inputs]
        out_k, out_r = fn_k(*leaves_k), fn_r(*leaves_r)
        close(out_k, out_r)
        g = torch.randn(out_r.shape, generator=gen)
        for a, b in zip(torch.autograd.grad(out_k, leaves_k, g), torch.autograd.grad(out_r, leaves_r, g)):
            close(a, b)

    def rnd(*shape):
        return torch.randn(shape, generator=gen)

    for mode, nc in (("stereo", 1), ("flow", 2)):
        f1, f2 = rnd(2, 3, 5, 7), rnd(2, 3, 5, 7)
        coords = torch.rand((2, nc, 5, 7), generator=gen) * 10 - 2
        both(lambda a, b: ops.corr_volume(a, b, mode=mode, backend="opencl"),
             lambda a, b: ops.REFERENCES["corr_volume"](a, b, mode=mode), (f1, f2))
        vol = ops.REFERENCES["corr_volume"](f1, f2, mode=mode)
        pyr = ops.corr_pyramid(vol, 2, mode=mode)
        both(lambda *p: ops.corr_lookup(list(p), coords, 2, mode=mode, backend="opencl"),
             lambda *p: ops.REFERENCES["corr_lookup"](list(p), coords, 2, mode=mode), tuple(pyr))
        both(lambda a, b: ops.corr_lookup_fused(a, b, coords, 2, 1, mode=mode, backend="opencl"),
             lambda a, b: ops.REFERENCES["corr_lookup_fused"](a, b, coords, 2, 1, mode=mode), (f1, f2))
    q, k, v = rnd(2, 5, 3), rnd(2, 6, 3), rnd(2, 6, 4)
    both(lambda *x: ops.linear_attention(*x, backend="opencl"), ops.REFERENCES["linear_attention"], (q, k, v))
    preds = rnd(4, 2, 2, 3, 5)
    both(lambda p: ops.pairwise_sqdiff(p, backend="opencl"), ops.REFERENCES["pairwise_sqdiff"], (preds,))
    w, b = rnd(3, 12), rnd(3)
    both(lambda *x: ops.pairwise_sqdiff_linear(*x, backend="opencl"), ops.REFERENCES["pairwise_sqdiff_linear"],
         (preds, w, b))


def test_host_staging_path_matches_reference(monkeypatch):
    """The copy-in / copy-out path (what CUDA tensors take) gives the zero-copy results."""
    from twins_rt.kernel_config import kernel_config

    f = torch.randn(1, 4, 3, 5)
    with kernel_config(opencl_stage_cpu_tensors=True):
        with rt.profiling() as log:
            ops.corr_volume(f, f, mode="stereo", backend="opencl")
        assert {d for d, _, _ in log.transfers} == {"host_to_device", "device_to_host"}
        _check_all_ops(torch.Generator().manual_seed(0))


def test_multi_chunk_reductions_match_reference(monkeypatch):
    """Force the chunked partial-sum paths (sum_chunks) that larger inputs take."""
    monkeypatch.setattr(_module("corr_lookup_fused"), "_FORCE_FLOW_CHUNKS", 3)
    monkeypatch.setattr(_module("linear_attention"), "_ROWS_PER_CHUNK", 2)
    monkeypatch.setattr(_module("pairwise_sqdiff_linear"), "_PIXELS_PER_CHUNK", 7)
    _check_all_ops(torch.Generator().manual_seed(1))


def test_pairwise_linear_rejects_too_many_values_per_pixel():
    k = 65  # K*D = 130 > MAX_KD
    preds = torch.randn(k, 1, 2, 1, 1)
    weight = torch.randn(1, k * (k - 1))
    with pytest.raises(ops.BackendError, match="K\\*D = 130 exceeds 128"):
        ops.pairwise_sqdiff_linear(preds, weight, backend="opencl")


def test_far_coordinates_read_zero_in_every_lookup():
    f = torch.randn(1, 3, 2, 5)
    for mode, nc in (("stereo", 1), ("flow", 2)):
        coords = torch.full((1, nc, 2, 5), -1e30)
        out = ops.corr_lookup_fused(f, f, coords, 2, 1, mode=mode, backend="opencl")
        assert (out == 0).all()
        pyr = ops.corr_pyramid(ops.corr_volume(f, f, mode=mode), 2, mode=mode)
        assert (ops.corr_lookup(pyr, coords.neg(), 1, mode=mode, backend="opencl") == 0).all()


@pytest.mark.opencl
def test_the_compile_probe_builds_on_the_selected_device():
    """The device selection returns has passed the probe build (``None``: no problem)."""
    dev = rt.select_device("cpu")
    assert rt._COMPILE_PROBES[dev.int_ptr] is None
