"""The tests' one answer to "can OpenCL run here?": the CPU device, since the tests' tensors are
on the CPU (``tests/conftest.py`` skips the OpenCL tests with this reason; loops over the
backends a machine can run use it too)."""

from __future__ import annotations

import functools


@functools.lru_cache(maxsize=1)
def opencl_cpu_unusable() -> str | None:
    """Why no OpenCL CPU device can run the kernels on this machine (None when one can): the
    runtime's own probe, which builds a kernel (PyPI's PoCL 3.0 lists a device on an AMD Zen 5
    CPU and then fails every build)."""
    try:
        from twins_rt.ops import _opencl_runtime
    except ImportError as exc:
        return f"pyopencl does not import ({exc})"
    try:
        _opencl_runtime.select_device("cpu")
    except _opencl_runtime.OpenCLSelectionError as exc:
        return str(exc)
    return None
