"""``sdp``: Reach-SDP (Hu, Fazlyab, Morari, Pappas 2020) for linear plants with ReLU controllers.

The one-step loop of a linear plant and a ReLU network (clamps are rewritten as
``clamp(x) = x + relu(lo - x) - relu(x - hi)``) is affine in ``w = (x, z)``, the state and every ReLU
output. The quadratic constraints of Reach-SDP are written on the moment matrix ``P = [w; 1][w; 1]^T``,
relaxed to ``P >= 0`` with ``P[-1, -1] = 1`` (the primal of the S-procedure SDP):

* input box: ``(x_i - l_i)(u_i - x_i) >= 0`` and the products of every pair of box facets;
* each ReLU ``z = max(v, 0)``: ``z >= 0``, ``z >= v``, ``z^2 = z v`` and, from CROWN's pre-activation
  bounds, ``l <= v <= u`` with the triangle cut and its products with ``z`` and ``z - v``;
* every entry ``P_ij`` within the interval product of the bounds of ``w_i`` and ``w_j`` (valid for the true
  ``P``; these give every variable the box that safe bounds need).

The LP's constraints (node boxes, clamp planes) are added as well, so ``sdp ⊆ lp`` up to tolerance.
Each of the ``2n`` bounds (min/max of each state) is one SDP solve. The bound used is not the solver's value but
a safe dual bound ([reachopt.solvers.safe_bounds][]) whose PSD part is checked, not assumed
([reachopt.solvers.safe_psd][]): a rigorous eigenvalue bound of the dual matrix, and where it is negative its
cost over the trace of ``P``. A side whose check cannot be completed (non-finite data, a failed eigenvalue bound)
keeps CROWN's bound, and the status says so; every box is intersected with CROWN's.

Rounding: the rows that write each node as a linear function of ``w_hat`` are float64 products, so each row carries
an entrywise bound of its rounding (dot-product error bounds, [reachopt.primitives.rounding][]). Every constraint
is loosened by its rows' error over the box of ``w_hat`` (a quadratic one by the products' errors), so the exact
loop's point is feasible for the problem the solver sees, and each safe bound is lowered by the output rows' error.
"""

from __future__ import annotations

import time
from typing import Any, ClassVar

import numpy as np
import torch

from ..primitives.rounding import UNDERFLOW, UNIT_ROUNDOFF, gamma
from ..reach.interface import AbstractVerifier, Capabilities, StepResult
from ..sets import Box
from ..solvers.provenance import SAFE_DUAL, bounds_info, combine_bounds
from .lp import as_batch, crown_node_bounds

__all__ = ["SDP"]

_SOLVERS = {"clarabel": {}, "scs": {"eps": 1e-7, "max_iters": 200000}}
_PLANT_OPS = frozenset({"relu", "clamp"})
_U = UNIT_ROUNDOFF


