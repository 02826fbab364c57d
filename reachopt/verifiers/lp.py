"""``lp``: the joint linear program of the one-step closed loop (Reach-LP style, over the whole graph).

Every ReLU gets the triangle relaxation and every other primitive at least CROWN's relaxation planes
(plus more candidate planes and every node's box), all over CROWN's intermediate bounds, so the LP box
is never looser than CROWN's. The ``2n`` objectives (min and max of each output) of every partition
cell are ``K`` independent copies in ONE cvxpy problem, built once per reach with parameters and
solved once per step.

Soundness: the box is NOT the solver's primal optimum (a maximisation stopped short is a *lower* estimate of the
maximum). Each side is a safe dual bound ([reachopt.solvers.safe_bounds][]): weak duality from the solver's
dual point, whatever its accuracy, with the dual residual bounded on the node boxes and the float64 rounding
bounded explicitly; then intersected with CROWN's box. The primal value is kept as a diagnostic (the gap is
reported in ``info["bounds"]``). A solver that stops on an iteration limit or inaccurately still gives a sound
(looser) box and says so in its status; an infeasible LP or a solver failure raises
[`SolverError`][reachopt.errors.SolverError].
"""

from __future__ import annotations

import time
from typing import Any, ClassVar

import numpy as np
import torch

from ..bounds.crown import crown_bounds
from ..reach.interface import AbstractVerifier, Capabilities, StepResult
from ..sets import Box
from ..solvers.provenance import SAFE_DUAL, bounds_info, combine_bounds

__all__ = ["LP", "SafeSolve", "as_batch", "crown_node_bounds", "objective_rows", "safe_solve"]

_SOLVERS = ("clarabel", "highs")
_LP_OPTIONS = {
    "clarabel": {"tol_gap_abs": 1e-9, "tol_gap_rel": 1e-9, "tol_feas": 1e-9},
    "highs": {"primal_feasibility_tolerance": 1e-9, "dual_feasibility_tolerance": 1e-9},
}


def crown_node_bounds(graph, lower: torch.Tensor, upper: torch.Tensor) -> tuple[tuple, list]:
    """CROWN output bounds and per-node bounds (float64, detached) over a batch of boxes ``[B, n]``."""
    with torch.no_grad():
        out, nodes = crown_bounds(graph, lower.detach().double(), upper.detach().double(), return_all=True)
    return out, nodes


def objective_rows(batch: int, m: int) -> torch.Tensor:
    """Objective rows ``[batch * 2m, m]``: per cell ``+e_i`` (min gives a lower bound), then ``-e_i``."""
    eye = torch.eye(m, dtype=torch.float64)
    return torch.cat([eye, -eye]).repeat(batch, 1)


def as_batch(box: Box) -> tuple[torch.Tensor, torch.Tensor]:
    """``(lower, upper)`` as ``[B, n]`` float64."""
    lo, up = box.lower.detach().double(), box.upper.detach().double()
    if lo.dim() == 1:
        lo, up = lo.unsqueeze(0), up.unsqueeze(0)
    return lo, up


class SafeSolve:
    """One solve of a ``K``-copy minimisation with its safe dual bounds (all arrays ``[K]``).

    Attributes:
        bound: rigorous lower bound of each copy's minimum (``-inf`` where none could be established).
        primal: the solver's primal objective per copy (a diagnostic; ``nan`` without a primal).
        correction: dual objective minus safe bound (residual correction plus rounding margin).
        status: the solver outcome (``"optimal"``, ``"iteration_limit"``, ...); solution: the
            [`DualSolution`][reachopt.solvers.dual_solve.DualSolution].
        safe_seconds: time to read the box and evaluate the bounds.
    """

    def __init__(self, bound, primal, correction, status, solution, safe_seconds) -> None:
        self.bound, self.primal, self.correction = bound, primal, correction
        self.status, self.solution, self.safe_seconds = status, solution, safe_seconds


def safe_solve(problem, copies: int, solver: str, options: dict[str, Any], what: str = "LP",
               groups_cache: dict | None = None) -> SafeSolve:
    """Solve ``problem`` (variables ``[copies, size]``, independent copies) and bound every copy's minimum safely.

    ``groups_cache`` (a dict kept by the caller) holds the column -> copy map and the matrix's sparsity between
    solves of the same problem.

    Raises:
        SolverError: the solver failed, returned no dual point, or found the problem infeasible.
    """
    from ..solvers.dual_solve import solve_with_duals
    from ..solvers.safe_bounds import copy_groups, safe_bound

    cache = {} if groups_cache is None else groups_cache
    sol = solve_with_duals(problem, solver, options, what, cache.setdefault("pattern", {}))
    start = time.perf_counter()
    groups = None
    if copies > 1:
        if cache.get("param_prob") is not sol.param_prob:
            cache.update(param_prob=sol.param_prob, groups=copy_groups(sol.param_prob, copies))
        groups = cache["groups"]
    sb = safe_bound(sol.data, sol.z, groups, copies)
    safe_seconds = time.perf_counter() - start + sol.extra.get("box_seconds", 0.0)
    if sol.x is None:
        primal = np.full(copies, np.nan)
    else:
        cols = np.zeros(sol.x.shape[0], dtype=np.int64) if groups is None else groups
        primal = np.bincount(cols, weights=sol.data.c * sol.x, minlength=copies)[:copies] + sol.data.offset
    return SafeSolve(sb.bound, primal, sb.correction, sol.status, sol, safe_seconds)


