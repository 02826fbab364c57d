"""``lp``: the joint linear program of the one-step closed loop (Reach-LP style, over the whole graph).

Every ReLU gets the triangle relaxation and every other primitive at least CROWN's relaxation planes
(plus more candidate planes and every node's box), all over CROWN's intermediate bounds, so the LP box
is never looser than CROWN's. The ``2n`` objectives (min and max of each output) of every partition
cell are ``K`` independent copies in ONE cvxpy problem, built once per reach with parameters and
solved once per step.

Soundness and tolerance: the LP optimum is an outer bound; a numerical solver returns it to within its
tolerances, so each bound is widened by ``tolerance * (1 + |bound|)`` (default ``1e-7``, solver
tolerances ``1e-9``) and intersected with the CROWN box (also sound).
"""

from __future__ import annotations

import time
from typing import Any, ClassVar

import torch

from ..bounds.crown import crown_bounds
from ..errors import SolverError
from ..reach.interface import AbstractVerifier, Capabilities, StepResult
from ..sets import Box
from .quiet import silence_highs_banner

__all__ = ["LP", "crown_node_bounds", "finish_box", "objective_rows"]

_SOLVERS = {"clarabel": "CLARABEL", "highs": "HIGHS"}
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


def finish_box(values: torch.Tensor, crown_out: tuple, tolerance: float, like: Box, shape) -> Box:
    """Box from minimised objective ``values [B, 2m]``: widened by the tolerance, inside CROWN's box."""
    m = values.shape[1] // 2
    lo, up = values[:, :m], -values[:, m:]
    lo = lo - tolerance * (1 + lo.abs())
    up = up + tolerance * (1 + up.abs())
    lo = torch.maximum(lo, crown_out[0])
    up = torch.minimum(up, crown_out[1])
    up = torch.maximum(up, lo)  # rounding can cross only within the tolerance
    lo = lo.reshape(lo.shape[0], *shape).to(like.dtype).to(like.device)
    up = up.reshape(up.shape[0], *shape).to(like.dtype).to(like.device)
    if like.lower.dim() == 1:
        lo, up = lo[0], up[0]
    return Box(lo, up, validate=False)


def as_batch(box: Box) -> tuple[torch.Tensor, torch.Tensor]:
    """``(lower, upper)`` as ``[B, n]`` float64."""
    lo, up = box.lower.detach().double(), box.upper.detach().double()
    if lo.dim() == 1:
        lo, up = lo.unsqueeze(0), up.unsqueeze(0)
    return lo, up


class LP(AbstractVerifier):
    """Joint LP relaxation of the one-step loop over CROWN intermediate bounds (sound, ``LP ⊆ CROWN``).

    Args:
        solver: ``"clarabel"`` (default) or ``"highs"``.
        tolerance: relative/absolute widening of every bound for the solver's tolerance.
        solver_options: extra options passed to the solver through cvxpy.
    """

    name: ClassVar[str] = "lp"
    capabilities: ClassVar[Capabilities] = Capabilities(solver="clarabel|highs")

    def __init__(self, solver: str = "clarabel", tolerance: float = 1e-7,
                 solver_options: dict[str, Any] | None = None) -> None:
        if solver not in _SOLVERS:
            raise ValueError(f"unknown LP solver {solver!r}; choose one of {sorted(_SOLVERS)}")
        self.solver, self.tolerance = solver, float(tolerance)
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
                problems[batch] = _build(graph, batch, m)
            problem, model, rows = problems[batch]
            k = 2 * m
            model.set_bounds([None if b is None else (b[0].repeat_interleave(k, 0), b[1].repeat_interleave(k, 0))
                              for b in nodes])
            values = _solve(problem, model, rows, self.solver, self.solver_options).reshape(batch, k)
            out = finish_box(values, crown_out, self.tolerance, box, shape)
            info = {"solver": self.solver, "tolerance": self.tolerance, "copies": batch * k}
            return StepResult(out, time.perf_counter() - start, "optimal", False, info)

        return step

    def _bounds(self, loop, box):
        return self.stepper(loop, box.dtype, box.device)(box)

    def __repr__(self) -> str:
        return f"LP(solver={self.solver!r}, tolerance={self.tolerance})"


def _build(graph, batch: int, m: int):
    import cvxpy as cp

    from .encode_cvxpy import CvxpyModel

    rows = objective_rows(batch, m)
    model = CvxpyModel(graph, "cvxpy-lp", copies=rows.shape[0])
    c = cp.Parameter(tuple(rows.shape), name="objective")
    c.value = rows.numpy()
    objective = cp.Minimize(cp.sum(cp.multiply(c, model.vars[graph.output])))
    return cp.Problem(objective, model.constraints), model, rows


def _solve(problem, model, rows: torch.Tensor, solver: str, options: dict[str, Any]) -> torch.Tensor:
    """Solve and return each copy's objective value ``[K]``; [`SolverError`][reachopt.errors.SolverError] unless
    optimal."""
    import cvxpy as cp

    if solver == "highs":
        silence_highs_banner()
    try:
        problem.solve(solver=_SOLVERS[solver], **options)
    except cp.error.SolverError as exc:
        raise SolverError(f"LP solver {solver} failed: {exc}") from exc
    if problem.status != cp.OPTIMAL:
        raise SolverError(f"LP solver {solver} returned status {problem.status!r}; no sound bound "
                          "(an infeasible LP means inconsistent bounds or an empty box)")
    y = torch.as_tensor(model.vars[model.graph.output].value, dtype=torch.float64)
    return (rows * y).sum(-1)