class SDP(AbstractVerifier):
    """Reach-SDP box bounds for linear plants with ReLU (and clamp) controllers, from checked dual points.

    Args:
        solver: ``"clarabel"`` (default) or ``"scs"``.
        solver_options: extra options for the solver through cvxpy.
    """

    name: ClassVar[str] = "sdp"
    capabilities: ClassVar[Capabilities] = Capabilities(needs_linear_plant=True, primitives=_PLANT_OPS,
                                                        solver="clarabel|scs")

    def __init__(self, solver: str = "clarabel", solver_options: dict[str, Any] | None = None) -> None:
        if solver not in _SOLVERS:
            raise ValueError(f"unknown SDP solver {solver!r}; choose one of {sorted(_SOLVERS)}")
        self.solver = solver
        self.solver_options = {**_SOLVERS[solver], **(solver_options or {})}

    def accepts(self, loop, box):
        ops = set(loop.graph.op_counts()) - {"input", "affine"}
        other = sorted(ops - _PLANT_OPS)
        if other:
            return (f"Reach-SDP needs a linear plant with a ReLU controller (affine, relu, clamp only); "
                    f"the loop's graph holds {other}")
        return None

    def stepper(self, loop, dtype, device):
        self.check(loop, None)
        graph = loop.graph.materialize(torch.float64)
        shape = loop.graph.output_shape

        def step(box: Box) -> StepResult:
            start = time.perf_counter()
            lo, up = as_batch(box)
            crown_out, nodes = crown_node_bounds(graph, lo, up)
            cells = [self._cell(graph, [None if nb is None else (nb[0][b], nb[1][b]) for nb in nodes])
                     for b in range(lo.shape[0])]
            values = np.stack([c["bound"] for c in cells])
            sources = np.full(values.shape, SAFE_DUAL, dtype=object)
            out, sides = combine_bounds(values, sources, crown_out, box, shape)
            failed = int(sum(c["failed"] for c in cells))
            inaccurate = sorted({s for c in cells for s in c["statuses"]} - {"optimal"})
            parts = [f"{s}: safe dual bound from the solver's last dual point (sound)" for s in inaccurate]
            if failed:
                parts.append(f"dual check failed: {failed} side(s) kept CROWN's bound")
            info = {"solver": self.solver, "crown_fallbacks": failed,
                    "min_dual_eigenvalue": float(min(c["lambda"] for c in cells)),
                    "bounds": bounds_info(sides, np.concatenate([c["correction"] for c in cells]),
                                          np.concatenate([c["gap"] for c in cells]),
                                          sum(c["safe_seconds"] for c in cells),
                                          sum(c["solve_seconds"] for c in cells))}
            return StepResult(out, time.perf_counter() - start, "; ".join(parts) or "optimal", False, info)

        return step

    def _cell(self, graph, bounds: list) -> dict[str, Any]:
        import cvxpy as cp

        lift = _Lift(graph, bounds)
        c = cp.Parameter(graph.nodes[graph.output].size)
        problem = cp.Problem(cp.Minimize(c @ (lift.output_rows @ lift.w)), lift.constraints)
        m = graph.nodes[graph.output].size
        out: dict[str, Any] = {"bound": [], "correction": [], "gap": [], "statuses": set(), "failed": 0,
                               "lambda": np.inf, "safe_seconds": 0.0, "solve_seconds": 0.0}
        for k, row in enumerate(np.concatenate([np.eye(m), -np.eye(m)])):
            c.value = row
            bound, correction, gap, lam, sol, safe_seconds = _safe_sdp_solve(problem, self.solver,
                                                                            self.solver_options)
            bound = float(np.nextafter(bound - lift.output_error[k % m], -np.inf))  # the output rows' rounding
            out["bound"].append(bound)
            out["correction"].append(correction)
            out["gap"].append(gap)
            out["statuses"].add(sol.status)
            out["failed"] += int(not np.isfinite(bound))
            out["lambda"] = min(out["lambda"], lam)
            out["safe_seconds"] += safe_seconds
            out["solve_seconds"] += sol.solve_seconds
        for key in ("bound", "correction", "gap"):
            out[key] = np.array(out[key], dtype=np.float64)
        return out

    def _bounds(self, loop, box):
        return self.stepper(loop, box.dtype, box.device)(box)

    def __repr__(self) -> str:
        return f"SDP(solver={self.solver!r})"


def _safe_sdp_solve(problem, solver: str, options: dict[str, Any]):
    """``(safe bound, correction, primal gap, min dual eigenvalue bound, DualSolution, safe seconds)``."""
    from ..solvers.dual_solve import solve_with_duals
    from ..solvers.safe_bounds import dual_point, safe_bound
    from ..solvers.safe_psd import psd_term

    sol = solve_with_duals(problem, solver, options, "SDP")
    start = time.perf_counter()
    z = dual_point(sol.data, sol.z)
    extra, lams = psd_term(sol.data, z, sol.psd_triangle)
    sb = safe_bound(sol.data, z, extra=np.array([extra]))
    bound = float(sb.bound[0])
    primal = float(sol.data.c @ sol.x) + sol.data.offset if sol.x is not None else np.nan
    seconds = time.perf_counter() - start + sol.extra.get("box_seconds", 0.0)
    lam = min(lams) if lams else 0.0
    return bound, float(sb.dual_objective[0]) - bound, primal - bound, lam, sol, seconds


