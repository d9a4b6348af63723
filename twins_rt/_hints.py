"""Does a value from a config file or a ``KEY=VALUE`` flag fit a (string) type annotation?

Config tables and ``--model-opt`` / ``--data-opt`` values arrive as TOML / literal values; the
fields and constructor parameters they feed are annotated (``from __future__ import
annotations`` keeps the annotations as strings). One reader for both, so a wrong type is one
line naming the key instead of a ``TypeError`` deep inside a constructor.
"""

from __future__ import annotations

import math


def is_int(v: object) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def is_finite_real(v: object) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def fits_hint(value: object, hint: str) -> bool:
    """``value`` fits one of the ``|`` alternatives of ``hint``: ``None``, ``int``, ``float``
    (finite; an int is accepted), ``bool``, ``str``, or ``tuple[int, ...]`` / ``tuple[int, int]``
    (a list or tuple of ints). Any other alternative (a class, ``Path``) is not checked here and
    accepts nothing."""
    for a in (a.strip() for a in hint.split("|")):
        if a == "None" and value is None:
            return True
        if a == "int" and is_int(value):
            return True
        if a == "float" and is_finite_real(value):
            return True
        if a == "bool" and isinstance(value, bool):
            return True
        if a == "str" and isinstance(value, str):
            return True
        if a.startswith("tuple[int") and isinstance(value, (list, tuple)) and all(is_int(x) for x in value):
            return True
    return False


def checkable(hint: str) -> bool:
    """Every alternative of ``hint`` is one :func:`fits_hint` reads; a hint with any other
    (``tuple[str, ...]``, a path) is left to the code that takes the value, which may coerce it."""
    return all(a.strip() in ("None", "int", "float", "bool", "str") or a.strip().startswith("tuple[int")
               for a in hint.split("|"))


def describe_hint(hint: str) -> str:
    """The annotation as an error message says it: ``int | None`` -> ``int or None``."""
    return " or ".join(a.strip() for a in hint.split("|"))
