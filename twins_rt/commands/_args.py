"""Argument conventions shared by the ``twins-rt`` commands (decision D-43).

- Every size on the command line is ``WIDTHxHEIGHT`` (``640x320``), parsed here by
  :func:`parse_wxh`, whatever the flag (``infer --size``, ``profile --size`` / ``--sizes``,
  ``train --crop``). Deployment profiles keep ``size = [W, H]``; the training profile's
  ``crop = [H, W]`` (a :class:`~twins_rt.train.config.TrainConfig` field) is unchanged.
- Batch sizes are ``--batch-size`` (``--batch`` survives as a hidden alias of ``profile``).
- Errors are one line naming the flag, what it expects and what it got.

This module is command-line only (argparse stays inside :mod:`twins_rt.commands`).
"""

from __future__ import annotations

import argparse
import re
import sys

from twins_rt._limits import MAX_BATCH, MAX_ITERS, MAX_RUNS, MAX_SIDE, MIN_ITERS  # noqa: F401  (re-exported for the commands)

_WXH = re.compile(r"^\s*(-?\d+)\s*[xX]\s*(-?\d+)\s*$")


def parse_wxh(text: str, *, flag: str = "--size", multiple_of: int = 1) -> tuple[int, int]:
    """``"640x320"`` -> ``(640, 320)`` (width, height); raises ``ValueError`` with a one-line message.

    ``multiple_of``: both sides must be positive multiples of it (32 for a training crop).
    """
    m = _WXH.match(text) if isinstance(text, str) else None
    if m is None:
        raise ValueError(f"{flag}: expected WIDTHxHEIGHT such as 640x320, got {text!r}")
    w, h = int(m.group(1)), int(m.group(2))
    if w <= 0 or h <= 0 or w % multiple_of or h % multiple_of:
        what = "positive integers" if multiple_of == 1 else f"positive multiples of {multiple_of}"
        raise ValueError(f"{flag}: expected WIDTHxHEIGHT, {what}, such as 640x320, got {text!r}")
    if max(w, h) > MAX_SIDE:
        raise ValueError(f"{flag}: expected WIDTHxHEIGHT with sides of at most {MAX_SIDE} pixels, got {text!r}")
    return w, h


def wxh(flag: str = "--size", *, multiple_of: int = 1):
    """An argparse ``type=`` for ``WIDTHxHEIGHT`` (the error is argparse's one line, naming ``flag``)."""

    def _type(text: str) -> tuple[int, int]:
        try:
            return parse_wxh(text, flag=flag, multiple_of=multiple_of)
        except ValueError as exc:  # argparse prefixes "argument FLAG: ", so drop our own prefix
            raise argparse.ArgumentTypeError(str(exc).removeprefix(f"{flag}: ")) from exc

    _type.__name__ = "WIDTHxHEIGHT"
    return _type


def wxh_list(flag: str):
    """An argparse ``type=`` for comma-separated ``WIDTHxHEIGHT`` sizes: ``320x160,640x320``."""
    one = wxh(flag)

    def _type(text: str) -> tuple[tuple[int, int], ...]:
        return tuple(one(v) for v in text.split(",") if v.strip())

    _type.__name__ = "WIDTHxHEIGHT list"
    return _type


def int_list(flag: str, maximum: int | None = None):
    """An argparse ``type=`` for comma-separated positive integers: ``4,8`` (each ``<= maximum``
    when given)."""

    def _type(text: str) -> tuple[int, ...]:
        try:
            values = tuple(int(v) for v in text.split(",") if v.strip())
        except ValueError as exc:
            raise argparse.ArgumentTypeError(f"expected comma-separated integers such as 4,8, got {text!r}") from exc
        if any(v < 1 for v in values):
            raise argparse.ArgumentTypeError(f"expected positive integers such as 4,8, got {text!r}")
        if maximum is not None and any(v > maximum for v in values):
            raise argparse.ArgumentTypeError(f"expected integers of at most {maximum} such as 4,8, got {text!r}")
        return values

    _type.__name__ = "integer list"
    return _type


