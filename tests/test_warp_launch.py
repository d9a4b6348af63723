"""Recorded Warp launches (``twins_rt.ops._warp_runtime``): the descriptors built from tensors
equal Warp's own, replays compute what fresh launches compute, and a recorded command keeps
no tensor alive."""

from __future__ import annotations

import pytest
import torch

wp = pytest.importorskip("warp")

from twins_rt import kernel_config, ops  # noqa: E402
from twins_rt.ops import _warp_runtime as rt  # noqa: E402


def _fields(c) -> tuple:
    n = c.ndim
    return c.data, c.grad, n, tuple(c.shape[:n]), tuple(c.strides[:n]), c.flags


@pytest.mark.parametrize("make", [
    lambda: torch.randn(2, 3, 5, 7),
    lambda: torch.randn(2, 3, 5, 7).half(),
    lambda: torch.randn(4, 6, dtype=torch.float64),
    lambda: torch.randn(11),
    lambda: torch.randn(2, 3, 5, 7).transpose(1, 3),          # strided view
    lambda: torch.randn(2, 8, 9)[:, 1:7:2, 3:],               # offset, stepped slice
    lambda: torch.randn(3, 1).expand(3, 5),                   # stride 0
    lambda: torch.empty(0, 4),
], ids=["f32-4d", "f16", "f64-2d", "1d", "transposed", "sliced", "expanded", "empty"])
def test_descriptor_equals_warps_own(make) -> None:
    rt.unavailable_reason()
    t = make()
    arg = rt.arr(t)
    assert _fields(arg.ctype()) == _fields(arg.warp().__ctype__())


@pytest.mark.parametrize("make", [lambda: torch.randn(3, 5, 4), lambda: torch.randn(2, 6, 4, dtype=torch.float64),
                                  lambda: torch.randn(5, 3, 4).transpose(0, 1)], ids=["f32", "f64", "strided"])
def test_vec4_descriptor_equals_warps_own(make) -> None:
    """``arr_vec4``: the last dimension becomes the vector (shape and strides without it)."""
    rt.unavailable_reason()
    arg = rt.arr_vec4(make())
    assert _fields(arg.ctype()) == _fields(arg.warp().__ctype__())
    assert arg.warp().shape == tuple(arg.tensor.shape[:-1])


def test_vec4_argument_refuses_what_a_vector_load_cannot_read() -> None:
    with pytest.raises(ValueError, match="contiguous last"):
        rt.arr_vec4(torch.randn(3, 4, 5).transpose(1, 2))
    with pytest.raises(ValueError, match=r"\(\.\.\., 4\)"):
        rt.arr_vec4(torch.randn(3, 5))


def _fresh(monkeypatch, value: str | None) -> None:
    if value is None:
        monkeypatch.delenv("TWINS_RT_WARP_RECORDED_LAUNCH", raising=False)
    else:
        monkeypatch.setenv("TWINS_RT_WARP_RECORDED_LAUNCH", value)
    kernel_config.reload()
    rt._recorded().clear()


@pytest.fixture
def restore_recording():
    yield
    kernel_config.reload()


def test_replays_match_fresh_launches_across_shapes(monkeypatch, restore_recording) -> None:
    """One signature, shapes and buffers changing between calls (the grid is re-set each time it
    differs): every replayed result equals the torch reference, and only the first call records."""
    _fresh(monkeypatch, None)
    before = dict(rt.LAUNCH_STATS)
    torch.manual_seed(0)
    shapes = [(1, 8, 5, 9), (2, 4, 3, 17), (1, 8, 5, 9), (3, 5, 2, 4)]
    for shape in shapes:
        f1, f2 = torch.randn(shape), torch.randn(shape)
        for mode in ("stereo", "flow"):
            got = ops.corr_volume(f1, f2, mode=mode, backend="warp")
            want = ops.corr_volume(f1, f2, mode=mode, backend="torch")
            torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-5)
    recorded = rt.LAUNCH_STATS["recorded"] - before["recorded"]
    replayed = rt.LAUNCH_STATS["replayed"] - before["replayed"]
    assert rt.LAUNCH_STATS["plain"] == before["plain"]
    assert 1 <= recorded <= 4, recorded  # one per (kernel, signature): stereo and flow kernels
    assert replayed >= len(shapes) * 2 - recorded


