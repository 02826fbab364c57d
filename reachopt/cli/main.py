"""The ``reachopt`` command line. Each subcommand lives in its own module of [reachopt.cli][].

One voice for every subcommand: names are printed in one spelling and accepted in either
([reachopt.names][]); a user error (an unknown name, a missing or corrupt file, a bad option value) prints one
line ``reachopt: error: ...`` naming the problem and exits with status 2, never a traceback. Only the command
line picks a matplotlib backend (``Agg``, for files), and only when the user has not chosen one.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
from collections.abc import Sequence
from typing import NoReturn

from .._version import __version__
from ..errors import ReachoptError

__all__ = ["COMMANDS", "build_parser", "main"]

COMMANDS: dict[str, str] = {
    "demo": "reachopt.cli.demo",
    "reach": "reachopt.cli.reach",
    "train": "reachopt.cli.train",
    "list": "reachopt.cli.list",
    "certify": "reachopt.cli.certify",
    "plot": "reachopt.cli.plot",
    "check": "reachopt.cli.check",
    "compare": "reachopt.cli.compare",
    "replay": "reachopt.cli.replay",
    "arch-comp": "reachopt.cli.arch_comp",
    "verify": "reachopt.cli.verify",
    "repair": "reachopt.cli.repair",
    "export": "reachopt.cli.export",
}
"""Subcommand name -> module with ``add_arguments(parser)``, ``run(args) -> int`` and ``HELP``."""

USER_ERROR = 2
"""Exit status of a user error (as argparse uses for bad options)."""


class _Parser(argparse.ArgumentParser):
    """An argument parser whose errors are one line (``reachopt: error: ...``), like every other user error."""

    def error(self, message: str) -> NoReturn:
        self.exit(USER_ERROR, f"reachopt: error: {self.prog}: {message} (see `{self.prog} --help`)\n")


def build_parser() -> argparse.ArgumentParser:
    """The argument parser with every registered subcommand."""
    parser = _Parser(prog="reachopt", description="Verifiable neural control policies.")
    parser.add_argument("--version", action="version", version=f"reachopt {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    for name, mod_name in COMMANDS.items():
        mod = importlib.import_module(mod_name)
        p = sub.add_parser(name, help=mod.HELP, description=mod.HELP)
        mod.add_arguments(p)
        p.set_defaults(_run=mod.run)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``reachopt`` console script; returns the exit status."""
    args = build_parser().parse_args(argv)
    os.environ.setdefault("MPLBACKEND", "Agg")  # figures go to files; a user's own choice wins
    try:
        return int(args._run(args) or 0)
    except ReachoptError as exc:
        return _fail(str(exc))
    except OSError as exc:  # a missing or unreadable file or directory
        where = f": {exc.filename}" if getattr(exc, "filename", None) else ""
        return _fail(f"{exc.strerror or exc}{where}")
    except KeyboardInterrupt:
        print("reachopt: interrupted", file=sys.stderr)
        return 130


def _fail(message: str) -> int:
    line = " ".join(message.split())  # one line, whatever the message's layout
    print(f"reachopt: error: {line}", file=sys.stderr)
    return USER_ERROR


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
