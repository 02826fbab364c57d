"""``reachopt reach``: reachable boxes of a preset with a fixed-seed policy."""

from __future__ import annotations

import argparse
import json
import time

import torch

from ..engine.tube import reach
from ..names import canonical
from ..reach.tube import simulate
from ..workflows.reach_problems import REACH_PROBLEMS, reach_problem
from .options import cells, nonnegative_int, positive_int

HELP = "compute reachable boxes of a preset system and print their widths per step"


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Options of ``reachopt reach``."""
    p.add_argument("--system", default="unicycle", help=f"preset system: {', '.join(sorted(REACH_PROBLEMS))}")
    p.add_argument("--horizon", type=nonnegative_int, default=None, help="steps (default: the preset's)")
    p.add_argument("--method", default="crown", help="bound method / verifier name (ibp, crown, alpha-crown, ...)")
    p.add_argument("--partition", type=positive_int, nargs="+", default=None,
                   help="cells per dimension of X_0 (one number, or one per dimension)")
    p.add_argument("--unroll", type=positive_int, default=1,
                   help="bound each box over up to K periods (discrete and continuous-time plants)")
    p.add_argument("--rigorous", action="store_true",
                   help="the verifier rounded outward in float64, as certificates use (crown: the reference path)")
    p.add_argument("--seed", type=int, default=0, help="seed of the random policy")
    p.add_argument("--float64", action="store_true", help="compute in float64")
    p.add_argument("--plot", default=None, help="write a plot of the boxes over sampled trajectories")
    p.add_argument("--json", default=None, help="write the boxes as JSON")


def run(args: argparse.Namespace) -> int:
    """Run ``reachopt reach``."""
    problem = reach_problem(args.system)
    dtype = torch.float64 if args.float64 else torch.float32
    loop, x0 = problem.build(seed=args.seed, dtype=dtype)
    horizon = problem.horizon if args.horizon is None else args.horizon
    start = time.perf_counter()
    with torch.no_grad():
        tube = reach(loop, x0, horizon, method=args.method, partition=cells(args.partition), unroll=args.unroll,
                     rigorous=args.rigorous)
    elapsed = time.perf_counter() - start
    names = loop.system.state_names or tuple(f"x{i}" for i in range(loop.state_dim))
    print(f"{canonical(args.system)}: {tube.method}, horizon {horizon}, {dtype}".replace("torch.", ""))
    print("step  " + "  ".join(f"{'w(' + n + ')':>12}" for n in names))
    for t, box in enumerate(tube):
        print(f"{t:>4}  " + "  ".join(f"{w:12.5g}" for w in box.width.tolist()))
    print(f"time: {elapsed:.3f} s ({1000 * elapsed / max(horizon, 1):.2f} ms per step)")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"system": canonical(args.system), "method": tube.method, "horizon": horizon, "seconds": elapsed,
                       "boxes": [b.tolist() for b in tube]}, fh, indent=1)
        print(f"wrote {args.json}")
    if args.plot:
        from ..plotting.boxes import plot_boxes

        traj = simulate(loop, x0, horizon, 500, generator=torch.Generator().manual_seed(1))
        plot_boxes(tube, traj, dims=loop.system.positional_dims[:2], path=args.plot,
                   title=f"{args.system}: {args.method} boxes")
        print(f"wrote {args.plot}")
    return 0
