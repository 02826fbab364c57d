"""``reachopt demo``: train the small double-integrator experiment briefly, certify it, plot it."""

from __future__ import annotations

import argparse
from pathlib import Path

from .options import positive_int

HELP = "train a small policy with CROWN in the loop, certify it in float64, print the verdict, write the plot"


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Options of ``reachopt demo``."""
    p.add_argument("--out", default="reachopt-demo", help="output (run) directory")
    p.add_argument("--epochs", type=positive_int, default=None, help="training epochs (default: the experiment's)")


def run(args: argparse.Namespace) -> int:
    """Run the demo."""
    from ..plotting.runs import plot_run
    from ..training.experiments import get_experiment
    from ..training.train import train
    from ..workflows.certify_run import certify_run
    from .train import print_verdict

    out = Path(args.out)
    experiment = get_experiment("double-integrator")
    print(f"training {experiment.name}: {experiment.description}")
    # a fresh demo each time: the demo directory is replaced
    result = train(experiment, out, seed=0, progress=False, epochs=args.epochs, overwrite=True)
    print(f"{result.stopped} after {result.epochs} epochs in {result.seconds:.1f} s "
          f"({result.epochs_per_second:.1f} epochs/s), loss {result.history[0]['loss']:.4g} -> {result.final_loss:.4g}")
    cert = certify_run(out)
    print_verdict(cert)
    print(f"sampled: {cert['sampled']['n']} trajectories, {cert['sampled']['outside_boxes']} states outside the boxes")
    for path in plot_run(out):
        print(f"wrote {path}")
    return 0 if cert["verified"] else 1