class _Lift:
    """Every node as rows over ``w_hat = (x, z, 1)`` (with a bound of their rounding) and the constraints on the
    moment matrix ``P``, loosened by that rounding (see the module docstring).

    Stable ReLUs (pre-activation bounds of one sign) are substituted (``z = 0`` or ``z = v``); only
    unstable ones add a coordinate, which keeps the SDP small and strictly feasible.
    """

    def __init__(self, graph, bounds: list) -> None:
        import cvxpy as cp

        self.graph, self.bounds = graph, [None if b is None else (_np(b[0]), _np(b[1])) for b in bounds]
        n = graph.nodes[0].size
        count = sum(nd.size * (2 if nd.op == "clamp" else 1) for nd in graph.nodes if nd.op in _PLANT_OPS)
        self.dim = n + count + 1
        self.next = n
        self.linear: list[tuple[np.ndarray, np.ndarray]] = []  # rows r (and their rounding) with r @ w_hat >= 0
        self.quadratic: list[tuple] = []  # (a, b, error of a, error of b, kind): a @ P @ b >= 0 or == 0
        rows: list[np.ndarray | None] = [None] * len(graph.nodes)
        self.rows, self.errs = rows, [None] * len(graph.nodes)
        rows[0], self.errs[0] = np.eye(n, self.dim), np.zeros((n, self.dim))
        self.coord_lo, self.coord_up = np.ones(self.dim), np.ones(self.dim)  # bounds of w_hat (last: 1)
        self.coord_lo[:n], self.coord_up[:n] = self.bounds[0]
        self._input_box(*self.bounds[0])
        for node in graph.nodes[1: graph.output + 1]:
            rows[node.index], self.errs[node.index] = getattr(self, "_" + node.op)(node)
            lo, up = self.bounds[node.index]
            err = self.errs[node.index]
            self._ge(rows[node.index] - self._const(lo), err + _U * np.abs(rows[node.index]) + _U * np.abs(lo)[:, None])
            self._ge(self._const(up) - rows[node.index], err + _U * np.abs(rows[node.index]) + _U * np.abs(up)[:, None])
        keep = [*range(self.next), self.dim - 1]
        self._build(cp, keep)

    def _build(self, cp, keep: list[int]) -> None:
        """The moment matrix and its constraints, each loosened by its rows' rounding (so that the true point
        ``w_hat`` of the exact loop is feasible: see the class docstring)."""
        size = len(keep)
        self.P = cp.Variable((size, size), symmetric=True)
        self.w = self.P[:, -1]
        self.output_rows = self.rows[self.graph.output][:, keep]
        mag = np.maximum(np.abs(self.coord_lo), np.abs(self.coord_up))[keep]
        self.output_error = _slack(self.errs[self.graph.output][:, keep] @ mag)
        p_lo, p_up = _product_bounds(self.coord_lo[keep], self.coord_up[keep])
        self.constraints: list[Any] = [self.P >> 0, self.P[-1, -1] == 1, self.P >= p_lo, self.P <= p_up]
        ge = np.concatenate([r[:, keep] for r, _ in self.linear])
        ge_err = np.concatenate([e[:, keep] for _, e in self.linear])
        self.constraints.append(ge @ self.w >= -_slack(ge_err @ mag))
        for a, b, ea, eb, kind in self.quadratic:
            am, bm, eam, ebm = np.abs(a[keep]) @ mag, np.abs(b[keep]) @ mag, ea[keep] @ mag, eb[keep] @ mag
            exact_rows = kind == "eq" and eam == 0 and ebm == 0  # unit rows: products of coefficients are exact
            eps = 0.0 if exact_rows else float(_slack(am * ebm + eam * bm + eam * ebm + 2 * _U * am * bm))
            expr = a[keep] @ self.P @ b[keep]
            self.constraints += [expr >= -eps] if kind == "ge" else ([expr == 0] if eps == 0 else [expr <= eps,
                                                                                                    expr >= -eps])

    def _ge(self, rows: np.ndarray, err: np.ndarray) -> None:
        self.linear.append((np.atleast_2d(rows), np.atleast_2d(err)))

    def _const(self, value: np.ndarray) -> np.ndarray:
        rows = np.zeros((np.size(value), self.dim))
        rows[:, -1] = value
        return rows

    def _input_box(self, lo: np.ndarray, up: np.ndarray) -> None:
        facets = np.concatenate([self.rows[0] - self._const(lo), self._const(up) - self.rows[0]])
        zero = np.zeros(self.dim)
        self._ge(facets, np.zeros_like(facets))  # exact: unit rows minus a constant
        for p in range(len(facets)):
            for q in range(p, len(facets)):
                self.quadratic.append((facets[p], facets[q], zero, zero, "ge"))

    def _affine(self, node) -> tuple[np.ndarray, np.ndarray]:
        rows = self._const(_np(node.bias)) if node.bias is not None else np.zeros((node.size, self.dim))
        err = np.zeros_like(rows)
        for i, w in zip(node.inputs, node.weights, strict=True):
            w = _np(w)
            rows = rows + w @ self.rows[i]
            err = err + np.abs(w) @ self.errs[i] + gamma(w.shape[1] + len(node.inputs) + 1) * (
                np.abs(w) @ np.abs(self.rows[i]) + np.abs(rows))
        return rows, err

    def _neurons(self, pre: np.ndarray, err: np.ndarray, lo: np.ndarray, up: np.ndarray) -> tuple[np.ndarray, ...]:
        """Rows of ``z = max(pre @ w_hat, 0)`` and their rounding, with the Reach-SDP constraints of the unstable
        neurons."""
        z, z_err = np.zeros_like(pre), np.zeros_like(pre)
        for j in range(pre.shape[0]):
            if lo[j] >= 0:
                z[j], z_err[j] = pre[j], err[j]
                continue
            if up[j] <= 0:
                continue
            z[j, self.next] = 1.0
            self.coord_lo[self.next], self.coord_up[self.next] = 0.0, up[j]
            self.next += 1
            k = up[j] / (up[j] - lo[j])
            slack = k * pre[j] - z[j]
            slack[-1] -= k * lo[j]  # triangle: k (v - l) - z >= 0
            e_gap = err[j] + _U * np.abs(z[j] - pre[j])
            # k and its products round: 4u |k| (|v| + |l|) covers them and the exact chord's slope
            e_slack = abs(k) * err[j] + 4 * _U * abs(k) * np.abs(pre[j]) + _U * np.abs(slack)
            e_slack[-1] += 4 * _U * abs(k * lo[j])
            zero = np.zeros(self.dim)
            self._ge(np.stack([z[j], z[j] - pre[j], slack]), np.stack([zero, e_gap, e_slack]))
            self.quadratic += [(z[j], z[j] - pre[j], zero, e_gap, "eq"), (z[j], slack, zero, e_slack, "ge"),
                               (z[j] - pre[j], slack, e_gap, e_slack, "ge")]
        return z, z_err

    def _relu(self, node) -> tuple[np.ndarray, np.ndarray]:
        lo, up = self.bounds[node.inputs[0]]
        return self._neurons(self.rows[node.inputs[0]], self.errs[node.inputs[0]], lo, up)

    def _clamp(self, node) -> tuple[np.ndarray, np.ndarray]:
        from ..primitives.clamp import effective_limits
        from ..solvers.encode_cvxpy import _planes

        i = node.inputs[0]
        lo_t, up_t = (torch.as_tensor(v) for v in self.bounds[i])
        c_lo, c_hi = (_np(v) for v in effective_limits(node.params, lo_t, up_t))
        x, ex = self.rows[i], self.errs[i]
        lo, up = self.bounds[i]
        d_lo, d_hi = self._const(c_lo) - x, x - self._const(c_hi)
        r_lo, e_lo = self._neurons(d_lo, ex + _U * np.abs(d_lo), c_lo - up, c_lo - lo)
        r_hi, e_hi = self._neurons(d_hi, ex + _U * np.abs(d_hi), lo - c_hi, up - c_hi)
        y = x + r_lo - r_hi
        ey = ex + e_lo + e_hi + 2 * _U * (np.abs(x) + np.abs(r_lo) + np.abs(r_hi))
        rel = node.primitive.relax(lo_t, up_t, node.params)
        k_l, b_l, k_u, b_u = (_np(v) for v in _planes(node, lo_t, up_t, rel))
        for s in range(k_l.shape[-1]):  # the LP's clamp planes
            for k, b, sign in ((k_l[:, s:s + 1], b_l[:, s], 1.0), (k_u[:, s:s + 1], b_u[:, s], -1.0)):
                row = sign * (y - k * x - self._const(b))
                self._ge(row, ey + np.abs(k) * ex + 3 * _U * (np.abs(y) + np.abs(k * x) + np.abs(self._const(b))))
        return y, ey


def _slack(v):
    """A computed error bound made safe: doubled (its own rounding) plus the smallest float, rounded up."""
    return np.nextafter(2.0 * v + UNDERFLOW, np.inf)


def _product_bounds(lo: np.ndarray, up: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Bounds of ``w_i w_j`` for ``w`` in the box ``[lo, up]``, rounded outward (each product rounds once)."""
    corners = np.stack([np.multiply.outer(a, b) for a in (lo, up) for b in (lo, up)])
    return np.nextafter(corners.min(0), -np.inf), np.nextafter(corners.max(0), np.inf)


def _np(t: torch.Tensor) -> np.ndarray:
    return t.detach().to(torch.float64).cpu().numpy()
