"""``twins-rt`` command line: one sub-command per module in :mod:`twins_rt.commands`.

Each command module defines ``NAME``, ``HELP``, ``add_arguments(parser)`` and
``run(args) -> int``; ``run`` turns the parsed namespace into typed keyword arguments for
a library function, so no argparse object travels past this layer.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import pkgutil
import sys
from collections.abc import Sequence

import twins_rt.commands as _commands
from twins_rt.errors import TwinsError

#: what the command line reports as one line (exit 2) instead of a traceback: the project's own
#: errors (all ValueErrors; plain ValueErrors from argument checks elsewhere too) and OSError
#: problems with the input or output files (undecodable image, read-only or full folder)
EXPECTED = (TwinsError, ValueError, OSError)


class _Parser(argparse.ArgumentParser):
    """Usage errors as one line ``twins-rt <command>: error: ...`` (exit 2), like every other error."""

    def error(self, message: str):  # noqa: D102 (argparse API)
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Every flag's help ends with its default: argparse's ``(default: X)`` is appended unless the help
    already states it (``default`` in the text) or there is none to state (``None``, a switch's ``False``)."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        if "default" in text or action.default is None or action.default is False or not action.option_strings:
            return text
        return super()._get_help_string(action)


def one_line(exc: BaseException) -> str:
    """The message of ``exc`` on one line (tracebacks and multi-line messages folded)."""
    text = " ".join(part.strip() for part in str(exc).splitlines() if part.strip())
    return text or type(exc).__name__


def _command_modules():
    for info in sorted(pkgutil.iter_modules(_commands.__path__), key=lambda i: i.name):
        if not info.name.startswith("_"):
            yield importlib.import_module(f"twins_rt.commands.{info.name}")


def build_parser() -> tuple[argparse.ArgumentParser, dict]:
    parser = _Parser(prog="twins-rt", description="TwInS runtime: kernels, model, tools")
    parser.add_argument("-v", "--verbose", action="store_true", help="log debug messages")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    handlers = {}
    for module in _command_modules():
        p = sub.add_parser(module.NAME, help=module.HELP, description=module.HELP, formatter_class=HelpFormatter)
        module.add_arguments(p)
        handlers[module.NAME] = module.run
    return parser, handlers


def main(argv: Sequence[str] | None = None) -> int:
    parser, handlers = build_parser()
    try:
        args, extra = parser.parse_known_args(argv)
    except SystemExit as exc:  # --help (0) or a usage error (2, one line already printed)
        return exc.code if isinstance(exc.code, int) else 2
    if extra:  # reported by the command's name, like its other errors
        prog = f"twins-rt {args.command}" if args.command else "twins-rt"
        print(f"{prog}: error: unrecognized arguments: {' '.join(extra)} (see {prog} --help)", file=sys.stderr)
        return 2
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO, format="%(message)s")
    if args.command is None:
        parser.print_help()
        return 2
    try:
        return int(handlers[args.command](args) or 0)
    except EXPECTED as exc:
        # bad input (a profile key, a shape, a missing or unreadable file): the message names it; -v for the traceback
        if args.verbose:
            raise
        print(f"twins-rt {args.command}: error: {one_line(exc)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:  # Ctrl-C where a command does not handle it (train does: it keeps a checkpoint)
        if args.verbose:
            raise
        print(f"twins-rt {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
