"""Safe dual bounds: exact-arithmetic checks of the rounding margin and the box, perturbed duals, the PSD check,
and clear errors for bad solver outcomes."""

from __future__ import annotations

from fractions import Fraction
from pathlib import Path

import numpy as np
import pytest
import scipy.sparse as sp
import torch

import reachopt as ro
from reachopt.engine import get_verifier
from reachopt.errors import SolverError
from reachopt.io import load_controller
from reachopt.solvers.safe_bounds import ConicData, column_box, copy_groups, dual_point, safe_bound
from reachopt.solvers.safe_psd import lambda_min_lower, psd_term, svec_positions, unpack_svec
from reachopt.verifiers.lp import _build, crown_node_bounds, safe_solve

DATA = Path(__file__).parent / "data"


def nfl_di():
    policy = load_controller(DATA / "nfl_veripy" / "DoubleIntegrator", dtype=torch.float64)
    loop = ro.ClosedLoop(ro.systems.DoubleIntegrator(control_limits=(-1.0, 1.0)), policy).double()
    return loop, ro.Box([2.5, -0.25], [3.0, 0.25], dtype=torch.float64)


def _random_conic(rng: np.random.Generator, n_zero: int = 3, n_nonneg: int = 9, cols: int = 7) -> ConicData:
    """Random data over many magnitudes, with a box on every column (singleton rows, some with |a| != 1)."""
    rows = n_zero + n_nonneg
    dense = rng.standard_normal((rows, cols)) * 10.0 ** rng.integers(-6, 7, (rows, cols))
    dense[rng.random((rows, cols)) < 0.4] = 0.0
    dense[:, :2] = np.where(dense[:, :2] == 0.0, 1.5, dense[:, :2])  # no general row is a single bound
    b = rng.standard_normal(rows) * 10.0 ** rng.integers(-3, 4, rows)
    scale = np.where(rng.random(cols) < 0.5, 1.0, rng.uniform(0.1, 9.0, cols))
    box_rows = sp.vstack([sp.diags_array(scale), sp.diags_array(-scale)])  # a x <= b and -a x <= b
    box_b = np.concatenate([rng.uniform(0.5, 3.0, cols) * scale, rng.uniform(0.5, 3.0, cols) * scale])
    a = sp.vstack([sp.csr_array(dense[:n_zero]), sp.csr_array(dense[n_zero:]), box_rows]).tocsr()
    b = np.concatenate([b, box_b])
    lo, up = column_box(a, b, n_zero, n_nonneg + 2 * cols)
    c = rng.standard_normal(cols) * 10.0 ** rng.integers(-2, 3, cols)
    return ConicData(c, a, b, 0.25, n_zero, n_nonneg + 2 * cols, (), lo, up, np.zeros(0, dtype=np.int64))


def _exact_weak_dual(cd: ConicData, z: np.ndarray) -> Fraction:
    """``d - b^T z + sum_j min(r_j l_j, r_j u_j)`` in rational arithmetic (``r = c + A^T z`` exactly)."""
    z = dual_point(cd, z)
    dense = cd.a.toarray()
    value = Fraction(cd.offset) - sum(Fraction(bi) * Fraction(zi) for bi, zi in zip(cd.b, z, strict=True))
    for j in range(dense.shape[1]):
        r = Fraction(cd.c[j]) + sum(Fraction(dense[i, j]) * Fraction(z[i]) for i in range(dense.shape[0]))
        value += min(r * Fraction(cd.lower[j]), r * Fraction(cd.upper[j]))
    return value


def test_safe_bound_never_exceeds_the_exact_weak_dual_value():
    """Whatever the dual point and the magnitudes, the float64 bound is below the exact rational value."""
    rng = np.random.default_rng(0)
    for _ in range(40):
        cd = _random_conic(rng)
        z = rng.standard_normal(cd.a.shape[0]) * 10.0 ** rng.integers(-4, 5, cd.a.shape[0])
        exact = _exact_weak_dual(cd, z)
        sb = safe_bound(cd, z)
        bound = Fraction(float(sb.bound[0]))
        assert bound <= exact, "the rounding margin does not cover the float64 evaluation"
        assert float(exact - bound) <= 1e-9 * (1.0 + abs(float(exact))) + 2.0 * float(sb.margin[0]) + 1e-300


