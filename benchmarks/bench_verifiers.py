"""Time and final-step error per verifier on the nfl_veripy double integrator, the unicycle and the quadrotor.

error = (area of the final-step bound - area of the sampled hull) / area of the sampled hull, with the
area over the positional dimensions (both states for the double integrator). Published anchors for the
double integrator (nfl_veripy): Reach-LP 0.017 s / 1590, Reach-SDP 42.6 s / 207, Reach-LP 4x4 0.263 s / 34.

MILP runs with a 2 s limit per solve (on the limit its sound dual bound is used; status says so).

Sections (``--section``): ``verifiers`` (the table above), ``unroll`` (the double integrator with iterated and
unrolled CROWN over partitions of X_0, best of 5 runs, with the time relative to iterated CROWN 8x8 measured in
the same run), ``refine`` (``certify --refine`` on the shipped unicycle-reach-avoid checkpoint) and
``quadrotor`` (the shipped quadrotor-obstacles checkpoint: final-step CROWN box volume and time, iterated vs
unrolled). Run: ``python benchmarks/bench_verifiers.py [--section unroll] [--only double]``.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import torch

import reachopt as ro
from reachopt.engine import get_verifier
from reachopt.io import load_controller
from reachopt.workflows.reach_problems import REACH_PROBLEMS

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / "tests" / "data" / "nfl_veripy" / "DoubleIntegrator"
CHECKPOINTS = ROOT / "notebooks" / "checkpoints"

METHODS = [("crown", {}, None), ("crown", {}, 4), ("alpha-crown", {}, None), ("lp", {}, None), ("lp", {}, 4),
           ("sdp", {}, None), ("milp", {"time_limit": 2.0}, None), ("milp-unrolled", {}, None)]


def problems() -> dict:
    """(loop, X_0, horizon, area dims) per benchmark problem, float64."""
    policy = load_controller(DATA, dtype=torch.float64)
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


def _best_time(fn, repeats: int) -> tuple[float, float, object]:
    """Smallest wall and process-CPU times of ``repeats`` calls of ``fn`` (after a warm-up call), and its result.

    The CPU time of this process is reported beside the wall time because the benchmark machines are shared:
    under load the wall time measures the other jobs too.
    """
    out = fn()
    wall = cpu = float("inf")
    for _ in range(repeats):
        w, c = time.perf_counter(), time.process_time()
        out = fn()
        wall, cpu = min(wall, time.perf_counter() - w), min(cpu, time.process_time() - c)
    return wall, cpu, out


UNROLL_CASES = [(cells, 1, "window") for cells in (4, 8, 16, 32)] + [
    (4, 5, "window"), (8, 5, "window"), (8, 5, "step"), (8, 3, "window"), (16, 5, "window")]


def run_unrolled(repeats: int = 5):
    """Yield ``(label, wall s, cpu s, error, cpu / cpu of iterated 8x8)`` on the nfl_veripy double integrator."""
    loop, x0, horizon, dims = problems()["double_integrator (nfl_veripy)"]
    traj = ro.simulate(loop, x0, horizon, 100_000, generator=torch.Generator().manual_seed(0), include_corners=True)
    hull = ro.Box(traj[-1].min(0).values, traj[-1].max(0).values)
    rows, base = [], None
    for cells, k, mode in UNROLL_CASES:
        def once(cells=cells, k=k, mode=mode):
            with torch.no_grad():
                return ro.reach(loop, x0, horizon, method="crown", partition=(cells, cells), unroll=k,
                                unroll_intermediate=mode)
        wall, cpu, tube = _best_time(once, repeats)
        err = (area(tube[-1], dims) - area(hull, dims)) / area(hull, dims)
        label = f"crown {cells}x{cells}" + ("" if k == 1 else f" unroll={k}")
        rows.append((label + ("" if mode == "window" else f" ({mode})"), wall, cpu, err))
        if (cells, k) == (8, 1):
            base = cpu
    for label, wall, cpu, err in rows:
        yield label, wall, cpu, err, cpu / base


def run_refine(time_limit: float = 60.0):
    """``certify --refine`` of the shipped unicycle-reach-avoid run (float64, not written): one summary dict."""
    from reachopt.workflows.certify_run import certify_run

    out = {}
    for unroll in (1, 4):
        start, cpu = time.perf_counter(), time.process_time()
        cert = certify_run(CHECKPOINTS / "unicycle-reach-avoid", write=False, refine=True, time_limit=time_limit,
                           verifier_options={"unroll": unroll} if unroll > 1 else None)
        out[unroll] = {"verified": cert["verified"], "seconds": time.perf_counter() - start,
                       "cells": len(cert["cells"]), "rounds": cert["refine"]["rounds"], "goal_step": cert["goal_step"],
                       "goal_margin": max(cert["goal_margin_per_step"]),
                       "obstacle_margin": min(cert["obstacle_margin_per_step"]),
                       "cpu_seconds": time.process_time() - cpu}
    return out


def run_quadrotor(repeats: int = 3):
    """Final-step CROWN box of the shipped quadrotor-obstacles policy: ``(label, wall, cpu, vol6, vol_xyz)`` rows."""
    from reachopt.training.runs import load_run

    run_dir = load_run(CHECKPOINTS / "quadrotor-obstacles")
    loop, x0, horizon = run_dir.loop.to(torch.float64), run_dir.initial_set.to(torch.float64), run_dir.horizon
    traj = ro.simulate(loop, x0, horizon, 100_000, generator=torch.Generator().manual_seed(0), include_corners=True)
    hull = ro.Box(traj[-1].min(0).values, traj[-1].max(0).values)
    yield "sampled hull (10^5 + corners)", None, None, float(hull.volume()), float(hull.volume([0, 1, 2]))
    for k, mode in ((1, "window"), (2, "step"), (4, "step"), (2, "window"), (4, "window"), (20, "step")):
        def once(k=k, mode=mode):
            with torch.no_grad():
                return ro.reach(loop, x0, horizon, method="crown", unroll=k, unroll_intermediate=mode)
        wall, cpu, tube = _best_time(once, repeats)
        label = "crown iterated" if k == 1 else f"crown unroll={k} ({mode})"
        yield label, wall, cpu, float(tube[-1].volume()), float(tube[-1].volume([0, 1, 2]))


def _print_verifiers(only: str | None) -> None:
    print(f"{'problem':32s} {'method':16s} {'time [s]':>10s} {'error':>12s}  status")
    for pname, label, elapsed, err, status in run(only):
        t = "-" if elapsed is None else f"{elapsed:10.3f}"
        e = "-" if err is None else f"{err:12.4g}"
        print(f"{pname:32s} {label:16s} {t:>10s} {e:>12s}  {status}", flush=True)


def _print_unrolled() -> None:
    print("double integrator (nfl_veripy), 5 steps, final-step error; times: best of 5, float64")
    print(f"{'method':34s} {'wall [ms]':>10s} {'cpu [ms]':>10s} {'error':>12s} {'cpu / iterated 8x8':>19s}")
    for label, wall, cpu, err, ratio in run_unrolled():
        print(f"{label:34s} {wall * 1e3:10.1f} {cpu * 1e3:10.1f} {err:12.4g} {ratio:19.2f}", flush=True)


def _print_quadrotor() -> None:
    print("quadrotor-obstacles (shipped checkpoint), final-step box R_20, float64; times: best of 3")
    print(f"{'method':34s} {'wall [ms]':>10s} {'cpu [ms]':>10s} {'volume 6-D':>12s} {'volume xyz':>12s} "
          f"{'iterated/this':>13s} {'cpu ratio':>9s}")
    base = None
    for label, wall, cpu, vol6, volxyz in run_quadrotor():
        if label == "crown iterated":
            base = (cpu, vol6)
        w, c = ("-", "-") if wall is None else (f"{wall * 1e3:10.1f}", f"{cpu * 1e3:10.1f}")
        vs = "-" if base is None else f"{base[1] / vol6:13.4f}"
        ratio = "-" if base is None or cpu is None else f"{cpu / base[0]:9.2f}"
        print(f"{label:34s} {w:>10s} {c:>10s} {vol6:12.4g} {volxyz:12.4g} {vs:>13s} {ratio:>9s}", flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--only", help="verifiers section: run only the problems whose name starts with this")
    parser.add_argument("--section", choices=["verifiers", "unroll", "refine", "quadrotor", "all"], default="all")
    parser.add_argument("--threads", type=int, default=1,
                        help="torch intra-op threads (default 1, as reachopt train and certify; 0: torch's default)")
    args = parser.parse_args()
    if args.threads > 0:
        torch.set_num_threads(args.threads)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} intra-op thread(s)")
    if args.section in ("verifiers", "all"):
        _print_verifiers(args.only)
    if args.section in ("unroll", "all"):
        _print_unrolled()
    if args.section in ("refine", "all"):
        for unroll, row in run_refine().items():
            print(f"unicycle-reach-avoid certify --refine (unroll={unroll}): {row}", flush=True)
    if args.section in ("quadrotor", "all"):
        _print_quadrotor()


if __name__ == "__main__":
    main()
