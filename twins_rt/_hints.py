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


#: the scalar alternatives :func:`fits_hint` reads (besides ``tuple[int, ...]``)
_SCALARS = {
    "None": lambda v: v is None,
    "int": is_int,
    "float": is_finite_real,
    "bool": lambda v: isinstance(v, bool),
    "str": lambda v: isinstance(v, str),
}


def _alternatives(hint: str) -> list[str]:
    return [a.strip() for a in hint.split("|")]


def _int_tuple(a: str) -> bool:
    return a.startswith("tuple[int")


def fits_hint(value: object, hint: str) -> bool:
    """``value`` fits one of the ``|`` alternatives of ``hint``: ``None``, ``int``, ``float``
    (finite; an int is accepted), ``bool``, ``str``, or ``tuple[int, ...]`` / ``tuple[int, int]``
    (a list or tuple of ints). Any other alternative (a class, ``Path``) is not checked here and
    accepts nothing."""
    for a in _alternatives(hint):
        if a in _SCALARS and _SCALARS[a](value):
            return True
        if _int_tuple(a) and isinstance(value, (list, tuple)) and all(is_int(x) for x in value):
            return True
    return False


def checkable(hint: str) -> bool:
    """Every alternative of ``hint`` is one :func:`fits_hint` reads; a hint with any other
    (``tuple[str, ...]``, a path) is left to the code that takes the value, which may coerce it."""
    return all(a in _SCALARS or _int_tuple(a) for a in _alternatives(hint))


def describe_hint(hint: str) -> str:
    """The annotation as an error message says it: ``int | None`` -> ``int or None``."""
    return " or ".join(_alternatives(hint))
