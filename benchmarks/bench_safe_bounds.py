"""Safe dual bounds (issue 15): safe-dual LP boxes against the old widened primal boxes, loose solves, costs.

On the nfl_veripy double integrator and the unicycle (5 steps each): the largest relative difference between the
safe-dual LP boxes and the old widened primal boxes (``primal -/+ 1e-7 (1 + |primal|)``, intersected with
CROWN's), the largest residual correction, and the cost of the safe bound against the solver's time (and against
solver + cvxpy's re-compile); then deliberately loose or stopped LP solves, counting sampled states outside the
safe tube and outside the widened-primal tube; then the cost of the SDP's checked dual and of the MILP's proof on
the double integrator. Run: ``python benchmarks/bench_safe_bounds.py``.
"""

from __future__ import annotations

import math

import torch
from bench_verifiers import problems

import reachopt as ro
from reachopt.engine import get_verifier
from reachopt.reach.interface import AbstractVerifier, StepResult


class WidenedPrimal(AbstractVerifier):
    """The pre-issue-15 LP box: the solver's primal optimum widened by ``1e-7 (1 + |value|)``, inside CROWN's."""

    name = "lp-widened-primal"

    def __init__(self, lp) -> None:
        self.lp, self.widening = lp, 1e-7

    def stepper(self, loop, dtype, device):
        step, crown = self.lp.stepper(loop, dtype, device), get_verifier("crown")

        def widened(box):
            res = step(box)
            p = torch.tensor(res.info["primal"], dtype=torch.float64)
            m = p.shape[1] // 2
            lo, up = p[:, :m].nan_to_num(nan=-math.inf), (-p[:, m:]).nan_to_num(nan=math.inf)  # no primal: CROWN
            c = crown.bounds(loop, box).box
            c_lo, c_up = c.lower.reshape(lo.shape), c.upper.reshape(up.shape)
            lo = torch.maximum(lo - self.widening * (1 + lo.abs()), c_lo)
            up = torch.minimum(up + self.widening * (1 + up.abs()), c_up)
            up = torch.maximum(up, lo)
            shape = box.lower.shape
            return StepResult(ro.Box(lo.reshape(shape), up.reshape(shape), validate=False), res.time, res.status,
                              False, {"safe": res.box})

        return widened


def _safe_case(loop, x0, horizon, solver, partition=None):
    """Per run: max relative safe-vs-widened difference, max correction, max primal gap, safe / solver / compile
    seconds (each the best of ``REPEATS`` runs)."""
    lp = get_verifier("lp", solver=solver)
    widened = WidenedPrimal(lp)
    step = widened.stepper(loop, torch.float64, "cpu")
    box = x0.split(partition) if partition else x0
    diff = corr = gap = 0.0
    for _ in range(horizon):
        res = step(box)
        ref, safe = res.box.detach(), res.info["safe"].detach()
        scale = 1.0 + torch.maximum(ref.lower.abs(), ref.upper.abs())
        diff = max(diff, float(((safe.lower - ref.lower).abs() / scale).max()),
                   float(((safe.upper - ref.upper).abs() / scale).max()))
        box = safe
    best = [math.inf] * 3
    step = lp.stepper(loop, torch.float64, "cpu")
    for _ in range(REPEATS):  # timings of the safe LP itself (the wrapper re-runs CROWN); best of REPEATS
        box, times = (x0.split(partition) if partition else x0), [0.0, 0.0, 0.0]
        for _ in range(horizon):
            res = step(box)
            rec = res.info["bounds"]
            corr = max(corr, rec["max_residual_correction"] or 0.0)
            gap = max(gap, rec["max_gap"] or 0.0)
            for i, key in enumerate(("safe_seconds", "solve_seconds", "compile_seconds")):
                times[i] += rec[key]
            box = res.box
        best = [min(a, b) for a, b in zip(best, times, strict=True)]
    return (diff, corr, gap, *best)


REPEATS = 7
"""Timed runs per case in the safe-bound report; the best total of each timing is printed."""


def _escapes(loop, x0, horizon, verifier, traj) -> int:
    tube = ro.reach(loop, x0, horizon, method=verifier)
    return sum(int((~tube[t].contains(traj[t], tol=1e-9)).sum()) for t in range(horizon + 1))


LOOSE = [("clarabel", {"max_iter": 3}), ("clarabel", {"max_iter": 5}),
         ("clarabel", {"tol_feas": 1e-2, "tol_gap_abs": 1e-1, "tol_gap_rel": 1e-1}),
         ("highs", {"solver": "ipm", "ipm_iteration_limit": 2, "run_crossover": "off"}),
         ("highs", {"simplex_iteration_limit": 5})]


def safe_report() -> None:
    """Print the safe-bound figures (see the module docstring)."""
    get_verifier("lp")
    probs = problems()
    cases = {k: v for k, v in probs.items() if not k.startswith("quadrotor")}
    print(f"{'problem':32s} {'lp run':14s} {'max rel diff':>12s} {'max corr':>9s} {'max gap':>9s} {'safe [s]':>9s} "
          f"{'solver [s]':>10s} {'compile [s]':>11s} {'safe/solver':>11s} {'safe/(s+c)':>10s}")
    for pname, (loop, x0, _, _) in cases.items():
        for solver, partition in (("clarabel", None), ("highs", None), ("clarabel", (4, 4, 1)[: loop.state_dim])):
            label = solver + (" 4x4" if partition else "")
            d, c, g, sf, sv, cp = _safe_case(loop, x0, 5, solver, partition)
            print(f"{pname:32s} {label:14s} {d:12.2e} {c:9.2e} {g:9.2e} {sf:9.4f} {sv:10.4f} {cp:11.4f} "
                  f"{sf / sv:11.1%} {sf / (sv + cp):10.1%}", flush=True)
    print(f"\n{'problem':32s} {'loose LP solve':58s} {'outside safe':>12s} {'outside widened primal':>22s}")
    for pname, (loop, x0, _, _) in cases.items():
        traj = ro.simulate(loop, x0, 5, 10_000, generator=torch.Generator().manual_seed(0), include_corners=True)
        for solver, opts in LOOSE:
            lp = get_verifier("lp", solver=solver, solver_options=opts)
            label = f"{solver} {opts}"
            print(f"{pname:32s} {label:58s} {_escapes(loop, x0, 5, lp, traj):12d} "
                  f"{_escapes(loop, x0, 5, WidenedPrimal(lp), traj):22d}", flush=True)
    loop, x0, _, _ = probs["double_integrator (nfl_veripy)"]
    print(f"\n{'double integrator, 5 steps':32s} {'check':34s} {'check [s]':>10s} {'solver [s]':>10s} {'ratio':>7s}")
    for method, opts, what in (("sdp", {}, "sdp: safe dual + PSD check"),
                               ("milp", {}, "milp: safe branch-and-bound proof")):
        step = get_verifier(method, **opts).stepper(loop, torch.float64, "cpu")
        box, sf, sv = x0, 0.0, 0.0
        for _ in range(5):
            res = step(box)
            sf += res.info["bounds"]["safe_seconds"]
            sv += res.info["bounds"]["solve_seconds"]
            box = res.box
        print(f"{'':32s} {what:34s} {sf:10.4f} {sv:10.4f} {sf / sv:7.1%}", flush=True)


if __name__ == "__main__":
    safe_report()