def test_column_box_rounds_outward_exactly():
    rng = np.random.default_rng(1)
    for _ in range(20):
        cd = _random_conic(rng)
        dense, b = cd.a.toarray(), cd.b
        for i in range(cd.n_linear):
            nz = np.flatnonzero(dense[i])
            if nz.size != 1:
                continue
            j, a = int(nz[0]), Fraction(dense[i, nz[0]])
            q = Fraction(b[i]) / a
            if a > 0:
                assert Fraction(cd.upper[j]) >= q
            else:
                assert Fraction(cd.lower[j]) <= q


def test_column_box_reports_inconsistent_bounds():
    a = sp.csr_array(np.array([[1.0], [-1.0]]))
    with pytest.raises(ValueError, match="inconsistent"):
        column_box(a, np.array([0.0, -1.0]), 0, 2)  # x <= 0 and x >= 1


def _one_step_lp(loop, box, solver="clarabel", options=None):
    graph = loop.graph.materialize(torch.float64)
    lo, up = box.lower[None], box.upper[None]
    _, nodes = crown_node_bounds(graph, lo, up)
    m = graph.nodes[graph.output].size
    problem, model = _build(graph, 1, m)
    model.set_bounds([None if b is None else (b[0].repeat_interleave(2 * m, 0), b[1].repeat_interleave(2 * m, 0))
                      for b in nodes])
    opts = {"clarabel": {"tol_feas": 1e-9, "tol_gap_abs": 1e-9, "tol_gap_rel": 1e-9}, "highs": {}}[solver]
    return safe_solve(problem, 2 * m, solver, {**opts, **(options or {})}), m


def _true_minima(loop, box) -> np.ndarray:
    """Exact one-step minima of ``+x_i'`` then ``-x_i'`` (the nfl loop is piecewise linear: MILP, proved)."""
    exact = get_verifier("milp").bounds(loop, box)
    assert exact.exact
    return np.concatenate([exact.box.lower.numpy(), -exact.box.upper.numpy()])


@pytest.mark.parametrize("solver", ["clarabel", "highs"])
def test_perturbed_dual_vectors_still_give_valid_bounds(solver):
    loop, box = nfl_di()
    res, m = _one_step_lp(loop, box, solver)
    truth = _true_minima(loop, box)
    sol = res.solution
    groups = copy_groups(sol.param_prob, 2 * m)
    assert np.all(res.bound <= truth + 1e-12) and np.all(res.bound >= truth - 0.2)
    rng = np.random.default_rng(2)
    for scale in (1e-9, 1e-6, 1e-3, 1e-1, 1.0, 10.0):
        for _ in range(5):
            z = sol.z + scale * rng.standard_normal(sol.z.shape) * (1.0 + np.abs(sol.z))
            bound = safe_bound(sol.data, z, groups, 2 * m).bound
            assert np.all(bound <= truth + 1e-12), f"perturbation {scale} broke weak duality"
    for z in (np.zeros_like(sol.z), -sol.z, np.full_like(sol.z, np.nan)):
        assert np.all(safe_bound(sol.data, z, groups, 2 * m).bound <= truth + 1e-12)
    near = safe_bound(sol.data, sol.z * (1 + 1e-9), groups, 2 * m).bound
    assert np.all(near >= res.bound - 1e-6), "a tiny perturbation should cost only a tiny correction"


