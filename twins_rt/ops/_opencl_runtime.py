"""OpenCL runtime helpers: platform / device selection, programs, buffers (stub: the
OpenCL backend owner fills this in)."""

from __future__ import annotations

import pyopencl as cl  # noqa: F401  (ImportError here marks the backend unavailable)


def unavailable_reason() -> str | None:
    return "the OpenCL backend's launchers are not written yet"
