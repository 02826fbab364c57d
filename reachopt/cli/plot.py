"""``reachopt plot DIR``: the run's figures (boxes over trajectories, loss curves)."""

from __future__ import annotations

import argparse

HELP = "write reach.png (boxes over sampled trajectories, goal, obstacles; 3D for the quadrotor) and loss.png"


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Options of ``reachopt plot``."""
    p.add_argument("dir", help="run directory")


def run(args: argparse.Namespace) -> int:
    """Run ``reachopt plot``."""
    from ..plotting.runs import plot_run

    for path in plot_run(args.dir):
        print(f"wrote {path}")
    return 0
