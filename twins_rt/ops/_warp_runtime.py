"""Warp runtime helpers: initialisation, availability, torch interop (stub: the Warp backend
owner fills this in)."""

from __future__ import annotations

import warp as wp  # noqa: F401  (ImportError here marks the backend unavailable)


def unavailable_reason() -> str | None:
    return "the Warp backend's launchers are not written yet"
