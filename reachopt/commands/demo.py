"""``reachopt demo``: the README's first command."""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import torch

from ..presets import reach_problem
from ..reach import reach, simulate

HELP = "run CROWN reachability on the unicycle with a fixed-seed policy and write a plot"


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Options of ``reachopt demo``."""
    p.add_argument("--out", default="reachopt-demo", help="output directory")


def run(args: argparse.Namespace) -> int:
    """Run the demo."""
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    loop, x0 = reach_problem("unicycle").build(seed=0, dtype=torch.float64)
    horizon = 10
    start = time.perf_counter()
    with torch.no_grad():
        tube = reach(loop, x0, horizon, method="crown")
    elapsed = time.perf_counter() - start
    traj = simulate(loop, x0, horizon, 2000, generator=torch.Generator().manual_seed(0), include_corners=True)
    inside = all(bool(box.contains(traj[t], tol=1e-9).all()) for t, box in enumerate(tube))
    print(f"unicycle, random policy, CROWN, {horizon} steps: {elapsed:.3f} s")
    print(f"final box widths: {[round(w, 4) for w in tube[-1].width.tolist()]}")
    print(f"all {traj.shape[1]} sampled trajectories inside every box: {inside}")
    from ..plotting import plot_boxes

    path = out / "demo_reach.png"
    plot_boxes(tube, traj, path=path, title="unicycle: CROWN boxes over sampled trajectories")
    print(f"wrote {path}")
    return 0 if inside else 1