def real(lo: float, hi: float | None = None, *, lo_open: bool = True):
    """An argparse ``type=`` for a finite number ``> lo`` (``>= lo`` with ``lo_open=False``) and
    ``<= hi`` when given: NaN and infinities are refused (the error is argparse's one line)."""
    import math

    want = (f"a finite number {'>' if lo_open else '>='} {lo:g}" if hi is None
            else f"a finite number in {'(' if lo_open else '['}{lo:g}, {hi:g}]")

    def _type(text: str) -> float:
        try:
            value = float(text)
        except ValueError as exc:
            raise argparse.ArgumentTypeError(f"expected {want}, got {text!r}") from exc
        if not math.isfinite(value) or (value <= lo if lo_open else value < lo) or (hi is not None and value > hi):
            raise argparse.ArgumentTypeError(f"expected {want}, got {text!r}")
        return value

    _type.__name__ = "number"
    return _type


def min_int(minimum: int, maximum: int | None = None):
    """An argparse ``type=`` for an integer ``>= minimum`` (and ``<= maximum`` when given; the
    error is argparse's one line)."""
    want = f"an integer >= {minimum}" if maximum is None else f"an integer in [{minimum}, {maximum}]"

    def _type(text: str) -> int:
        try:
            value = int(text)
        except ValueError as exc:
            raise argparse.ArgumentTypeError(f"expected {want}, got {text!r}") from exc
        if value < minimum or (maximum is not None and value > maximum):
            raise argparse.ArgumentTypeError(f"expected {want}, got {value}")
        return value

    _type.__name__ = want.removeprefix("an ")
    return _type


_DEVICE = re.compile(r"^(cpu|cuda)(:\d+)?$")


def device_flag(text: str) -> str:
    """An argparse ``type=`` for ``--device``: ``cpu``, ``cuda`` or ``cuda:N`` (checked by the
    parser, so a name torch does not know, or one no command runs on such as ``meta``, is one
    line before anything is built; whether CUDA is there is the command's check)."""
    if not isinstance(text, str) or not _DEVICE.match(text.strip()):
        raise argparse.ArgumentTypeError(f"expected cpu, cuda or cuda:N, got {text!r}")
    return text.strip()


def backend_name(text: str) -> str:
    """An argparse ``type=`` for ``--backend``: a ``twins_rt.ops`` backend name, or ``auto``
    (each op chooses; kept as the string so that it overrides a backend a checkpoint or config
    saved: the commands turn it into ``None`` after merging). Names come from the op registry
    at parse time."""
    from twins_rt.ops import BACKENDS

    if text == "auto":
        return text
    if text not in BACKENDS:
        raise argparse.ArgumentTypeError(f"expected auto or one of {', '.join(sorted(BACKENDS))}, got {text!r}")
    return text


class CropAction(argparse.Action):
    """``--crop WxH`` -> ``(H, W)`` for :class:`TrainConfig` (whose ``crop`` is ``(H, W)``).

    The old form ``--crop H W`` (two integers) still works in this release, with a one-line
    deprecation warning on stderr naming the new form; it goes away in the next one.
    """

    def __init__(self, option_strings, dest, multiple_of: int = 32, **kwargs):
        self.multiple_of = multiple_of
        super().__init__(option_strings, dest, nargs="+", **kwargs)

    def __call__(self, parser, namespace, values, option_string=None):
        flag = option_string or self.option_strings[0]
        if len(values) == 2 and all(re.fullmatch(r"-?\d+", v) for v in values):
            h, w = values
            print(f"{parser.prog}: warning: {flag} H W is deprecated and goes away in the next release; "
                  f"use {flag} {w}x{h} (WIDTHxHEIGHT)", file=sys.stderr)
            text = f"{w}x{h}"
        elif len(values) == 1:
            text = values[0]
        else:
            parser.error(f"argument {flag}: expected WIDTHxHEIGHT such as 512x256, got {' '.join(values)!r}")
        try:
            w, h = parse_wxh(text, flag=flag, multiple_of=self.multiple_of)
        except ValueError as exc:
            parser.error(f"argument {exc}")
        setattr(namespace, self.dest, (h, w))


def add_batch_size(p: argparse.ArgumentParser, *, default: int | None, help: str) -> None:
    """``--batch-size N`` with ``--batch`` as a hidden alias (same destination)."""
    p.add_argument("--batch-size", type=min_int(1, MAX_BATCH), default=default, metavar="N", help=help)
    p.add_argument("--batch", dest="batch_size", type=min_int(1, MAX_BATCH), default=argparse.SUPPRESS, help=argparse.SUPPRESS)


__all__ = ["parse_wxh", "wxh", "wxh_list", "int_list", "real", "min_int", "device_flag", "backend_name", "CropAction", "add_batch_size"]