def test_recording_off_launches_plain(monkeypatch, restore_recording) -> None:
    _fresh(monkeypatch, "0")
    before = dict(rt.LAUNCH_STATS)
    f1, f2 = torch.randn(1, 4, 3, 6), torch.randn(1, 4, 3, 6)
    got = ops.corr_volume(f1, f2, mode="stereo", backend="warp")
    torch.testing.assert_close(got, ops.corr_volume(f1, f2, mode="stereo", backend="torch"))
    assert rt.LAUNCH_STATS["plain"] > before["plain"]
    assert rt.LAUNCH_STATS["recorded"] == before["recorded"]
    assert rt.LAUNCH_STATS["replayed"] == before["replayed"]


def test_bad_switch_value_is_named(monkeypatch, restore_recording) -> None:
    _fresh(monkeypatch, "yes")
    with pytest.raises(ValueError, match="TWINS_RT_WARP_RECORDED_LAUNCH must be '0' or '1', got 'yes'"):
        ops.corr_volume(torch.randn(1, 4, 3, 6), torch.randn(1, 4, 3, 6), mode="stereo", backend="warp")


def test_recorded_command_keeps_no_tensor_alive(monkeypatch, restore_recording) -> None:
    """The call that records passes ``wp.array`` views to ``wp.launch`` (each holds its tensor);
    the command is then rewritten with descriptors, so it holds no array of that call."""
    _fresh(monkeypatch, None)
    f1, f2 = torch.randn(1, 4, 3, 6), torch.randn(1, 4, 3, 6)
    ops.corr_volume(f1, f2, mode="stereo", backend="warp")
    commands = [entry[0] for entry in rt._recorded().values() if entry[0] is not None]
    assert commands, "the call recorded nothing"
    for cmd in commands:
        held = [a for a in list(cmd.fwd_args or []) + list(cmd.params) if isinstance(a, wp.array)]
        assert not held, f"recorded launch of {cmd.kernel.key} holds {len(held)} wp.array(s)"


def test_replayed_scalars_take_their_new_values(monkeypatch, restore_recording) -> None:
    """A replay writes each call's scalars (through Warp's own conversion): linear attention
    with a large ``eps`` changes from call to call exactly as the reference does."""
    _fresh(monkeypatch, None)
    g = torch.Generator().manual_seed(5)
    q, k, v = (torch.randn(1, 40, 6, generator=g, dtype=torch.float64) for _ in range(3))
    before = dict(rt.LAUNCH_STATS)
    for eps in (1e-6, 10.0, 300.0, 1e-6):
        torch.testing.assert_close(ops.linear_attention(q, k, v, eps=eps, backend="warp"),
                                   ops.REFERENCES["linear_attention"](q, k, v, eps=eps), rtol=1e-10, atol=1e-12)
    assert rt.LAUNCH_STATS["replayed"] > before["replayed"]


def test_zero_pixel_images_reduce_to_zeros() -> None:
    """A reduction over no tiles (an image of 0 pixels) is one split of 0 steps, not a
    division by zero."""
    assert rt.split_reduction(0, 8, torch.device("cpu")) == (1, 0)
    assert rt.split_reduction(0, 8, torch.device("cuda")) == (1, 0)
    assert rt.split_reduction(5, 8, torch.device("cuda")) == (5, 1)


