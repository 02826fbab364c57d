"""Reproduce the paper's results table (docs/results.md). Not part of the test suite.

Usage::

    python benchmarks/reproduce_paper.py [--only NAME ...] [--epochs N] [--out runs/] [--max-minutes M]

For each experiment: train (CROWN in the loop, float32; a fine-tuning experiment starts from its
source experiment's run in the same ``--out``), certify in float64, write the run directory, and
print one JSON line (epochs, wall time, epochs/s, loss, verdict). The Van der Pol
entry also times the numerical-gradient baseline (unsound corner bounds) in the same process, and
the tightness pair reports the ratio of final CROWN box volumes and the sampled spread of each policy.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch

from reachopt.plotting.runs import plot_run
from reachopt.reach.tube import simulate
from reachopt.training.baselines import train_numerical_gradient
from reachopt.training.experiments import EXPERIMENTS, get_experiment
from reachopt.training.runs import load_run
from reachopt.training.train import train
from reachopt.workflows.certify_run import certify_run

ORDER = ["double-integrator", "van-der-pol", "cruise-control", "unicycle-tightness-vol4", "unicycle-tightness-vol005",
         "unicycle-reach-avoid", "unicycle-notebook", "unicycle-affine", "unicycle-invariance",
         "unicycle-invariance-rest", "quadrotor-obstacles"]


def run_one(name: str, out: Path, epochs: int | None) -> dict:
    """Train, certify and plot one experiment; returns its summary row."""
    resume = (out / name / "checkpoint.pt").exists()  # continue an earlier, interrupted reproduction
    exp = get_experiment(name)
    source = out / exp.init_from if exp.init_from else None  # fine-tuning: the source run comes first in ORDER
    result = train(exp, out / name, seed=0, progress=False, epochs=epochs, resume=resume, init_from=source)
    if result.stopped == "interrupted":
        raise SystemExit(f"{name} interrupted; its checkpoint is saved: rerun the same command to continue")
    cert = certify_run(out / name)
    plot_run(out / name)
    row = {"experiment": name, "epochs": result.epochs, "stopped": result.stopped, "seconds": round(result.seconds, 1),
           "epochs_per_s": round(result.epochs_per_second, 2), "final_loss": result.final_loss,
           "verified": cert["verified"], "goal_step": cert.get("goal_step"), "invariant_set": cert.get("invariant_set"),
           "sampled_ok": cert["sampled"]["satisfied"], "outside_boxes": cert["sampled"]["outside_boxes"]}
    final = cert["boxes"][-1]
    row["final_box_xy_volume"] = float(torch.tensor(final[1])[:2].sub(torch.tensor(final[0])[:2]).prod())
    return row


def tightness_ratio(out: Path) -> dict:
    """Ratio of final CROWN xy box volumes (vol 0.05 / vol 4) and sampled final spreads of both policies."""
    rows = {}
    for name in ("unicycle-tightness-vol4", "unicycle-tightness-vol005"):
        run = load_run(out / name)
        cert = run.certificate()
        lo, up = torch.tensor(cert["boxes"][-1][0]), torch.tensor(cert["boxes"][-1][1])
        states = simulate(run.loop, run.initial_set, run.horizon, 2000, generator=torch.Generator().manual_seed(0))
        rows[name] = {"box_xy_volume": float((up - lo)[:2].prod()),
                      "sampled_xy_spread": (states[-1, :, :2].max(0).values - states[-1, :, :2].min(0).values).tolist(),
                      "sampled_final_mean": states[-1, :, :2].mean(0).tolist()}
    a, b = rows["unicycle-tightness-vol005"]["box_xy_volume"], rows["unicycle-tightness-vol4"]["box_xy_volume"]
    return {"tightness": rows, "volume_ratio_vol005_over_vol4": a / b if b > 0 else float("inf")}


def main() -> None:
    """Command line entry point."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--only", nargs="*", default=None, choices=sorted(EXPERIMENTS))
    p.add_argument("--epochs", type=int, default=None, help="override every experiment's epochs")
    p.add_argument("--out", default="runs", type=Path)
    p.add_argument("--baseline-epochs", type=int, default=None, help="numerical-gradient epochs (default: same)")
    p.add_argument("--threads", type=int, default=1, help="torch intra-op threads (0: torch's default)")
    args = p.parse_args()
    if args.threads > 0:
        torch.set_num_threads(args.threads)
    names = args.only or ORDER
    for name in names:
        print(json.dumps(run_one(name, args.out, args.epochs)), flush=True)
        if name == "van-der-pol":
            exp = get_experiment(name)
            n = args.baseline_epochs or args.epochs or exp.train.epochs
            start = time.perf_counter()
            base = train_numerical_gradient(exp, epochs=n)
            print(json.dumps({"baseline": "numerical-gradient (UNSOUND corner bounds)", "epochs": n,
                              "seconds": round(time.perf_counter() - start, 1), "final_loss": base.losses[-1]}),
                  flush=True)
    if {"unicycle-tightness-vol4", "unicycle-tightness-vol005"} <= set(names):
        print(json.dumps(tightness_ratio(args.out)), flush=True)


if __name__ == "__main__":
    main()
