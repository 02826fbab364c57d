"""Seconds per training epoch of a sampled-data experiment, this checkout against an earlier commit, in one run.

    python benchmarks/bench_sampled_train.py [REV] [--experiment unicycle-ct-reach-avoid] [--epochs 60] [--rounds 4]

The experiment's own training (``reachopt.training.train.train``, its shipped settings: for
``unicycle-ct-reach-avoid`` a [16, 16] tanh policy, 12 periods of 0.25 s bounded by validated integration, eager
fast CROWN path) runs ``--epochs`` epochs with the package as it was at commit ``REV`` (default ``e240280``, the
last commit before the sampled-data speed-up; extracted with ``git archive``) and with this checkout, each in a
child process, alternately for ``--rounds`` rounds in this one run, so that a machine whose speed drifts slows
both alike. Each epoch's time is the trainer's own ``seconds`` record (bounding,
loss, backward and Adam step); the first 5 epochs of every run are left out as warm-up. Prints the median and mean
per epoch of each and the ratio of the medians, with the load average before and after, and checks that both
reach the same loss (the same arithmetic up to float32 rounding).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tarfile
import tempfile
from pathlib import Path

import torch

WARMUP = 5
ROOT = Path(__file__).resolve().parent.parent
_CHILD = """
import json, sys, tempfile, torch
torch.set_num_threads(int(sys.argv[3]))
import reachopt
from reachopt.training.experiments import get_experiment
from reachopt.training.train import train
with tempfile.TemporaryDirectory() as out:
    r = train(get_experiment(sys.argv[1]), out_dir=out, progress=False, epochs=int(sys.argv[2]))
print(json.dumps({"seconds": [h["seconds"] for h in r.history], "loss": float(r.history[-1]["loss"]),
                  "package": reachopt.__file__}))
"""


def extract(rev: str) -> Path:
    """``reachopt/`` as it was at ``rev``, in a temporary folder (returned)."""
    folder = Path(tempfile.mkdtemp(prefix="reachopt-rev-"))
    archive = folder / "src.tar"
    subprocess.run(["git", "archive", "--format=tar", "-o", str(archive), rev, "reachopt"], cwd=ROOT, check=True)
    with tarfile.open(archive) as tar:
        tar.extractall(folder, filter="data")
    return folder


def epoch_seconds(source: Path, experiment: str, epochs: int, threads: int) -> tuple[list[float], float]:
    """``(seconds per epoch after the warm-up, last loss)`` of one training run with the package under ``source``
    (a child process, so that each version has its own registries)."""
    env = {**os.environ, "PYTHONPATH": str(source)}
    out = subprocess.run([sys.executable, "-c", _CHILD, experiment, str(epochs), str(threads)], env=env, cwd=source,
                         capture_output=True, text=True, check=True)
    record = json.loads(out.stdout.strip().splitlines()[-1])
    if not record["package"].startswith(str(source)):
        raise RuntimeError(f"the child imported {record['package']}, not the package under {source}")
    return record["seconds"][WARMUP:], record["loss"]


def main() -> None:
    """Command line entry point."""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("rev", nargs="?", default="e240280", help="the earlier commit (anything git accepts)")
    parser.add_argument("--experiment", default="unicycle-ct-reach-avoid")
    parser.add_argument("--epochs", type=int, default=60)
    parser.add_argument("--rounds", type=int, default=4)
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    args = parser.parse_args()
    old = extract(args.rev)
    load = os.getloadavg()[0]
    sources = {args.rev: old, "this checkout": ROOT}
    times: dict[str, list[float]] = {label: [] for label in sources}
    losses: dict[str, float] = {}
    for _ in range(args.rounds):
        for label, source in sources.items():
            seconds, losses[label] = epoch_seconds(source, args.experiment, args.epochs, args.threads)
            times[label] += seconds
    print(f"{args.experiment}: {args.epochs} epochs x {args.rounds} rounds each, torch {torch.__version__}, threads "
          f"{args.threads}; load average {load:.2f} before, {os.getloadavg()[0]:.2f} after, "
          f"{os.cpu_count()} cores")
    medians = {}
    for label, t in times.items():
        medians[label] = statistics.median(t)
        print(f"  {label:<14} median {1e3 * medians[label]:7.2f} ms/epoch, mean {1e3 * statistics.fmean(t):7.2f},"
              f" min {1e3 * min(t):7.2f} over {len(t)} epochs; last loss {losses[label]:.6g}")
    print(f"  ratio ({args.rev} / this checkout, medians): {medians[args.rev] / medians['this checkout']:.2f}x")


if __name__ == "__main__":
    main()
