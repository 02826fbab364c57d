"""Solve a cvxpy problem through its compiled data and keep what safe bounds need: the data, the primal and the
dual vector in the solver's own row order, and a plain status.

[`solve_with_duals`][reachopt.solvers.dual_solve.solve_with_duals] compiles the problem once per call with
``problem.get_problem_data`` (cached by cvxpy for parametrised problems, so a re-solve with new parameter values
costs about a millisecond), hands the data to the solver with ``chain.solve_via_data`` and reads the raw result.
The dual is returned in cvxpy's cone convention (``A x + s = b``, ``z`` in the dual cone). A solver that stops on
an iteration or time limit, or reports an inaccurate solution, still returns its last dual point: a safe bound is
valid for every dual point, so such outcomes give sound (looser) bounds and the status says so.
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..errors import SolverError
from .highs_setup import prepare_highs
from .safe_bounds import ConicData

__all__ = ["SOLVER_NAMES", "DualSolution", "solve_with_duals"]

SOLVER_NAMES = {"clarabel": "CLARABEL", "highs": "HIGHS", "scs": "SCS"}
"""Solver names accepted here -> cvxpy's names."""

_CLARABEL = {"Solved": "optimal", "AlmostSolved": "inaccurate", "MaxIterations": "iteration_limit",
             "MaxTime": "time_limit", "InsufficientProgress": "inaccurate", "NumericalError": "numerical_error",
             "PrimalInfeasible": "infeasible", "AlmostPrimalInfeasible": "infeasible",
             "DualInfeasible": "unbounded", "AlmostDualInfeasible": "unbounded"}
_HIGHS = {"kOptimal": "optimal", "kIterationLimit": "iteration_limit", "kTimeLimit": "time_limit",
          "kInfeasible": "infeasible", "kUnbounded": "unbounded", "kUnboundedOrInfeasible": "infeasible",
          "kObjectiveBound": "iteration_limit", "kObjectiveTarget": "iteration_limit"}
_SCS = {1: "optimal", 2: "inaccurate", -2: "infeasible", -7: "infeasible", -1: "unbounded", -6: "unbounded",
        -4: "numerical_error", -3: "numerical_error"}
_NO_BOUND = ("infeasible", "unbounded")


@dataclass
class DualSolution:
    """A solve's data and raw result.

    Attributes:
        data: the compiled problem ([`ConicData`][reachopt.solvers.safe_bounds.ConicData]).
        x: primal vector (data columns), ``None`` if the solver returned none.
        z: dual vector (data rows, cvxpy's convention).
        status: ``"optimal"``, ``"inaccurate"``, ``"iteration_limit"``, ``"time_limit"`` or ``"numerical_error"``.
        solver_status: the solver's own status text.
        solve_seconds: time in the solver; compile_seconds: time in ``get_problem_data``.
        extra: ``box_seconds``, the time to read the column box (part of the safe bound's cost).
        param_prob: cvxpy's parametrised program (variable offsets).
        psd_triangle: ``"upper"`` or ``"lower"``: the solver's layout of PSD blocks (column-major, sqrt(2) scaled).
        dual_valid: whether the solver flagged its dual as valid (HiGHS); a zero dual is used otherwise.
    """

    data: ConicData
    x: np.ndarray | None
    z: np.ndarray
    status: str
    solver_status: str
    solve_seconds: float
    compile_seconds: float
    param_prob: Any = None
    psd_triangle: str = "upper"
    dual_valid: bool = True
    extra: dict[str, Any] = field(default_factory=dict)


def _clarabel(raw) -> tuple[np.ndarray | None, np.ndarray | None, str, str]:
    text = str(raw.status)
    x = None if raw.x is None else np.asarray(raw.x, dtype=np.float64)
    z = None if raw.z is None else np.asarray(raw.z, dtype=np.float64)
    return x, z, _CLARABEL.get(text, "numerical_error"), text


def _highs(raw, n_rows: int) -> tuple[np.ndarray | None, np.ndarray | None, str, str, bool]:
    text = str(raw["model_status"])
    sol = raw["solution"]
    x = np.asarray(sol.col_value, dtype=np.float64) if sol.value_valid else None
    valid = bool(sol.dual_valid) and len(sol.row_dual) == n_rows
    z = -np.asarray(sol.row_dual, dtype=np.float64) if valid else np.zeros(n_rows)
    return x, z, _HIGHS.get(text, "numerical_error"), text, valid


def _scs(raw) -> tuple[np.ndarray | None, np.ndarray | None, str, str]:
    info = raw["info"]
    code = info.get("status_val", info.get("statusVal"))
    x = None if raw.get("x") is None else np.asarray(raw["x"], dtype=np.float64)
    z = None if raw.get("y") is None else np.asarray(raw["y"], dtype=np.float64)
    return x, z, _SCS.get(code, "numerical_error"), str(info.get("status", code))


def solve_with_duals(problem, solver: str, options: dict[str, Any] | None = None, what: str = "LP",
                     pattern: dict | None = None) -> DualSolution:
    """Solve ``problem`` (a cvxpy minimisation) with ``solver`` and return its data, primal, dual and status.

    ``what`` names the problem in error messages (``"LP"``, ``"SDP"``); ``pattern`` is a dict kept between solves
    of the same problem (its matrix's [`sparsity`][reachopt.solvers.safe_bounds.sparsity]).

    Raises:
        SolverError: the solver raised, returned no dual point, or reported the problem infeasible or unbounded
            (for these relaxations that means inconsistent bounds or an empty box: no bound to give).
    """
    import cvxpy as cp

    if solver not in SOLVER_NAMES:
        raise ValueError(f"unknown solver {solver!r}; choose one of {sorted(SOLVER_NAMES)}")
    if solver == "highs":
        prepare_highs()
    start = time.perf_counter()
    try:
        data, chain, inverse = problem.get_problem_data(SOLVER_NAMES[solver])
    except cp.error.SolverError as exc:
        raise SolverError(f"{what} solver {solver} cannot take this problem: {exc}") from exc
    compiled = time.perf_counter()
    opts = dict(options or {})
    if solver == "highs":
        opts.setdefault("output_flag", False)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            raw = chain.solve_via_data(problem, data, False, False, opts)
    except (cp.error.SolverError, ValueError, TypeError) as exc:
        raise SolverError(f"{what} solver {solver} failed: {exc}") from exc
    solved = time.perf_counter()
    try:
        cd = ConicData.from_cvxpy(data, inverse, pattern)
    except ValueError as exc:
        raise SolverError(f"{what} has no sound bound: {exc} (inconsistent bounds or an empty box)") from exc
    boxed = time.perf_counter()
    valid = True
    if solver == "clarabel":
        x, z, status, text = _clarabel(raw)
    elif solver == "highs":
        x, z, status, text, valid = _highs(raw, cd.a.shape[0])
    else:
        x, z, status, text = _scs(raw)
    if status in _NO_BOUND:
        raise SolverError(f"{what} solver {solver} returned status {text!r} ({status}); no sound bound "
                          f"(an infeasible {what} means inconsistent bounds or an empty box)")
    if z is None or z.shape[0] != cd.a.shape[0]:
        raise SolverError(f"{what} solver {solver} returned no dual point (status {text!r}); no safe bound")
    triangle = getattr(getattr(chain.solver, "PSD_TRIANGLE_KIND", None), "value", "upper")
    return DualSolution(cd, x, z, status, text, solved - compiled, compiled - start, data["param_prob"], triangle,
                        valid, {"box_seconds": boxed - solved})
