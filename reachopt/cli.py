"""The ``reachopt`` command line. Each subcommand lives in ``reachopt/commands/<name>.py``."""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

from .errors import ReachoptError

__all__ = ["main"]

COMMANDS: dict[str, str] = {
    "demo": "reachopt.commands.demo",
    "reach": "reachopt.commands.reach",
    "train": "reachopt.commands.train",
    "list": "reachopt.commands.list",
    "certify": "reachopt.commands.certify",
    "plot": "reachopt.commands.plot",
    "check": "reachopt.commands.check",
    "compare": "reachopt.commands.compare",
    "replay": "reachopt.commands.replay",
}
"""Subcommand name -> module with ``add_arguments(parser)``, ``run(args) -> int`` and ``HELP``."""


def build_parser() -> argparse.ArgumentParser:
    """The argument parser with every registered subcommand."""
    parser = argparse.ArgumentParser(prog="reachopt", description="Verifiable neural control policies.")
    sub = parser.add_subparsers(dest="command", required=True)
    for name, mod_name in COMMANDS.items():
        mod = importlib.import_module(mod_name)
        p = sub.add_parser(name, help=mod.HELP, description=mod.HELP)
        mod.add_arguments(p)
        p.set_defaults(_run=mod.run)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``reachopt`` console script."""
    args = build_parser().parse_args(argv)
    try:
        return int(args._run(args) or 0)
    except ReachoptError as exc:
        print(f"reachopt: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("reachopt: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
