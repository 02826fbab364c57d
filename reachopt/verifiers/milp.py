"""``milp``: one-step bounds with every piecewise-linear primitive exact (binaries, big-M from CROWN).

ReLU, clamp and abs are encoded exactly; other primitives are relaxed as in [`lp`][reachopt.verifiers.lp]. For a
piecewise-linear loop the result is the exact box of the one-step image (``exact=True``).

Rigour: HiGHS solves one MILP per objective; its dual bound (never the incumbent) is only a *target*, because it
is computed with the solver's tolerances. The reported bound is proved by
[`safe_branch_and_bound`][reachopt.solvers.safe_milp.safe_branch_and_bound]: a branch and bound over the same
compiled MILP with a safe dual bound at every node. When it closes, the side's source is ``safe-bnb`` and the bound
is HiGHS's dual bound lowered by ``tolerance * (1 + |bound|)``; on its node or time limit the side is
``safe-bnb-frontier`` (still rigorous, looser) and the status says so. The box is intersected with CROWN's.
"""

from __future__ import annotations

import math
import time
import warnings
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np
import torch

from ..errors import SolverError
from ..reach.interface import AbstractVerifier, Capabilities, StepResult
from ..sets import Box
from ..solvers.highs_setup import prepare_highs
from ..solvers.provenance import SAFE_BNB, SAFE_BNB_FRONTIER, bounds_info, combine_bounds
from .lp import as_batch, crown_node_bounds

__all__ = ["MILP", "MilpOutcome", "MilpProblem", "rigorous_minimum", "solve_dual_bound"]

_HIGHS_DEFAULTS = {"mip_feasibility_tolerance": 1e-9, "primal_feasibility_tolerance": 1e-9,
                   "output_flag": False}


@dataclass
class MilpOutcome:
    """One minimised objective.

    Attributes:
        bound: the proved (rigorous) lower bound of the minimum.
        solver_bound: HiGHS's dual bound (relies on its tolerances; the target of the proof).
        status: ``"optimal"`` or ``"time_limit"`` (HiGHS's outcome).
        closed: the proof reached the target; nodes: LP relaxations it solved; correction: its largest residual
            correction; seconds: time spent in HiGHS's MILP solve and in the proof.
    """

    bound: float
    solver_bound: float
    status: str
    closed: bool
    nodes: int
    correction: float
    solve_seconds: float
    proof_seconds: float


class MilpProblem:
    """A cvxpy MILP of one concrete graph (one copy), minimising ``c . y_out`` for a parameter row ``c``.

    Built once; [`minimise`][reachopt.verifiers.milp.MilpProblem.minimise] sets the objective row and returns a
    [`MilpOutcome`][reachopt.verifiers.milp.MilpOutcome] (set the bounds first with ``model.set_bounds``).
    """

    def __init__(self, graph) -> None:
        import cvxpy as cp

        from ..solvers.encode_cvxpy import CvxpyModel

        self.graph = graph
        self.model = CvxpyModel(graph, "cvxpy-milp", copies=1)
        self.c = cp.Parameter((1, graph.nodes[graph.output].size), name="objective")
        objective = cp.Minimize(cp.sum(cp.multiply(self.c, self.model.vars[graph.output])))
        self.problem = cp.Problem(objective, self.model.constraints)

    def minimise(self, row: torch.Tensor, options: dict[str, Any], tolerance: float = 1e-8,
                 max_nodes: int = 10_000, proof_time_limit: float | None = None) -> MilpOutcome:
        """Rigorous lower bound of ``min row . y_out``, by
        [`rigorous_minimum`][reachopt.verifiers.milp.rigorous_minimum]."""
        self.c.value = row.reshape(1, -1).numpy()
        return rigorous_minimum(self.problem, options, tolerance, max_nodes, proof_time_limit)


