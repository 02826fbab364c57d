"""``reachopt list``: the named experiments."""

from __future__ import annotations

import argparse
import textwrap

HELP = "list the named experiments"


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Options of ``reachopt list``."""
    p.add_argument("-v", "--verbose", action="store_true", help="print each description")


def run(args: argparse.Namespace) -> int:
    """Run ``reachopt list``."""
    from ..training.experiments import EXPERIMENTS

    for name, e in EXPERIMENTS.items():
        print(f"{name:28s} {e.system:18s} T={e.horizon:<3d} epochs={e.train.epochs:<6d} spec={e.spec['kind']}")
        if args.verbose:
            print(textwrap.indent(textwrap.fill(e.description, 100), "    "))
    return 0
