"""Taylor-model sets against boxes: final-step box volume and time, on two plants.

    python benchmarks/bench_taylor.py [--repeats 3] [--order 2]

* the paper's 6-D quadrotor checkpoint (``notebooks/checkpoints/quadrotor-obstacles``, 20 steps from its ``X_0``):
  the rigorous iterated CROWN box (``reach(..., rigorous=True)``), the Taylor-model tube's box
  (``sets="taylor"``), and the box around 10^5 simulated trajectories (a lower bound of any sound box's volume);
* ``nav-standard`` (ARCH-COMP) from one cell ``[3.05, 3.1] x [2.95, 3.0]`` of ``X_0``, 14 periods: the x1-x2
  areas of the two tubes' final boxes, and the sampled hull's.

A third row times a training step's worth on the quadrotor (forward and backward of the final box's width, float64):
the sets are differentiable in the policy parameters. Times are medians over ``--repeats`` runs with 1 torch
thread, after one warm-up; the load average is printed.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
from importlib import resources
from pathlib import Path

import torch

import reachopt as ro
from reachopt.workflows.arch_comp.problem import load_problem

ROOT = Path(__file__).resolve().parent.parent


def _timed(fn, repeats: int):
    fn()
    times, out = [], None
    for _ in range(repeats):
        t = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t)
    return out, statistics.median(times)


def _row(name: str, box, tm, hull, t_box: float, t_tm: float, measure) -> None:
    vb, vt, vh = measure(box), measure(tm), measure(hull)
    print(f"| {name} | {vb:.4g} | {vt:.4g} | {vh:.4g} | {vb / vt:.2f}x | {t_box:.2f} s | {t_tm:.2f} s | "
          f"{t_tm / t_box:.2f}x |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--order", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(1)
    print(f"load average before: {os.getloadavg()[0]:.2f}")
    print("| case | box: volume | Taylor model: volume | sampled hull | box / TM | box time | TM time | TM / box |")
    print("|---|---|---|---|---|---|---|---|")
    gen = torch.Generator().manual_seed(0)

    run = ro.load_run(ROOT / "notebooks" / "checkpoints" / "quadrotor-obstacles")
    loop, x0, horizon = run.loop, run.initial_set, run.horizon
    box, t_box = _timed(lambda: ro.reach(loop, x0, horizon, method="crown", rigorous=True)[horizon], args.repeats)
    tm, t_tm = _timed(lambda: ro.reach(loop, x0, horizon, method="crown", sets="taylor", order=args.order)[horizon],
                      args.repeats)
    with torch.no_grad():
        xs = torch.cat([x0.sample(100000, generator=gen).double(), x0.corners().double()])
        for _ in range(horizon):
            xs = loop(xs)
    hull = ro.Box(xs.min(0).values, xs.max(0).values)
    _row("quadrotor-obstacles, 20 steps (6-D volume)", box, tm, hull, t_box, t_tm,
         lambda b: float((b.upper - b.lower).detach().prod()))

    def epoch(sets: str) -> None:  # forward and backward of the final box's width, as a training step would
        loop.zero_grad()
        tube = ro.reach(loop, x0, horizon, method="crown", sets=sets, **({"order": args.order} if sets == "taylor"
                                                                          else {"rigorous": True}))
        (tube[horizon].upper - tube[horizon].lower).sum().backward()

    _, e_box = _timed(lambda: epoch("box"), args.repeats)
    _, e_tm = _timed(lambda: epoch("taylor"), args.repeats)
    print(f"| quadrotor-obstacles: forward + backward (float64) | | | | | {e_box:.2f} s | {e_tm:.2f} s | "
          f"{e_tm / e_box:.2f}x |")

    inst = load_problem(str(resources.files("reachopt") / "data" / "arch-comp" / "instances" / "nav-standard.toml"))
    cell, steps = ro.Box([3.05, 2.95, 0.0, 0.0], [3.1, 3.0, 0.0, 0.0], dtype=torch.float64), 14
    box, t_box = _timed(lambda: ro.reach(inst.loop, cell, steps, method="crown", rigorous=True)[steps], args.repeats)
    tm, t_tm = _timed(lambda: ro.reach(inst.loop, cell, steps, method="crown", sets="taylor",
                                       order=args.order)[steps], args.repeats)
    sim = inst.simulate(torch.cat([cell.sample(100000, generator=gen).double(), cell.corners().double()]))
    last = sim.samples[steps]
    hull = ro.Box(last.min(0).values, last.max(0).values)
    _row("nav-standard, one cell, 14 periods (x1-x2 area)", box, tm, hull, t_box, t_tm,
         lambda b: float((b.upper - b.lower)[:2].detach().prod()))
    print(f"load average after: {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