def solve_dual_bound(problem, options: dict[str, Any]) -> tuple[float, str]:
    """Solve a cvxpy minimisation MILP with HiGHS; return its dual bound and ``optimal``/``time_limit``.

    The dual bound relies on HiGHS's tolerances; [`rigorous_minimum`][reachopt.verifiers.milp.rigorous_minimum]
    proves one.

    Raises:
        SolverError: the solver failed, or the problem is infeasible or unbounded (no sound bound).
    """
    import cvxpy as cp

    prepare_highs()
    try:
        with warnings.catch_warnings():  # a stopped MILP is reported through our status instead
            warnings.filterwarnings("ignore", message="Solution may be inaccurate")
            problem.solve(solver=cp.HIGHS, **options)
    except (cp.error.SolverError, ValueError) as exc:
        raise SolverError(f"MILP solver HiGHS failed: {exc}") from exc
    info = problem.solver_stats.extra_stats
    if problem.status == cp.OPTIMAL:
        return float(info.mip_dual_bound), "optimal"
    if problem.status == cp.USER_LIMIT:
        return float(info.mip_dual_bound), "time_limit"
    raise SolverError(f"MILP solver HiGHS returned status {problem.status!r}; no sound bound "
                      "(an infeasible MILP means inconsistent bounds or an empty box)")


def rigorous_minimum(problem, options: dict[str, Any], tolerance: float = 1e-8, max_nodes: int = 10_000,
                     proof_time_limit: float | None = None) -> MilpOutcome:
    """HiGHS's MILP dual bound, lowered by ``tolerance * (1 + |bound|)``, then proved by a safe branch and bound.

    Raises:
        SolverError: HiGHS failed or found the MILP infeasible, or the proof found every node infeasible.
    """
    import cvxpy as cp

    from ..solvers.safe_bounds import ConicData
    from ..solvers.safe_milp import safe_branch_and_bound

    start = time.perf_counter()
    solver_bound, status = solve_dual_bound(problem, options)
    solved = time.perf_counter()
    data, _, inverse = problem.get_problem_data(cp.HIGHS)
    cd = ConicData.from_cvxpy(data, inverse)
    target = solver_bound - tolerance * (1.0 + abs(solver_bound)) if math.isfinite(solver_bound) else -math.inf
    proof = safe_branch_and_bound(cd, target, max_nodes, proof_time_limit)
    if proof.bound == math.inf:
        raise SolverError("MILP proved infeasible by the safe branch and bound although HiGHS solved it; "
                          "inconsistent bounds (no sound bound)")
    return MilpOutcome(proof.bound, solver_bound, status, proof.closed, proof.nodes, proof.max_correction,
                       solved - start, time.perf_counter() - solved)


