"""Rigorous MILP bounds: the solver's answer re-proved by a branch and bound with a safe dual bound at every node.

HiGHS's MILP dual bound is computed with its feasibility and optimality tolerances (and presolve, cuts, ...), so
it is not a proof. [`safe_branch_and_bound`][reachopt.solvers.safe_milp.safe_branch_and_bound] takes it as a
*target* and proves a bound on its own: a best-first branch and bound over the binaries of the same compiled MILP
(the same data HiGHS solved), each node's LP relaxation solved by HiGHS and bounded by
[`safe_bound`][reachopt.solvers.safe_bounds.safe_bound] on the node's box (binaries fixed to 0 or 1 by the
branching). A node is settled when its safe bound reaches the target, when its LP optimum is integral (the bound
is valid for the whole node either way) or when it is *proved* infeasible by a Farkas ray checked with the same
safe arithmetic ([`proves_infeasible`][reachopt.solvers.safe_bounds.proves_infeasible]). The proved bound is the
smallest bound over settled and still open nodes: rigorous whether or not the tree closes, and equal to the
target (up to rounding) when it does. A child's bound is never below its parent's (its feasible set is smaller).

**Constants.** No absolute constant enters a proof: a node is settled by comparing rigorous bounds (``bound >=
target``), by a Farkas check, or because its LP optimum looks integral, and in every case the node's own safe bound
(valid for the node's whole box) is what is kept. ``_INTEGRAL`` (``1e-7``) and the ``1e-9`` floor of the pseudo-cost
scores only steer the branching; they are absolute on purpose, since they measure binaries, whose box is ``[0, 1]``
whatever the problem's scale.
"""

from __future__ import annotations

import heapq
import math
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from .highs_setup import prepare_highs
from .safe_bounds import ConicData, proves_infeasible, safe_bound

__all__ = ["MilpBound", "safe_branch_and_bound"]

_INTEGRAL = 1e-7  # a binary within this of 0 or 1 in the LP optimum counts as integral (for branching only)
_NODE_OPTIONS = {"output_flag": False, "presolve": "off", "primal_feasibility_tolerance": 1e-9,
                 "dual_feasibility_tolerance": 1e-9}


@dataclass
class MilpBound:
    """A proved lower bound of a MILP minimum.

    Attributes:
        bound: the rigorous lower bound (``+inf``: every node proved infeasible).
        closed: every node reached the target (or was settled integral/infeasible): the bound is the target's.
        nodes: LP relaxations solved; root: the root relaxation's safe bound.
        max_correction: the largest gap between a node's LP value and its safe bound (what rigour cost).
        seconds: wall time.
    """

    bound: float
    closed: bool
    nodes: int
    root: float
    max_correction: float
    seconds: float


class _NodeLP:
    """The LP relaxation of the compiled MILP in HiGHS; ``solve`` re-bounds the binaries and re-solves warm."""

    def __init__(self, cd: ConicData, options: dict[str, Any] | None) -> None:
        import highspy

        if cd.psd:
            raise ValueError("a MILP with PSD blocks is not supported")
        prepare_highs()
        self.hp = highspy
        self.h = highspy.Highs()
        for key, value in {**_NODE_OPTIONS, **(options or {})}.items():
            self.h.setOptionValue(key, value)
        a = cd.a[: cd.n_linear].tocsc()
        inf = highspy.kHighsInf
        row_lo = np.concatenate([cd.b[: cd.n_zero], np.full(cd.n_nonneg, -inf)])
        lp = highspy.HighsLp()
        lp.num_col_, lp.num_row_ = a.shape[1], a.shape[0]
        lp.col_cost_ = cd.c
        lp.col_lower_ = np.where(np.isfinite(cd.lower), cd.lower, -inf)
        lp.col_upper_ = np.where(np.isfinite(cd.upper), cd.upper, inf)
        lp.row_lower_, lp.row_upper_ = row_lo, cd.b[: cd.n_linear]
        lp.a_matrix_.format_ = highspy.MatrixFormat.kColwise
        lp.a_matrix_.start_, lp.a_matrix_.index_, lp.a_matrix_.value_ = a.indptr, a.indices, a.data
        self.h.passModel(lp)
        self.idx = cd.boolean.astype(np.int32)

    def solve(self, lower: np.ndarray, upper: np.ndarray) -> tuple[str, np.ndarray | None, np.ndarray | None]:
        """``(outcome, x, z)``: outcome ``"optimal"``, ``"infeasible"`` (z: a dual ray) or ``"other"``."""
        if self.idx.size:
            self.h.changeColsBounds(int(self.idx.size), self.idx, lower[self.idx], upper[self.idx])
        self.h.run()
        status = self.h.getModelStatus()
        sol = self.h.getSolution()
        x = np.asarray(sol.col_value, dtype=np.float64) if sol.value_valid else None
        if status == self.hp.HighsModelStatus.kInfeasible:
            _, has_ray, ray = self.h.getDualRay()
            return "infeasible", None, np.asarray(ray, dtype=np.float64) if has_ray else None
        z = -np.asarray(sol.row_dual, dtype=np.float64) if sol.dual_valid else None
        return ("optimal" if status == self.hp.HighsModelStatus.kOptimal else "other"), x, z


def _pad(cd: ConicData, z: np.ndarray) -> np.ndarray:
    out = np.zeros(cd.a.shape[0])
    out[: z.shape[0]] = z
    return out