def lp_status(status: str, dual_valid: bool, fallbacks: int) -> str:
    """The step status: ``"optimal"``, or what the solver did and that the bound is still the safe one."""
    if status == "optimal" and dual_valid and not fallbacks:
        return "optimal"
    parts = [] if status == "optimal" else [f"{status}: safe dual bound from the solver's last dual point (sound)"]
    if not dual_valid:
        parts.append("solver returned no valid dual: bounds from the node boxes only")
    if fallbacks:
        parts.append(f"{fallbacks} side(s) kept CROWN's bound (no finite safe bound)")
    return "; ".join(parts)


class LP(AbstractVerifier):
    """Joint LP relaxation of the one-step loop over CROWN intermediate bounds (sound, ``LP ⊆ CROWN``).

    Every side of the box is a safe dual bound, rigorous whatever the solver's accuracy (see
    [reachopt.solvers.safe_bounds][]); ``info["bounds"]`` records, per side, whether the safe bound or CROWN's
    was kept, with the largest residual correction and primal-dual gap; ``info["primal"]`` holds the solver's
    primal objective of every copy (``[B, 2m]``: per cell ``min x_i`` then ``min -x_i``), a diagnostic only.

    Args:
        solver: ``"clarabel"`` (default) or ``"highs"``.
        solver_options: extra options passed to the solver through cvxpy (e.g. looser tolerances or an
            iteration limit: the box stays sound, only looser).
    """

    name: ClassVar[str] = "lp"
    capabilities: ClassVar[Capabilities] = Capabilities(solver="clarabel|highs")

    def __init__(self, solver: str = "clarabel", solver_options: dict[str, Any] | None = None) -> None:
        if solver not in _SOLVERS:
            raise ValueError(f"unknown LP solver {solver!r}; choose one of {sorted(_SOLVERS)}")
        self.solver = solver
        self.solver_options = {**_LP_OPTIONS[solver], **(solver_options or {})}

    def stepper(self, loop, dtype, device):
        self.check(loop, None)
        graph = loop.graph.materialize(torch.float64)
        shape = loop.graph.output_shape
        problems: dict[int, tuple] = {}

        def step(box: Box) -> StepResult:
            start = time.perf_counter()
            lo, up = as_batch(box)
            crown_out, nodes = crown_node_bounds(graph, lo, up)
            batch, m = lo.shape[0], graph.nodes[graph.output].size
            if batch not in problems:
                problems[batch] = (*_build(graph, batch, m), {})
            problem, model, groups = problems[batch]
            k = 2 * m
            model.set_bounds([None if b is None else (b[0].repeat_interleave(k, 0), b[1].repeat_interleave(k, 0))
                              for b in nodes])
            res = safe_solve(problem, batch * k, self.solver, self.solver_options, groups_cache=groups)
            values = res.bound.reshape(batch, k)
            sources = np.full(values.shape, SAFE_DUAL, dtype=object)
            out, sides = combine_bounds(values, sources, crown_out, box, shape)
            fallbacks = int(np.isinf(values).sum())
            info = {"solver": self.solver, "solver_status": res.solution.solver_status, "copies": batch * k,
                    "primal": res.primal.reshape(batch, k).tolist(),  # diagnostic: the solver's primal objectives
                    "bounds": bounds_info(sides, res.correction, res.primal - res.bound,
                                          res.safe_seconds, res.solution.solve_seconds,
                                          compile_seconds=res.solution.compile_seconds)}
            status = lp_status(res.status, res.solution.dual_valid, fallbacks)
            return StepResult(out, time.perf_counter() - start, status, False, info)

        return step

    def _bounds(self, loop, box):
        return self.stepper(loop, box.dtype, box.device)(box)

    def __repr__(self) -> str:
        return f"LP(solver={self.solver!r})"


def _build(graph, batch: int, m: int):
    import cvxpy as cp

    from ..solvers.encode_cvxpy import CvxpyModel

    rows = objective_rows(batch, m)
    model = CvxpyModel(graph, "cvxpy-lp", copies=rows.shape[0])
    c = cp.Parameter(tuple(rows.shape), name="objective")
    c.value = rows.numpy()
    objective = cp.Minimize(cp.sum(cp.multiply(c, model.vars[graph.output])))
    return cp.Problem(objective, model.constraints), model