def test_threads_record_their_own_commands(monkeypatch, restore_recording) -> None:
    """Each thread replays its own commands (autograd runs CUDA backward on its own threads),
    and CPU launches run one at a time (Warp's CPU tile kernels share static storage): four
    threads launching the same tiled kernel concurrently all get the reference's result."""
    import threading

    _fresh(monkeypatch, None)
    torch.manual_seed(1)
    inputs = [(torch.randn(1, 6, 4, 9 + i), torch.randn(1, 6, 4, 9 + i)) for i in range(4)]
    want = [ops.corr_volume(a, b, mode="stereo", backend="torch") for a, b in inputs]
    errors: list[BaseException] = []
    tables: list[int] = []

    def work(i: int) -> None:
        try:
            a, b = inputs[i]
            for _ in range(60):
                torch.testing.assert_close(ops.corr_volume(a, b, mode="stereo", backend="warp"), want[i])
            tables.append(id(rt._recorded()))
        except BaseException as exc:  # noqa: BLE001 (re-raised in the main thread)
            errors.append(exc)

    threads = [threading.Thread(target=work, args=(i,)) for i in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors, errors[0]
    assert len(set(tables)) == 4 and id(rt._recorded()) not in tables


# aten ops that launch no kernel (views, metadata, allocation without a fill)
_NO_KERNEL = {"aten::view", "aten::reshape", "aten::detach", "aten::alias", "aten::as_strided", "aten::_reshape_alias",
              "aten::expand", "aten::t", "aten::unsqueeze", "aten::squeeze", "aten::contiguous", "aten::empty_like",
              "aten::empty", "aten::empty_strided", "aten::new_empty", "aten::lift_fresh", "aten::result_type",
              "aten::to", "aten::_to_copy", "aten::split", "aten::narrow", "aten::slice", "aten::select",
              "aten::transpose", "aten::permute", "aten::resolve_conj", "aten::resolve_neg"}


def _launches(fn) -> tuple[int, dict[str, int]]:
    """(Warp launches, {aten op: count} of the ops that launch kernels) of one call of ``fn``."""
    n = [0]
    real = rt._launch

    def spy(*a, **kw):
        n[0] += 1
        return real(*a, **kw)

    rt._launch = spy
    try:
        with torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU]) as prof:
            fn()
    finally:
        rt._launch = real
    return n[0], {e.key: e.count for e in prof.key_averages() if e.key.startswith("aten::") and e.key not in _NO_KERNEL}


@pytest.mark.parametrize("fwd,forward_launches", [("rows", (1, 1)), ("gather", (2, 1)), ("taps", (2, 1))])
def test_fused_stereo_lookup_launches(fwd, forward_launches):
    """The launch structure of the Warp stereo fused lookup (the kernel targets' "one pass where the
    reference makes several"): forward = stereo_lookup_rows alone (the default: pooling, dots
    and interpolation in one pass), or, with stereo_forward = "gather", stereo_pool_levels
    (levels 2 .. packed; not launched for fewer than 3 levels) + stereo_lookup_levels;
    backward, with stereo_backward = "strips" = interp_bwd + stereo_grad_strips (which zeroes its
    own rows of g_f2); and no torch kernel in between (no pooling of f2 in torch, no D buffer
    pass, no zero fill, no scale, no cast)."""
    from twins_rt.kernel_config import kernel_config

    gen = torch.Generator().manual_seed(0)
    f1, f2 = (torch.randn((1, 16, 6, 24), generator=gen).requires_grad_() for _ in range(2))
    x = torch.rand((1, 1, 6, 24), generator=gen) * 24
    g = torch.randn((1, 27, 6, 24), generator=gen)

    def fwd_only(levels=3):
        with torch.no_grad():
            ops.corr_lookup_fused(f1, f2, x, levels, 4, mode="stereo", backend="warp")

    def fwd_bwd():
        out = ops.corr_lookup_fused(f1, f2, x, 3, 4, mode="stereo", backend="warp")
        torch.autograd.grad(out, [f1, f2], g)

    with kernel_config(stereo_forward=fwd, stereo_backward="strips"):
        fwd_bwd()  # kernel modules loaded, launches recorded
        fwd_only(2)
        assert _launches(fwd_only) == (forward_launches[0], {})
        assert _launches(lambda: fwd_only(2)) == (forward_launches[1], {})
        warp_n, torch_ops = _launches(fwd_bwd)
    assert warp_n == forward_launches[0] + 2 and not torch_ops, torch_ops