class MILP(AbstractVerifier):
    """Exact one-step bounds for piecewise-linear loops (relaxed elsewhere), by MILP with HiGHS, proved safely.

    Args:
        time_limit: seconds per MILP for HiGHS, and again for its proof (``None``: no limit). On the limit the
            proved bound is the frontier's (rigorous, looser) and the status says so.
        mip_rel_gap, mip_abs_gap: HiGHS optimality gaps (defaults ``1e-9``).
        tolerance: the proof aims at HiGHS's dual bound lowered by ``tolerance * (1 + |bound|)`` (``1e-8``).
        max_nodes: node limit of each proof's branch and bound.
        solver_options: extra HiGHS options.
    """

    name: ClassVar[str] = "milp"
    capabilities: ClassVar[Capabilities] = Capabilities(exact_for_piecewise_linear=True, solver="highs")

    def __init__(self, time_limit: float | None = None, mip_rel_gap: float = 1e-9, mip_abs_gap: float = 1e-9,
                 tolerance: float = 1e-8, max_nodes: int = 10_000,
                 solver_options: dict[str, Any] | None = None) -> None:
        self.time_limit = None if time_limit is None else float(time_limit)
        self.tolerance, self.max_nodes = float(tolerance), int(max_nodes)
        self.options: dict[str, Any] = {**_HIGHS_DEFAULTS, "mip_rel_gap": float(mip_rel_gap),
                                        "mip_abs_gap": float(mip_abs_gap), **(solver_options or {})}
        if self.time_limit is not None:
            self.options["time_limit"] = self.time_limit

    def minimise(self, problem, row: torch.Tensor | None = None) -> MilpOutcome:
        """One rigorous minimum with this verifier's settings: of a cvxpy ``problem``, or of a
        [`MilpProblem`][reachopt.verifiers.milp.MilpProblem] with objective ``row``."""
        if row is not None:
            return problem.minimise(row, self.options, self.tolerance, self.max_nodes, self.time_limit)
        return rigorous_minimum(problem, self.options, self.tolerance, self.max_nodes, self.time_limit)

    def stepper(self, loop, dtype, device):
        self.check(loop, None)
        graph = loop.graph.materialize(torch.float64)
        shape = loop.graph.output_shape
        holder: list[MilpProblem] = []

        def step(box: Box) -> StepResult:
            start = time.perf_counter()
            if not holder:
                holder.append(MilpProblem(graph))
            milp = holder[0]
            lo, up = as_batch(box)
            crown_out, nodes = crown_node_bounds(graph, lo, up)
            outcomes = self._solve_cells(milp, nodes, lo.shape[0])
            return finish_step(outcomes, crown_out, box, shape, time.perf_counter() - start, milp.model.exact, self)

        return step

    def _solve_cells(self, milp: MilpProblem, nodes: list, batch: int) -> list[list[MilpOutcome]]:
        m = milp.graph.nodes[milp.graph.output].size
        eye = torch.eye(m, dtype=torch.float64)
        rows = torch.cat([eye, -eye])
        out = []
        for b in range(batch):
            milp.model.set_bounds([None if nb is None else (nb[0][b:b + 1], nb[1][b:b + 1]) for nb in nodes])
            out.append([self.minimise(milp, rows[j]) for j in range(2 * m)])
        return out

    def _bounds(self, loop, box):
        return self.stepper(loop, box.dtype, box.device)(box)

    def __repr__(self) -> str:
        return f"MILP(time_limit={self.time_limit}, tolerance={self.tolerance}, max_nodes={self.max_nodes})"


def finish_step(outcomes: list[list[MilpOutcome]], crown_out: tuple, like: Box, shape, elapsed: float,
                exact_encoding: bool, verifier: MILP) -> StepResult:
    """StepResult from per-cell outcomes ``[B][2m]``: the proved box inside CROWN's, statuses, provenance."""
    flat = [o for cell in outcomes for o in cell]
    values = np.array([[o.bound for o in cell] for cell in outcomes], dtype=np.float64)
    sources = np.array([[SAFE_BNB if o.closed else SAFE_BNB_FRONTIER for o in cell] for cell in outcomes],
                       dtype=object)
    box, sides = combine_bounds(values, sources, crown_out, like, shape)
    limited = any(o.status == "time_limit" for o in flat)
    open_proofs = sum(not o.closed for o in flat)
    parts = []
    if limited:
        parts.append("time_limit: HiGHS stopped early; its dual bound was the target (never the incumbent)")
    if open_proofs:
        parts.append(f"proof_limit: {open_proofs} bound(s) from the safe branch and bound's frontier "
                     "(rigorous, looser)")
    status = "; ".join(parts) or "optimal"
    exact = exact_encoding and not limited and not open_proofs
    gaps = np.array([o.solver_bound - o.bound for o in flat])
    info = {"solver": "highs", "tolerance": verifier.tolerance, "encoding": "exact" if exact_encoding else "relaxed",
            "time_limit": verifier.time_limit, "proof_nodes": int(sum(o.nodes for o in flat)),
            "bounds": bounds_info(sides, np.array([o.correction for o in flat]), gaps,
                                  sum(o.proof_seconds for o in flat), sum(o.solve_seconds for o in flat))}
    return StepResult(box, elapsed, status, exact, info)