class _Tree:
    """State of one branch and bound: the node LP, the base box, counters."""

    def __init__(self, cd: ConicData, options: dict[str, Any] | None) -> None:
        self.cd, self.lp = cd, _NodeLP(cd, options)
        self.nodes, self.max_correction = 0, 0.0
        n = cd.c.shape[0]
        self.gain_sum = (np.zeros(n), np.zeros(n))
        self.gain_count = (np.zeros(n, dtype=np.int64), np.zeros(n, dtype=np.int64))

    def box(self, fixed: tuple[tuple[int, int], ...]) -> tuple[np.ndarray, np.ndarray]:
        lo, up = self.cd.lower.copy(), self.cd.upper.copy()
        for j, v in fixed:
            lo[j] = up[j] = float(v)
        return lo, up

    def evaluate(self, fixed: tuple[tuple[int, int], ...]) -> tuple[float, np.ndarray | None]:
        """A rigorous bound of the node (``+inf``: proved infeasible; ``-inf``: none) and its LP primal."""
        self.nodes += 1
        lo, up = self.box(fixed)
        outcome, x, z = self.lp.solve(lo, up)
        node = self.cd.with_box(lo, up)
        if outcome == "infeasible":
            return (math.inf if z is not None and proves_infeasible(node, _pad(node, z)) else -math.inf), None
        if z is None:
            return -math.inf, x
        bound = float(safe_bound(node, _pad(node, z)).bound[0])
        if x is not None and math.isfinite(bound):  # what the safe bound gives up against the node's LP value
            self.max_correction = max(self.max_correction, float(node.c @ x) + node.offset - bound)
        return bound, x

    def branch_on(self, x: np.ndarray | None, fixed: tuple[tuple[int, int], ...]) -> tuple[int, float] | None:
        """The free binary to branch on and its LP value (``None``: the LP optimum is integral, or every binary
        is fixed). Pseudo-costs (bound gain per unit change, learned from the children evaluated so far) pick it
        among the fractional ones, with the product rule."""
        taken = {j for j, _ in fixed}
        free = np.array([j for j in self.cd.boolean if int(j) not in taken], dtype=np.int64)
        if free.size == 0:
            return None
        if x is None:
            return int(free[0]), 0.5
        xf = np.clip(x[free], 0.0, 1.0)
        frac = np.minimum(xf, 1.0 - xf)
        cand = frac > _INTEGRAL
        if not cand.any():
            return None
        down, up = self.pseudo_cost(free)
        score = np.maximum(xf * down, 1e-9) * np.maximum((1.0 - xf) * up, 1e-9)
        best = int(np.argmax(np.where(cand, score, -1.0)))
        return int(free[best]), float(xf[best])

    def pseudo_cost(self, cols: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Average bound gain per unit change of each column, down and up (the mean over columns where unknown)."""
        out = []
        for v in (0, 1):
            sums, counts = self.gain_sum[v], self.gain_count[v]
            mean = float(sums.sum() / counts.sum()) if counts.sum() else 1.0
            out.append(np.where(counts[cols] > 0, sums[cols] / np.maximum(counts[cols], 1), mean))
        return out[0], out[1]

    def learn(self, j: int, v: int, value: float, parent: float, child: float) -> None:
        """Record a child's bound gain over its parent for the pseudo-costs."""
        change = value if v == 0 else 1.0 - value
        if change > _INTEGRAL and math.isfinite(parent) and math.isfinite(child):
            self.gain_sum[v][j] += max(child - parent, 0.0) / change
            self.gain_count[v][j] += 1


def safe_branch_and_bound(cd: ConicData, target: float, max_nodes: int = 10_000, time_limit: float | None = None,
                          options: dict[str, Any] | None = None) -> MilpBound:
    """Prove a lower bound of ``min c^T x + d`` over the MILP ``cd`` (binaries ``cd.boolean``), aiming at ``target``.

    Stops at ``max_nodes`` LP solves or ``time_limit`` seconds; the bound is rigorous either way (the smallest
    bound of the nodes left open), ``closed`` says whether the tree was finished.
    """
    start = time.perf_counter()
    tree = _Tree(cd, options)
    root, x = tree.evaluate(())
    settled: list[float] = []
    heap: list[tuple[float, int, tuple, tuple]] = []

    def settle_or_split(bound: float, x, fixed: tuple) -> None:
        pick = None if bound >= target else tree.branch_on(x, fixed)
        if pick is None:
            settled.append(bound)
            return
        j, value = pick
        for v in (0, 1):
            heapq.heappush(heap, (bound, tree.nodes * 2 + v, (*fixed, (j, v)), (j, v, value)))

    settle_or_split(root, x, ())
    while heap and tree.nodes < max_nodes:
        if time_limit is not None and time.perf_counter() - start > time_limit:
            break
        parent, _, fixed, (j, v, value) = heapq.heappop(heap)
        bound, x = tree.evaluate(fixed)
        tree.learn(j, v, value, parent, bound)
        settle_or_split(max(bound, parent), x, fixed)
    bounds = settled + [b for b, _, _, _ in heap]
    proved = min(bounds) if bounds else math.inf
    return MilpBound(proved, not heap, tree.nodes, root, tree.max_correction, time.perf_counter() - start)
