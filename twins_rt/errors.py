"""The project's error types: an expected failure caused by the input, not a bug.

Every one is a :class:`ValueError` (callers and tests that catch ``ValueError`` keep
working). The ``twins-rt`` command line turns these, and ``OSError`` problems with the
input files (an undecodable image, a missing, read-only or full folder), into one line
``twins-rt <command>: error: <message>`` with exit status 2; ``-v`` shows the traceback.
Messages name the file and the field, what was expected and what came.
"""

from __future__ import annotations


class TwinsError(ValueError):
    """An expected failure caused by the input; the message names the file or field."""


class ConfigError(TwinsError):
    """A training / evaluation setting (flag, TOML field, ``--*-opt`` key) that cannot work."""


class DataError(TwinsError):
    """A dataset file that is missing pieces, misaligned or malformed (the message names the file)."""


class CheckpointError(TwinsError):
    """A checkpoint or weights file that cannot be read, is corrupt, or does not fit the model."""


class OutputExistsError(TwinsError):
    """An output folder already holds a run that this command would overwrite."""


__all__ = ["TwinsError", "ConfigError", "DataError", "CheckpointError", "OutputExistsError"]


class TwinsTypeError(TwinsError, TypeError):
    """An argument of the wrong type (also a :class:`TypeError`), e.g. a string where a tuple is expected."""


__all__ += ["TwinsTypeError"]
