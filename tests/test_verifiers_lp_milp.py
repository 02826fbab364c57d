"""LP, MILP and unrolled-MILP verifiers: soundness by sampling, ordering, exactness, statuses, rejections."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

import reachopt as ro
from reachopt.engine import get_verifier
from reachopt.errors import SolverError, VerifierRejectedError
from reachopt.io import load_controller
from reachopt.verifiers.lp import crown_node_bounds
from reachopt.verifiers.milp import MILP, MilpProblem
from reachopt.verifiers.milp_unrolled import MILPUnrolled

DATA = Path(__file__).parent / "data"
TOL = 1e-6
N_SAMPLES = 10_000


def nfl_double_integrator():
    """The nfl_veripy double integrator: 2-10-5-1 ReLU, u clipped to [-1, 1] (in the plant)."""
    policy = load_controller(DATA / "nfl_veripy" / "DoubleIntegrator", dtype=torch.float64)
    loop = ro.ClosedLoop(ro.systems.DoubleIntegrator(control_limits=(-1.0, 1.0)), policy).double()
    return loop, ro.Box([2.5, -0.25], [3.0, 0.25], dtype=torch.float64)


def random_double_integrator(seed=1, hidden=(8, 4)):
    """Double integrator with a random ReLU policy and a clamp layer on the policy output."""
    gen = torch.Generator().manual_seed(seed)
    policy = ro.policies.MLP(2, list(hidden), 1, init="glorot", output_limits=(-0.5, 0.5), generator=gen)
    loop = ro.ClosedLoop(ro.systems.DoubleIntegrator(), policy).double()
    return loop, ro.Box([-1.0, -0.5], [1.0, 0.5], dtype=torch.float64)


def small_unicycle():
    """The paper's unicycle with a small random ReLU policy."""
    gen = torch.Generator().manual_seed(2)
    policy = ro.policies.MLP(3, [8], 2, init="glorot", generator=gen)
    loop = ro.ClosedLoop(ro.systems.Unicycle(), policy).double()
    return loop, ro.Box([-0.1, 0.9, 0.0], [0.1, 1.1, 0.3], dtype=torch.float64)


LOOPS = {"nfl_di": nfl_double_integrator, "random_di": random_double_integrator, "unicycle": small_unicycle}


def samples(box: ro.Box, n: int = N_SAMPLES) -> torch.Tensor:
    return torch.cat([box.sample(n, generator=torch.Generator().manual_seed(0)), box.corners()])


def inside(outer: ro.Box, inner: ro.Box, tol: float = TOL) -> bool:
    return bool((outer.lower <= inner.lower + tol).all() and (inner.upper <= outer.upper + tol).all())


@pytest.mark.parametrize("method", ["lp", "milp"])
@pytest.mark.parametrize("case", sorted(LOOPS))
def test_one_step_sound_by_sampling(method, case):
    loop, box = LOOPS[case]()
    result = get_verifier(method).bounds(loop, box)
    with torch.no_grad():
        nxt = loop(samples(box))
    assert bool(result.box.contains(nxt, tol=1e-9).all()), f"{method} misses sampled next states on {case}"
    record = result.info["bounds"]
    sides = {s for side in ("lower", "upper") for row in record[side] for s in row}
    assert sides <= {"safe-dual", "safe-bnb", "crown"}, sides
    assert 0.0 <= record["max_residual_correction"] < 1e-6


@pytest.mark.parametrize("case", sorted(LOOPS))
def test_ordering_milp_lp_crown(case):
    loop, box = LOOPS[case]()
    crown = get_verifier("crown", rigorous=True).bounds(loop, box).box.detach()
    lp = get_verifier("lp").bounds(loop, box).box
    milp = get_verifier("milp").bounds(loop, box).box
    assert inside(crown, lp) and inside(lp, milp)


def test_lp_highs_matches_clarabel_and_partition_is_sound():
    loop, box = nfl_double_integrator()
    a = ro.reach(loop, box, 3, method="lp")
    b = ro.reach(loop, box, 3, method="lp", solver="highs")
    torch.testing.assert_close(a[-1].lower, b[-1].lower, atol=1e-5, rtol=0)
    torch.testing.assert_close(a[-1].upper, b[-1].upper, atol=1e-5, rtol=0)
    part = ro.reach(loop, box, 3, method="lp", partition=(2, 2))
    traj = ro.simulate(loop, box, 3, N_SAMPLES, generator=torch.Generator().manual_seed(1), include_corners=True)
    for t in range(4):
        assert bool(part[t].contains(traj[t], tol=1e-9).all())
        assert bool(a[t].contains(traj[t], tol=1e-9).all())


