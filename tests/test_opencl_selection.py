"""OpenCL device selection's compile probe, on fake devices: runs on a machine whose OpenCL
cannot compile (``tests/test_opencl_runtime.py`` needs a usable device and is skipped there)."""

from __future__ import annotations

import pytest

from twins_rt.ops import _opencl_runtime as rt


class _FakeDevice:
    """What selection reads of a device that cannot compile (``int_ptr`` keys the probe)."""

    def __init__(self, ptr: int) -> None:
        self.int_ptr = ptr


def test_a_device_that_cannot_compile_is_passed_over_for_the_next(monkeypatch):
    """Two PoCL installs list two platforms of one name: the first whose compiler builds the
    probe kernel is used, and one build per device is tried however often selection runs.
    With none, the reason names each compiler error (PyPI's PoCL 3.0 on an AMD Zen 5 CPU)."""
    broken, working = _FakeDevice(1), _FakeDevice(2)
    builds = []

    def problem(dev):
        builds.append(dev.int_ptr)
        return "OpenCL device 'pthread' cannot compile a kernel (error: unknown target CPU 'generic')" \
            if dev is broken else None

    monkeypatch.setattr(rt, "_compile_problem", problem)
    monkeypatch.setattr(rt, "_COMPILE_PROBES", {})
    monkeypatch.setattr(rt, "_candidates", lambda *a: [broken, working])
    rt._select_cached.cache_clear()
    try:
        assert rt._select_cached("cpu", "", None) is working
        rt._select_cached.cache_clear()
        assert rt._select_cached("cpu", "", None) is working
        assert builds == [1, 2]  # each device built once
        monkeypatch.setattr(rt, "_candidates", lambda *a: [broken])
        rt._select_cached.cache_clear()
        with pytest.raises(rt.OpenCLSelectionError, match="unknown target CPU 'generic'"):
            rt._select_cached("cpu", "", None)
    finally:
        rt._select_cached.cache_clear()