@pytest.mark.parametrize("fwd", ["rows", "gather", "taps"])
def test_fused_stereo_forward_allocates_its_output_and_at_most_the_packed_levels(fwd):
    """No ``D`` buffer: the stereo forward allocates its output and, with ``gather``, the packed
    levels 2 .. (accumulator dtype, ``W/4 + W/8`` positions a row: under half of ``f2``; torch's
    CPU memory profiler; the two-pass kernels also allocated ``(B, L*(2r+2), H, W)``)."""
    from torch.profiler import ProfilerActivity, profile

    from twins_rt.kernel_config import kernel_config

    gen = torch.Generator().manual_seed(0)
    f1, f2 = (torch.randn((2, 8, 5, 21), generator=gen) for _ in range(2))
    x = torch.rand((2, 1, 5, 21), generator=gen) * 21
    with torch.no_grad(), kernel_config(stereo_forward=fwd):
        ops.corr_lookup_fused(f1, f2, x, 4, 4, mode="stereo", backend="warp")  # kernels loaded
        with profile(activities=[ProfilerActivity.CPU], profile_memory=True) as prof:
            out = ops.corr_lookup_fused(f1, f2, x, 4, 4, mode="stereo", backend="warp")
    allocated = {e.key: (e.count, e.self_cpu_memory_usage) for e in prof.key_averages() if e.self_cpu_memory_usage > 0}
    packed = 2 * 8 * 5 * (21 // 4 + 21 // 8) * 4
    expect = (1, out.numel() * out.element_size()) if fwd == "rows" else (2, out.numel() * out.element_size() + packed)
    assert allocated == {"aten::empty": expect}, allocated
    assert packed < f2.numel() * f2.element_size() / 2


def test_tile_block_dim_comes_from_the_environment():
    """``TWINS_RT_TILE_BLOCK_DIM`` (fixed at the first module load) sets the tile modules' CUDA block size; any
    value but 128 / 256 makes the Warp backend unavailable, with a reason naming the variable."""
    import os
    import subprocess
    import sys

    code = ("from twins_rt.ops import _warp_runtime as rt; "
            "print(rt.tile_block_dim(), rt.module_block_dim('corr_volume'), rt.module_block_dim('corr_lookup'))")
    env = {k: v for k, v in os.environ.items() if k != "TWINS_RT_TILE_BLOCK_DIM"}
    default = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert default.stdout.split() == ["128", "128", "256"], default.stderr[-2000:]
    wide = subprocess.run([sys.executable, "-c", code], env={**env, "TWINS_RT_TILE_BLOCK_DIM": "256"},
                          capture_output=True, text=True, timeout=120)
    assert wide.stdout.split() == ["256", "256", "256"], wide.stderr[-2000:]
    # a bad value marks Warp unavailable with the reason (as a bad TWINS_RT_WARP_MATHDX does)
    probe = ("from twins_rt.ops import _warp_runtime as rt; from twins_rt import ops; "
             "print(rt.unavailable_reason()); print(ops.BACKENDS['warp'].unavailable_reason())")
    bad = subprocess.run([sys.executable, "-c", probe], env={**env, "TWINS_RT_TILE_BLOCK_DIM": "200"},
                         capture_output=True, text=True, timeout=120)
    want = "TWINS_RT_TILE_BLOCK_DIM must be '128' or '256', got '200'"
    assert bad.returncode == 0 and bad.stdout.count(want) == 2, (bad.stdout, bad.stderr[-2000:])


def test_a_tensor_past_warps_32_bit_offsets_is_refused_by_name():
    """Warp forms ``i * stride`` in 32-bit ints: a dimension spanning >= 2 GiB would wrap
    and read or write elsewhere. ``arr`` refuses it (meta tensors: the shapes without the
    memory); a size-1 dimension's stride is never used and does not count."""
    big = torch.empty((2, 2**29), device="meta")  # dim 0 spans 2**29 * 4 bytes = 2 GiB
    assert "dimension 0" in rt.int32_offset_problem(big)
    with pytest.raises(ValueError, match=r"dimension 0 of a \(2, 536870912\) float32 tensor.*backend='torch'"):
        rt.arr(big)
    assert rt.int32_offset_problem(torch.empty((1, 2**29), device="meta")) is None
    assert rt.int32_offset_problem(torch.empty((2, 2**29 - 1), device="meta")) is None
    assert "dimension 1" in rt.int32_offset_problem(torch.empty((3, 2**27), dtype=torch.float64,
                                                                device="meta").t())


def test_warp_stream_views_are_per_device_and_made_once(monkeypatch):
    """Every CUDA device's default stream has the handle 0: the cache of Warp stream views
    is keyed by (device, handle), so cuda:1's launches never go to cuda:0's stream (traced
    with fake torch streams; a Warp stream belongs to one device)."""
    from types import SimpleNamespace

    made = []
    monkeypatch.setattr(rt.wp, "stream_from_torch", lambda ts: made.append(ts) or ("warp", ts.device.index, ts.cuda_stream))
    monkeypatch.setattr(rt, "_STREAMS", {})
    s0, s1 = (SimpleNamespace(device=torch.device("cuda", i), cuda_stream=0) for i in (0, 1))
    assert rt.warp_stream(s0) == ("warp", 0, 0) and rt.warp_stream(s1) == ("warp", 1, 0)
    assert rt.warp_stream(s0) == ("warp", 0, 0) and len(made) == 2  # cached: no second view of one stream


def test_a_bundle_lookup_is_marked_done_only_after_its_load(monkeypatch):
    """A second thread reaching a module while its bundle loads must not skip the lookup and
    launch (Warp would JIT-compile the module meanwhile): the module is marked done after the
    load, and a failed load is not retried at every launch (fakes: no GPU needed)."""
    from types import SimpleNamespace

    from twins_rt.ops import _aot

    seen = []

    def load(module, device):
        seen.append((module.name, device.ordinal) in rt._BUNDLE_CHECKED)
        if module.name == "bad":
            raise RuntimeError("no bundle")

    monkeypatch.setattr(_aot, "load_from_bundle", load)
    monkeypatch.setattr(rt, "_BUNDLE_CHECKED", set())
    kernel, dev = SimpleNamespace(module=SimpleNamespace(name="m")), SimpleNamespace(ordinal=1)
    rt._bundle_load(kernel, dev)
    rt._bundle_load(kernel, dev)
    assert seen == [False] and ("m", 1) in rt._BUNDLE_CHECKED  # not yet marked while loading; loaded once
    bad = SimpleNamespace(module=SimpleNamespace(name="bad"))
    with pytest.raises(RuntimeError, match="no bundle"):
        rt._bundle_load(bad, dev)
    rt._bundle_load(bad, dev)  # not retried
    assert seen == [False, False]


def test_fused_corr_block_copies_strided_features_once_not_per_lookup():
    """The model's features reach the correlation block as strided views (channel slices here).
    The op makes its inputs contiguous at every call, so ``prepare`` does it once: lookups
    then launch the kernel and copy nothing (the H200 breakdown of the compiled Tiny forward
    showed two copies per iteration before)."""
    from torch.profiler import ProfilerActivity, profile

    from twins_rt.models.corr import CorrBlock

    gen = torch.Generator().manual_seed(0)
    feats = torch.randn((1, 24, 6, 20), generator=gen)
    f1, f2 = feats[:, :12], feats[:, 12:]
    f1, f2 = f1.transpose(2, 3).contiguous().transpose(2, 3), f2  # one NCHW view with W-stride 6, one slice
    assert not f1.is_contiguous()
    block = CorrBlock(mode="stereo", num_levels=2, radius=2, impl="fused")
    block.backends = {"corr_lookup_fused": "warp"}
    block.prepare(f1, f2)
    coords = torch.rand((1, 1, 6, 20), generator=gen) * 20
    want = block.lookup(coords)  # kernels loaded
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        for _ in range(3):
            got = block.lookup(coords)
    copies = {e.key: e.count for e in prof.key_averages() if e.key in ("aten::clone", "aten::copy_", "aten::contiguous")}
    assert not copies, copies
    torch.testing.assert_close(got, want)