def test_groups_must_not_share_a_row():
    loop, box = nfl_di()
    res, m = _one_step_lp(loop, box)
    sol = res.solution
    right = copy_groups(sol.param_prob, 2 * m)
    assert np.array_equal(right, np.arange(right.shape[0]) % (2 * m))  # cvxpy stacks [copies, size] column-major
    wrong = (np.arange(right.shape[0]) // 2) % (2 * m)  # another layout: some rows couple two groups
    with pytest.raises(ValueError, match="couples two groups"):
        safe_bound(sol.data, sol.z, wrong, 2 * m)


def test_lambda_min_lower_is_a_lower_bound_and_verifies_psd():
    rng = np.random.default_rng(3)
    for n in (1, 2, 5, 12):
        for _ in range(10):
            x = rng.standard_normal((n, n)) * 10.0 ** rng.integers(-3, 4)
            sym = (x + x.T) / 2
            low = lambda_min_lower(sym)
            true = float(np.linalg.eigvalsh(sym).min())
            assert low <= min(true, 0.0) + 1e-13 * np.abs(sym).max()
            assert low >= min(true, 0.0) - 1e-8 * np.abs(sym).max()
            q, _ = np.linalg.qr(rng.standard_normal((n, n)))
            psd = (q * rng.uniform(0.1, 2.0, n)) @ q.T
            assert lambda_min_lower((psd + psd.T) / 2) == 0.0
    assert lambda_min_lower(np.array([[np.nan]])) == -np.inf


@pytest.mark.parametrize("triangle", ["upper", "lower"])
def test_svec_unpacking_matches_the_inner_product(triangle):
    rng = np.random.default_rng(4)
    n = 4
    i, j = svec_positions(n, triangle)
    a, b = rng.standard_normal(i.shape[0]), rng.standard_normal(i.shape[0])
    za, _ = unpack_svec(a, n, triangle)
    zb, err = unpack_svec(b, n, triangle)
    assert np.allclose(za, za.T) and abs(float(a @ b) - float(np.sum(za * zb))) < 1e-12 and err > 0
    scale = np.where(i == j, 1.0, np.sqrt(2.0))
    assert np.allclose(za[i, j] * scale, a)
    assert np.all(np.diff(j) >= 0), "column-major: the columns come one after the other"
    assert np.all(i <= j) if triangle == "upper" else np.all(i >= j)


def _sdp_problem(loop, box):
    import cvxpy as cp

    from reachopt.verifiers.sdp import _Lift

    graph = loop.graph.materialize(torch.float64)
    _, nodes = crown_node_bounds(graph, box.lower[None], box.upper[None])
    lift = _Lift(graph, [None if nb is None else (nb[0][0], nb[1][0]) for nb in nodes])
    c = cp.Parameter(2)
    return cp.Problem(cp.Minimize(c @ (lift.output_rows @ lift.w)), lift.constraints), c


def test_sdp_bound_from_perturbed_and_indefinite_duals_stays_valid():
    from reachopt.solvers.dual_solve import solve_with_duals

    loop, box = nfl_di()
    truth = _true_minima(loop, box)
    problem, c = _sdp_problem(loop, box)
    rng = np.random.default_rng(5)
    for k, row in enumerate(np.concatenate([np.eye(2), -np.eye(2)])):
        c.value = row
        sol = solve_with_duals(problem, "clarabel", {}, "SDP")
        cd, start = sol.data, sol.data.n_linear
        n = cd.psd[0]
        diag = start + np.flatnonzero(np.equal(*svec_positions(n, sol.psd_triangle)))
        for shift, noise in ((0.0, 0.0), (0.05, 0.0), (1.0, 1e-3), (0.0, 1e-2)):
            z = dual_point(cd, sol.z).copy()
            z[diag] -= shift  # Z - shift I: indefinite for shift > 0
            z = z + noise * rng.standard_normal(z.shape)
            extra, lams = psd_term(cd, z, sol.psd_triangle)
            bound = float(safe_bound(cd, z, extra=np.array([extra])).bound[0])
            assert bound <= truth[k] + 1e-12, f"objective {k}, shift {shift}: {bound} > {truth[k]}"
            if shift > 0.5:
                assert lams[0] < 0.0 and extra < 0.0


def test_infeasible_lp_is_a_clear_error():
    loop, box = nfl_di()
    graph = loop.graph.materialize(torch.float64)
    _, nodes = crown_node_bounds(graph, box.lower[None], box.upper[None])
    _, up = nodes[graph.output]
    nodes[graph.output] = (up + 1.0, up + 2.0)  # an output box no state reaches
    problem, model = _build(graph, 1, 2)
    model.set_bounds([None if b is None else (b[0].repeat_interleave(4, 0), b[1].repeat_interleave(4, 0))
                      for b in nodes])
    for solver in ("clarabel", "highs"):
        with pytest.raises(SolverError, match=r"infeasible|inconsistent"):
            safe_solve(problem, 4, solver, {})


def test_bad_solver_option_and_missing_dual_are_clear_errors(monkeypatch):
    loop, box = nfl_di()
    with pytest.raises(SolverError, match="clarabel failed"):
        get_verifier("lp", solver_options={"no_such_setting": 1}).bounds(loop, box)
    with pytest.raises(SolverError, match="highs failed"):
        get_verifier("lp", solver="highs", solver_options={"no_such_setting": 1}).bounds(loop, box)
    import reachopt.solvers.dual_solve as ds

    monkeypatch.setattr(ds, "_clarabel", lambda raw: (None, None, "numerical_error", "NumericalError"))
    with pytest.raises(SolverError, match="no dual point"):
        get_verifier("lp").bounds(loop, box)