def test_milp_exact_on_piecewise_linear_loop():
    """The MILP bound is attained (its argmin is a real state) and no dense sample exceeds it."""
    loop, box = random_double_integrator(seed=4, hidden=(6,))
    graph = loop.graph.materialize(torch.float64)
    lo, up = box.lower.unsqueeze(0), box.upper.unsqueeze(0)
    _, nodes = crown_node_bounds(graph, lo, up)
    milp = MilpProblem(graph)
    assert milp.model.exact
    milp.model.set_bounds(nodes)
    g = torch.linspace(0, 1, 301, dtype=torch.float64)
    grid = torch.cartesian_prod(g, g) * box.width + box.lower
    with torch.no_grad():
        dense = loop(grid)
    options = MILP().options
    for i in range(2):
        for sign in (1.0, -1.0):
            row = torch.zeros(2, dtype=torch.float64)
            row[i] = sign
            outcome = milp.minimise(row, options)
            bound = outcome.bound
            assert outcome.status == "optimal" and outcome.closed
            assert outcome.solver_bound - 1e-8 * (1 + abs(outcome.solver_bound)) <= bound + 1e-15
            witness = torch.as_tensor(milp.model.vars[0].value, dtype=torch.float64)
            with torch.no_grad():
                attained = float((loop(witness) * row).sum())
            assert abs(attained - bound) < TOL, "MILP bound not attained by its own solution"
            assert float((dense * row).sum(-1).min()) >= bound - TOL, "a sample beats the MILP bound"


def test_milp_states_exact_or_relaxed():
    loop, box = random_double_integrator()
    assert get_verifier("milp").bounds(loop, box).exact
    loop, box = small_unicycle()
    result = get_verifier("milp").bounds(loop, box)
    assert not result.exact and result.info["encoding"] == "relaxed"


def test_unrolled_milp_inside_every_iterated_method():
    loop, box = nfl_double_integrator()
    horizon = 5
    exact = ro.reach(loop, box, horizon, method="milp-unrolled")
    via_object = ro.reach(loop, box, horizon, method=MILPUnrolled())
    traj = ro.simulate(loop, box, horizon, N_SAMPLES, generator=torch.Generator().manual_seed(2),
                       include_corners=True)
    tubes = {m: ro.reach(loop, box, horizon, method=m) for m in ("crown", "alpha-crown", "lp", "milp")}
    tubes["crown-4x4"] = ro.reach(loop, box, horizon, method="crown", partition=(4, 4))
    for t in range(horizon + 1):
        torch.testing.assert_close(exact[t].lower, via_object[t].lower)
        assert bool(exact[t].contains(traj[t], tol=1e-9).all()), f"exact box misses samples at step {t}"
        for name, tube in tubes.items():
            assert inside(tube[t].detach(), exact[t]), f"milp-unrolled not inside {name} at step {t}"
    hull = ro.Box(traj[-1].min(0).values, traj[-1].max(0).values)
    assert bool((exact[-1].width <= hull.width * 1.01 + 1e-6).all()), "exact box much wider than the samples"
    assert all(s == "optimal" for s in exact.statuses)


def test_unrolled_first_step_equals_milp():
    loop, box = random_double_integrator()
    one = get_verifier("milp-unrolled").bounds(loop, box).box
    ref = get_verifier("milp").bounds(loop, box).box
    torch.testing.assert_close(one.lower, ref.lower, atol=1e-7, rtol=0)
    torch.testing.assert_close(one.upper, ref.upper, atol=1e-7, rtol=0)


def test_time_limit_returns_sound_dual_bound_and_says_so():
    loop, box = nfl_double_integrator()
    result = MILP(time_limit=0.0).bounds(loop, box)
    assert result.status.startswith("time_limit") and "dual bound" in result.status
    assert not result.exact
    with torch.no_grad():
        nxt = loop(samples(box))
    assert bool(result.box.contains(nxt, tol=1e-9).all())
    assert inside(result.box, get_verifier("milp").bounds(loop, box).box)


def test_solver_failure_is_a_clear_error():
    loop, box = random_double_integrator()
    graph = loop.graph.materialize(torch.float64)
    _, nodes = crown_node_bounds(graph, box.lower.unsqueeze(0), box.upper.unsqueeze(0))
    _, up = nodes[graph.output]
    nodes[graph.output] = (up + 1.0, up + 2.0)  # an output box no state reaches: infeasible MILP
    milp = MilpProblem(graph)
    milp.model.set_bounds(nodes)
    with pytest.raises(SolverError, match=r"infeasible|no sound bound"):
        milp.minimise(torch.tensor([1.0, 0.0], dtype=torch.float64), MILP().options)


def test_rejections_carry_reason():
    loop, box = small_unicycle()
    with pytest.raises(VerifierRejectedError, match="piecewise-linear"):
        ro.reach(loop, box, 2, method="milp-unrolled")
    with pytest.raises(ValueError, match="unknown LP solver"):
        get_verifier("lp", solver="gurobi-please")
