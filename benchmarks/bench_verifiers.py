"""Time and final-step error per verifier on the nfl_veripy double integrator, the unicycle and the quadrotor.

error = (area of the final-step bound - area of the sampled hull) / area of the sampled hull, with the
area over the positional dimensions (both states for the double integrator). Published anchors for the
double integrator (nfl_veripy): Reach-LP 0.017 s / 1590, Reach-SDP 42.6 s / 207, Reach-LP 4x4 0.263 s / 34.

MILP runs with a 2 s limit per solve (on the limit its sound dual bound is used; status says so).
Run: ``python benchmarks/bench_verifiers.py [--only double]``.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import torch

import reachopt as ro
from reachopt.verifiers import get_verifier
from reachopt.verifiers._nfl_veripy import load_keras_json
from reachopt.workflows.reach_problems import REACH_PROBLEMS

DATA = Path(__file__).resolve().parents[1] / "tests" / "data" / "nfl_veripy" / "DoubleIntegrator"

METHODS = [("crown", {}, None), ("crown", {}, 4), ("alpha-crown", {}, None), ("lp", {}, None), ("lp", {}, 4),
           ("sdp", {}, None), ("milp", {"time_limit": 2.0}, None), ("milp-unrolled", {}, None)]


def problems() -> dict:
    """(loop, X_0, horizon, area dims) per benchmark problem, float64."""
    policy = load_keras_json(DATA)
    di = ro.ClosedLoop(ro.systems.DoubleIntegrator(control_limits=(-1.0, 1.0)), policy).double()
    out = {"double_integrator (nfl_veripy)": (di, ro.Box([2.5, -0.25], [3.0, 0.25], dtype=torch.float64), 5,
                                              (0, 1))}
    for name, horizon in (("unicycle", 5), ("quadrotor6d", 5)):
        loop, x0 = REACH_PROBLEMS[name].build(seed=0, dtype=torch.float64)
        out[name] = (loop, x0, horizon, loop.system.positional_dims)
    return out


def area(box: ro.Box, dims) -> float:
    return float(box.width.detach()[list(dims)].prod())


def run(only: str | None = None):
    """Yield ``(problem, method, seconds, error, statuses)`` rows."""
    get_verifier("lp")  # import cvxpy once before timing
    for pname, (loop, x0, horizon, dims) in problems().items():
        if only is not None and not pname.startswith(only):
            continue
        traj = ro.simulate(loop, x0, horizon, 100_000, generator=torch.Generator().manual_seed(0),
                           include_corners=True)
        hull = ro.Box(traj[-1].min(0).values, traj[-1].max(0).values)
        ro.reach(loop, x0, 1, method="crown")  # warm-up (capture)
        for method, opts, cells in METHODS:
            label = method + (f" {cells}x{cells}" if cells else "")
            verifier = get_verifier(method, **opts)
            if verifier.accepts(loop, x0) is not None:
                yield (pname, label, None, None, "rejected: " + verifier.accepts(loop, x0))
                continue
            partition = None if cells is None else (cells,) * min(loop.state_dim, 2) + (1,) * (loop.state_dim - 2)
            start = time.perf_counter()
            tube = ro.reach(loop, x0, horizon, method=verifier, partition=partition)
            elapsed = time.perf_counter() - start
            err = (area(tube[-1], dims) - area(hull, dims)) / area(hull, dims)
            yield (pname, label, elapsed, err, ",".join(sorted({s.split(":")[0] for s in tube.statuses})))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--only", help="run only the problems whose name starts with this")
    args = parser.parse_args()
    print(f"{'problem':32s} {'method':16s} {'time [s]':>10s} {'error':>12s}  status")
    for pname, label, elapsed, err, status in run(args.only):
        t = "-" if elapsed is None else f"{elapsed:10.3f}"
        e = "-" if err is None else f"{err:12.4g}"
        print(f"{pname:32s} {label:16s} {t:>10s} {e:>12s}  {status}", flush=True)


if __name__ == "__main__":
    main()
