"""Names a user types, each spelled one way: the geometry kinds and the precisions.

A module that imports nothing, like ``_limits``: the CLI's parsers take their choices from
here without importing torch, and every layer (ops, data, models, deploy) may read it.

Decision (one spelling of precision): the canonical, user-facing spelling is the short one,
``fp32``, ``fp16``, ``bf16`` (and ``fp64``, which only ``twins-rt check`` runs): what
deployment profiles (``precision = "fp16"``), ``profile --precision``, ``tune`` and the
benchmark case names (``...-fp16``) already write. Torch's names (``float32``, ``float16``,
``bfloat16``, ``float64``) stay accepted as input aliases where they were accepted before
(``twins-rt check --dtypes``, now ``--precisions`` with ``--dtypes`` kept as an alias;
the training config's ``amp_dtype``), through :func:`canonical_precision`. What files store
does not change (an export's ``dtype`` metadata says ``float16`` / ``float32``), and
``twins-rt export --fp16`` stays a switch.
"""

from __future__ import annotations

#: the geometry tasks: ``stereo`` (disparity, 1 channel) and ``flow`` (optical flow, 2 channels)
GEOMETRIES: tuple[str, ...] = ("stereo", "flow")

#: the precisions a deployed model runs in (a profile's ``precision``)
PRECISIONS: tuple[str, ...] = ("fp32", "fp16", "bf16")

#: canonical precision name -> torch's dtype name (``getattr(torch, name)``)
TORCH_DTYPE_NAMES: dict[str, str] = {"fp32": "float32", "fp64": "float64", "fp16": "float16", "bf16": "bfloat16"}

#: torch's names, accepted as input aliases of the canonical ones
PRECISION_ALIASES: dict[str, str] = {torch_name: short for short, torch_name in TORCH_DTYPE_NAMES.items()}


def canonical_precision(name: str, *, what: str, allowed: tuple[str, ...] = tuple(TORCH_DTYPE_NAMES)) -> str:
    """``name`` in the canonical spelling (``float16`` -> ``fp16``); ``ValueError`` naming ``what``
    and the accepted names when it is neither an ``allowed`` name nor one's torch alias."""
    short = PRECISION_ALIASES.get(name, name)
    if short not in allowed:
        aliases = ", ".join(TORCH_DTYPE_NAMES[a] for a in allowed)
        raise ValueError(f"{what}: expected one of {', '.join(allowed)} (or torch's {aliases}), got {name!r}")
    return short

#: ``twins-rt profile --twin``: how each profile's torch-only twin runs (decision D-41)
TWIN_MODES = ("off", "compiled", "eager")
