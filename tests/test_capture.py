"""The one CUDA-graph capture sequence (``twins_rt.deploy.capture``), traced on the CPU.

No CUDA here: ``torch.cuda``'s stream / graph / sync-debug entry points are replaced by
recorders, so these tests check the sequence the engine and the benchmarks rely on (warm-up
on the side stream, the checked pass under sync-debug "error", streams joined before
capture, Warp's scope around the capture, errors naming the call), not CUDA itself; the
capture on a GPU is checked by ``benchmarks/capture_probe.py``.
"""

from __future__ import annotations

import contextlib

import pytest
import torch

from twins_rt.deploy import capture as cap_mod


class _Recorder:
    def __init__(self):
        self.events: list[str] = []
        self.sync_mode = 0
        self.current = "caller"


@pytest.fixture()
def fake_cuda(monkeypatch):
    rec = _Recorder()

    class Stream:
        def __init__(self, device=None, name="side"):
            self.name = name

        def wait_stream(self, other):
            rec.events.append(f"{self.name} waits {other.name}")

    caller = Stream(name="caller")

    @contextlib.contextmanager
    def stream(s):
        before, rec.current = rec.current, s.name
        try:
            yield
        finally:
            rec.current = before

    class CUDAGraph:
        def replay(self):
            rec.events.append("replay")

    @contextlib.contextmanager
    def graph(g, stream=None, capture_error_mode=None):
        rec.events.append(f"capture begin on {stream.name} mode={capture_error_mode}")
        before, rec.current = rec.current, f"capture:{stream.name}"
        try:
            yield
        finally:
            rec.current = before
            rec.events.append("capture end")

    def set_sync_debug_mode(mode):
        rec.sync_mode = mode

    def warp_capture(s):  # the call prepares Warp (must come before the capture), entering scopes it
        rec.events.append(f"warp prepared for {s.name} on {rec.current}")

        @contextlib.contextmanager
        def scope():
            rec.events.append(f"warp scope on {s.name}")
            yield

        return scope()

    monkeypatch.setattr(torch.cuda, "Stream", Stream)
    monkeypatch.setattr(torch.cuda, "current_stream", lambda device=None: caller)
    monkeypatch.setattr(torch.cuda, "stream", stream)
    monkeypatch.setattr(torch.cuda, "CUDAGraph", CUDAGraph)
    monkeypatch.setattr(torch.cuda, "graph", graph)
    monkeypatch.setattr(torch.cuda, "get_sync_debug_mode", lambda: rec.sync_mode)
    monkeypatch.setattr(torch.cuda, "set_sync_debug_mode", set_sync_debug_mode)
    monkeypatch.setattr(cap_mod, "warp_capture", warp_capture)
    return rec


def test_warmup_then_checked_pass_then_capture_in_order(fake_cuda):
    rec = fake_cuda

    def fn():
        rec.events.append(f"call on {rec.current} sync={rec.sync_mode}")
        return "out"

    got = cap_mod.capture_graph(fn, device="cpu", warmup=2, sync_check=True, what="probe")
    assert got.output == "out"
    assert rec.events == [
        "side waits caller",
        "call on side sync=0", "call on side sync=0",
        "call on side sync=error",
        "caller waits side",
        "warp prepared for side on caller",  # Warp's init and stream view: never inside the capture
        "capture begin on side mode=thread_local", "warp scope on side",
        "call on capture:side sync=0",
        "capture end",
    ]
    assert rec.sync_mode == 0  # restored
    rec.events.clear()
    assert got.replay() == "out" and rec.events == ["replay"]


def test_sync_check_names_the_call_and_restores_the_mode(fake_cuda):
    rec = fake_cuda

    def fn():
        if rec.sync_mode == "error":
            raise RuntimeError("called a synchronizing CUDA operation")

    with pytest.raises(RuntimeError, match=r"^profile 'x': the call synchronises with the host, so it cannot be "
                                           r"captured as a CUDA graph \(set cuda_graph = false\): called a"):
        cap_mod.capture_graph(fn, device="cpu", sync_check=True, what="profile 'x'", remedy="set cuda_graph = false")
    assert rec.sync_mode == 0
    assert not any(e.startswith("capture begin") for e in rec.events)


def test_other_errors_pass_through_and_capture_errors_are_named(fake_cuda):
    rec = fake_cuda

    def bad():
        raise RuntimeError("shape mismatch")

    with pytest.raises(RuntimeError, match="^shape mismatch$"):
        cap_mod.capture_graph(bad, device="cpu", sync_check=True)
    assert rec.sync_mode == 0

    def fails_in_capture():
        if rec.current.startswith("capture:"):
            raise RuntimeError("operation not permitted when stream is capturing")

    with pytest.raises(RuntimeError, match=r"^10 forwards: CUDA-graph capture failed \(RuntimeError: operation not"):
        cap_mod.capture_graph(fails_in_capture, device="cpu", what="10 forwards")


def test_existing_stream_is_reused_and_warmup_validated(fake_cuda):
    rec = fake_cuda
    mine = torch.cuda.Stream(name="mine")
    got = cap_mod.capture_graph(lambda: rec.events.append(f"call on {rec.current}"), device="cpu",
                                warmup=1, stream=mine)
    assert got.stream is mine
    assert rec.events[:3] == ["mine waits caller", "call on mine", "caller waits mine"]
    for bad in (0, -1, 1.5, True):
        with pytest.raises(ValueError, match=r"warmup must be an int >= 1 \(the first call may not run inside"):
            cap_mod.capture_graph(lambda: None, device="cpu", warmup=bad)


def test_engine_captures_its_forward_with_the_checked_pass(monkeypatch):
    """The engine's wiring: its own capture stream (kept across shapes), one plain warm-up
    pass plus the sync-debug checked pass, its profile named with the remedy, and the
    captured function is its forward on the static input copies."""
    from tests.test_deploy import _engine, _profile
    from twins_rt.deploy import engine as engine_mod

    calls = []

    def fake_capture(fn, **kw):
        calls.append(kw)
        out = fn()
        return cap_mod.CapturedGraph(graph="graph", output=out, stream=kw["stream"])

    monkeypatch.setattr(engine_mod, "capture_graph", fake_capture)
    monkeypatch.setattr(torch.cuda, "Stream", lambda device=None: ("stream", str(device)))
    eng = _engine(_profile(backends={"corr_volume": "torch", "corr_lookup": "torch"}, fused_lookup=False))
    t, s = eng.example_inputs()
    graph, (st, ss), out = eng._capture(t, s)
    eng._capture(t * 0.5, s)
    assert calls[0] == dict(device=eng.device, warmup=1, sync_check=True, stream=("stream", "cpu"),
                            what="profile 't'", remedy="set cuda_graph = false")
    assert calls[1]["stream"] is calls[0]["stream"]
    assert graph == "graph" and st is not t and torch.equal(st, t) and torch.equal(ss, s)
    torch.testing.assert_close(out["geometry"][-1], eng.eager(t, s)["geometry"][-1])
