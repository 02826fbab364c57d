"""``milp``: one-step bounds with every piecewise-linear primitive exact (binaries, big-M from CROWN).

ReLU, clamp and abs are encoded exactly; other primitives are relaxed as in [`lp`][reachopt.verifiers.lp]. For a
piecewise-linear loop the result is the exact box of the one-step image (``exact=True``), up to the
stated tolerance. HiGHS solves one MILP per objective; the bound used is always the solver's DUAL
bound (sound even when the solver stops early), never the incumbent. On a time limit the status says
so and the box is the dual bound intersected with CROWN's box.
"""

from __future__ import annotations

import math
import time
import warnings
from typing import Any, ClassVar

import torch

from ..errors import SolverError
from ..reach.interface import AbstractVerifier, Capabilities, StepResult
from ..sets import Box
from .lp import as_batch, crown_node_bounds, finish_box
from .quiet import silence_highs_banner

__all__ = ["MILP", "MilpProblem"]

_HIGHS_DEFAULTS = {"mip_feasibility_tolerance": 1e-9, "primal_feasibility_tolerance": 1e-9,
                   "output_flag": False}


class MilpProblem:
    """A cvxpy MILP of one concrete graph (one copy), minimising ``c . y_out`` for a parameter row ``c``.

    Built once; [`minimise`][reachopt.verifiers.milp.MilpProblem.minimise] sets the bounds and the objective row and
    returns ``(dual bound,
    status)``.
    """

    def __init__(self, graph) -> None:
        import cvxpy as cp

        from .encode_cvxpy import CvxpyModel

        self.graph = graph
        self.model = CvxpyModel(graph, "cvxpy-milp", copies=1)
        self.c = cp.Parameter((1, graph.nodes[graph.output].size), name="objective")
        objective = cp.Minimize(cp.sum(cp.multiply(self.c, self.model.vars[graph.output])))
        self.problem = cp.Problem(objective, self.model.constraints)

    def minimise(self, row: torch.Tensor, options: dict[str, Any]) -> tuple[float, str]:
        """Dual bound of ``min row . y_out`` and a status (``"optimal"`` or ``"time_limit"``)."""
        self.c.value = row.reshape(1, -1).numpy()
        return solve_dual_bound(self.problem, options)


def solve_dual_bound(problem, options: dict[str, Any]) -> tuple[float, str]:
    """Solve a cvxpy minimisation MILP with HiGHS; return its dual bound and ``optimal``/``time_limit``.

    Raises:
        SolverError: the solver failed, or the problem is infeasible or unbounded (no sound bound).
    """
    import cvxpy as cp

    silence_highs_banner()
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


class MILP(AbstractVerifier):
    """Exact one-step bounds for piecewise-linear loops (relaxed elsewhere), by MILP with HiGHS.

    Args:
        time_limit: seconds per MILP (``None``: no limit). On the limit the sound dual bound is used.
        mip_rel_gap, mip_abs_gap: HiGHS optimality gaps (defaults ``1e-9``).
        tolerance: widening of every bound for the solver's feasibility tolerance (``1e-8``).
        solver_options: extra HiGHS options.
    """

    name: ClassVar[str] = "milp"
    capabilities: ClassVar[Capabilities] = Capabilities(exact_for_piecewise_linear=True, solver="highs")

    def __init__(self, time_limit: float | None = None, mip_rel_gap: float = 1e-9, mip_abs_gap: float = 1e-9,
                 tolerance: float = 1e-8, solver_options: dict[str, Any] | None = None) -> None:
        self.time_limit = None if time_limit is None else float(time_limit)
        self.tolerance = float(tolerance)
        self.options: dict[str, Any] = {**_HIGHS_DEFAULTS, "mip_rel_gap": float(mip_rel_gap),
                                        "mip_abs_gap": float(mip_abs_gap), **(solver_options or {})}
        if self.time_limit is not None:
            self.options["time_limit"] = self.time_limit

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
            values, statuses = self._solve_cells(milp, nodes, lo.shape[0])
            out = finish_box(values, crown_out, self.tolerance, box, shape)
            return _result(out, time.perf_counter() - start, statuses, milp.model.exact, self)

        return step

    def _solve_cells(self, milp: MilpProblem, nodes: list, batch: int) -> tuple[torch.Tensor, set[str]]:
        m = milp.graph.nodes[milp.graph.output].size
        eye = torch.eye(m, dtype=torch.float64)
        rows = torch.cat([eye, -eye])
        values = torch.empty(batch, 2 * m, dtype=torch.float64)
        statuses: set[str] = set()
        for b in range(batch):
            milp.model.set_bounds([None if nb is None else (nb[0][b:b + 1], nb[1][b:b + 1]) for nb in nodes])
            for j in range(2 * m):
                val, status = milp.minimise(rows[j], self.options)
                values[b, j] = val if math.isfinite(val) else -math.inf
                statuses.add(status)
        return values, statuses

    def _bounds(self, loop, box):
        return self.stepper(loop, box.dtype, box.device)(box)

    def __repr__(self) -> str:
        return f"MILP(time_limit={self.time_limit}, tolerance={self.tolerance})"


def _result(box: Box, elapsed: float, statuses: set[str], exact_encoding: bool, verifier) -> StepResult:
    """StepResult with the combined status and whether the box is exact."""
    limited = "time_limit" in statuses
    status = ("time_limit: solver dual bound returned (sound, possibly loose; never the incumbent)"
              if limited else "optimal")
    exact = exact_encoding and not limited
    info = {"solver": "highs", "tolerance": verifier.tolerance, "encoding": "exact" if exact_encoding else "relaxed",
            "time_limit": verifier.time_limit}
    return StepResult(box, elapsed, status, exact, info)
