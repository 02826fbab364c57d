"""The lp, sdp and milp verifiers with safe bounds: loosely solved LPs stay sound, the MILP proof does not trust
HiGHS, the ordering milp ⊆ lp ⊆ crown on every registered problem, and certificates record and re-check
provenance."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

import reachopt as ro
from reachopt.certify.loop import certify
from reachopt.engine import get_verifier
from reachopt.io import load_controller
from reachopt.solvers.provenance import check_provenance
from reachopt.solvers.safe_bounds import ConicData
from reachopt.solvers.safe_milp import safe_branch_and_bound
from reachopt.specs import Goal, Obstacle, ReachAvoid
from reachopt.verifiers.lp import crown_node_bounds
from reachopt.verifiers.milp import MILP, MilpProblem
from reachopt.workflows.certify_run import certify_run, check_certificate
from reachopt.workflows.reach_problems import REACH_PROBLEMS

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / "tests" / "data"
SOURCES = {"safe-dual", "safe-bnb", "safe-bnb-frontier", "crown"}


def nfl_di():
    policy = load_controller(DATA / "nfl_veripy" / "DoubleIntegrator", dtype=torch.float64)
    loop = ro.ClosedLoop(ro.systems.DoubleIntegrator(control_limits=(-1.0, 1.0)), policy).double()
    return loop, ro.Box([2.5, -0.25], [3.0, 0.25], dtype=torch.float64)


def unicycle():
    loop, x0 = REACH_PROBLEMS["unicycle"].build(seed=0, dtype=torch.float64)
    return loop, x0


def inside(outer: ro.Box, inner: ro.Box, tol: float) -> bool:
    outer, inner = outer.detach(), inner.detach()
    scale = 1.0 + float(torch.maximum(outer.lower.abs(), outer.upper.abs()).max())
    return bool((outer.lower <= inner.lower + tol * scale).all() and (inner.upper <= outer.upper + tol * scale).all())


LOOSE = {
    "clarabel-loose-tolerances": ("clarabel", {"tol_feas": 1e-2, "tol_gap_abs": 1e-1, "tol_gap_rel": 1e-1}),
    "clarabel-3-iterations": ("clarabel", {"max_iter": 3}),
    "highs-5-simplex-iterations": ("highs", {"simplex_iteration_limit": 5}),
    "highs-ipm-2-iterations": ("highs", {"solver": "ipm", "ipm_iteration_limit": 2, "run_crossover": "off"}),
}


@pytest.mark.parametrize("setting", sorted(LOOSE))
@pytest.mark.parametrize("case", ["nfl_di", "unicycle"])
def test_loosely_solved_lp_is_still_sound(case, setting):
    """Stopped or sloppy solves: every sampled trajectory stays inside, and the one-step box holds the exact one."""
    loop, box = nfl_di() if case == "nfl_di" else unicycle()
    solver, options = LOOSE[setting]
    lp = get_verifier("lp", solver=solver, solver_options=options)
    horizon = 4
    tube = ro.reach(loop, box, horizon, method=lp)
    traj = ro.simulate(loop, box, horizon, 10_000, generator=torch.Generator().manual_seed(7), include_corners=True)
    for t in range(horizon + 1):
        assert bool(tube[t].contains(traj[t], tol=1e-9).all()), f"{setting}: samples escape R_{t}"
    if "iteration" in setting:
        assert any("limit" in s for s in tube.statuses), tube.statuses
    one = lp.bounds(loop, box).box
    exact = get_verifier("milp").bounds(loop, box)
    assert inside(one, exact.box, 1e-12), f"{setting}: the loose LP box misses part of the exact (MILP) box"
    assert inside(get_verifier("crown", rigorous=True).bounds(loop, box).box, one, 0.0)


@pytest.mark.parametrize("case", ["nfl_di", "unicycle"])
def test_converged_safe_lp_matches_the_primal_optimum(case):
    """Converged: the safe box is within 1e-6 (relative) of the old widened-primal box, per step, for 5 steps."""
    loop, box = nfl_di() if case == "nfl_di" else unicycle()
    tube = ro.reach(loop, box, 5, method=get_verifier("lp"))
    recorder_steps = []
    lp = get_verifier("lp")
    for t in range(5):
        res = lp.bounds(loop, tube[t])
        recorder_steps.append(res.info["bounds"])
        assert res.status == "optimal"
        assert torch.allclose(res.box.lower, tube[t + 1].lower, rtol=0, atol=0)
    for t, rec in enumerate(recorder_steps):
        scale = 1.0 + float(torch.maximum(tube[t + 1].lower.abs(), tube[t + 1].upper.abs()).max())
        assert rec["max_gap"] < 1e-6 * scale, f"step {t + 1}: safe bound {rec['max_gap']} below the primal"
        assert rec["max_residual_correction"] < 1e-6 * scale


def test_milp_proof_does_not_trust_the_target():
    """An impossible target (above the true minimum) is never 'proved': the bound stays at the attained value."""
    import cvxpy as cp

    loop, box = nfl_di()
    graph = loop.graph.materialize(torch.float64)
    _, nodes = crown_node_bounds(graph, box.lower[None], box.upper[None])
    milp = MilpProblem(graph)
    milp.model.set_bounds(nodes)
    row = torch.tensor([1.0, 0.0], dtype=torch.float64)
    outcome = milp.minimise(row, MILP().options)
    witness = torch.as_tensor(milp.model.vars[0].value, dtype=torch.float64)
    with torch.no_grad():
        attained = float((loop(witness) * row).sum())
    assert outcome.closed and outcome.bound <= attained + 1e-12
    data, _, inverse = milp.problem.get_problem_data(cp.HIGHS)
    cd = ConicData.from_cvxpy(data, inverse)
    fooled = safe_branch_and_bound(cd, attained + 1.0)
    assert fooled.bound <= attained + 1e-9, "the proof claimed more than the true minimum"
    assert abs(fooled.bound - attained) < 1e-7  # it explored the whole tree instead
    partial = safe_branch_and_bound(cd, outcome.solver_bound, max_nodes=1)
    assert not partial.closed and partial.root <= partial.bound <= outcome.bound + 1e-12


def test_milp_records_its_proof_and_limits():
    loop, box = nfl_di()
    res = get_verifier("milp").bounds(loop, box)
    rec = res.info["bounds"]
    sides = {s for side in ("lower", "upper") for row in rec[side] for s in row}
    assert res.exact and res.status == "optimal" and sides <= {"safe-bnb", "crown"} and "safe-bnb" in sides
    assert res.info["proof_nodes"] >= 4 and rec["max_gap"] < 1e-7
    capped = get_verifier("milp", max_nodes=1).bounds(loop, box)
    assert capped.status.startswith("proof_limit") and not capped.exact
    assert inside(capped.box, res.box, 1e-12)
    with torch.no_grad():
        nxt = loop(torch.cat([box.sample(10_000, generator=torch.Generator().manual_seed(3)), box.corners()]))
    assert bool(capped.box.contains(nxt, tol=1e-9).all())


@pytest.mark.parametrize("name", sorted(REACH_PROBLEMS))
def test_one_step_ordering_milp_lp_crown_on_every_registered_problem(name):
    loop, x0 = REACH_PROBLEMS[name].build(seed=0, dtype=torch.float64)
    crown = get_verifier("crown", rigorous=True).bounds(loop, x0).box
    lp = get_verifier("lp").bounds(loop, x0)
    milp = get_verifier("milp", time_limit=1.0, max_nodes=150).bounds(loop, x0)
    with torch.no_grad():
        nxt = loop(torch.cat([x0.sample(4000, generator=torch.Generator().manual_seed(4)), x0.corners()]))
    for label, res in (("lp", lp), ("milp", milp)):
        assert bool(res.box.contains(nxt, tol=1e-9).all()), f"{name}: {label} misses sampled next states"
        rec = res.info["bounds"]
        assert {s for side in ("lower", "upper") for row in rec[side] for s in row} <= SOURCES
    assert inside(crown, lp.box, 0.0), f"{name}: lp not inside crown"
    assert inside(lp.box, milp.box, 1e-9), f"{name}: milp not inside lp"


def test_certificate_records_provenance_per_step():
    loop, box = nfl_di()
    spec = ReachAvoid(Goal.box([0.0, 0.0], 5.0), [Obstacle.box([-9.0, 9.0], 0.5)], 4)
    cert = certify(loop, box, spec, verifier="lp", samples=2000)
    steps = cert["bound_provenance"]
    assert len(steps) == 4 and cert["verifier"] == "lp"
    for rec in steps:
        assert len(rec["lower"]) == 2 and set(rec["lower"]) | set(rec["upper"]) <= SOURCES
        assert 0.0 <= rec["max_residual_correction"] < 1e-6
    assert "safe-dual" in steps[0]["lower"], "on this loop the LP beats CROWN's lower bound"
    json.dumps(cert)  # the certificate stays plain JSON
    crown = certify(loop, box, spec, verifier="crown", samples=2000)["bound_provenance"]
    assert crown[0] == {"lower": ["crown", "crown"], "upper": ["crown", "crown"], "max_residual_correction": None,
                        "max_gap": None}
    parted = certify(loop, box, spec, verifier="lp", partition=(2, 1), samples=2000)["bound_provenance"]
    assert len(parted) == 4 and all(len(r["upper"]) == 2 for r in parted)


def test_check_recomputes_the_safe_bounds_and_their_provenance(tmp_path):
    run_dir = tmp_path / "di"
    shutil.copytree(ROOT / "notebooks" / "checkpoints" / "double-integrator", run_dir)
    cert = certify_run(run_dir, verifier="lp")
    assert len(cert["bound_provenance"]) == cert["horizon"]
    path = run_dir / "certificate.json"
    assert check_certificate(path) == []
    stored = json.loads(path.read_text())
    stored["bound_provenance"] = stored["bound_provenance"][:-1]
    path.write_text(json.dumps(stored))
    assert any("bound_provenance" in p for p in check_certificate(path))


def test_check_provenance_flags_a_changed_source_unless_it_is_a_tie():
    fresh = [{"lower": ["safe-dual", "crown"], "upper": ["crown", "crown"], "lower_lead": [1e-3, 1e-12],
              "upper_lead": [None, 1e-3], "max_residual_correction": 1e-11, "max_gap": 1e-11}]
    same = json.loads(json.dumps(fresh))
    assert check_provenance(same, fresh, 1e-9) == []
    tie = json.loads(json.dumps(fresh))
    tie[0]["lower"][1] = "safe-dual"  # a lead of 1e-12 is within the tolerance: may flip
    assert check_provenance(tie, fresh, 1e-9) == []
    flipped = json.loads(json.dumps(fresh))
    flipped[0]["lower"][0] = "crown"
    assert check_provenance(flipped, fresh, 1e-9) == ["bound_provenance step 1: lower side 0 came from 'crown', "
                                                      "recomputed 'safe-dual'"]
    assert check_provenance(None, fresh, 1e-9) == []  # certificates from before records existed
    assert check_provenance([], fresh, 1e-9)


def test_sdp_records_checked_dual():
    loop, box = nfl_di()
    res = get_verifier("sdp").bounds(loop, box)
    assert res.info["crown_fallbacks"] == 0 and math.isfinite(res.info["min_dual_eigenvalue"])
    rec = res.info["bounds"]
    assert "safe-dual" in {s for row in rec["lower"] for s in row}
    lp = get_verifier("lp").bounds(loop, box).box
    assert inside(lp, res.box, 1e-7)
    assert np.isfinite(rec["max_residual_correction"]) and rec["max_residual_correction"] < 1e-5


def test_sdp_side_keeps_crown_when_the_dual_check_fails(monkeypatch):
    """A PSD check that cannot be completed: every side is CROWN's, and the status says so."""
    import reachopt.solvers.safe_psd as safe_psd

    loop, box = nfl_di()
    monkeypatch.setattr(safe_psd, "lambda_min_lower", lambda z: -math.inf)
    res = get_verifier("sdp").bounds(loop, box)
    crown = get_verifier("crown", rigorous=True).bounds(loop, box).box
    assert "dual check failed: 4 side(s) kept CROWN's bound" in res.status
    assert res.info["crown_fallbacks"] == 4
    assert {s for side in ("lower", "upper") for row in res.info["bounds"][side] for s in row} == {"crown"}
    assert torch.equal(res.box.lower, crown.lower) and torch.equal(res.box.upper, crown.upper)
