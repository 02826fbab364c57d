"""CasADi encoding of the captured graph, the nlp falsifier and the sampling inner bounds."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest
import torch

import reachopt as ro
from reachopt.errors import InvalidSetError
from reachopt.solvers.encode_casadi import rollout
from reachopt.specs import Goal, Obstacle, ReachAvoid
from reachopt.verifiers.nlp import NLP, worst_case
from reachopt.verifiers.sampling import Sampling
from reachopt.workflows.reach_problems import REACH_PROBLEMS


def _loop(name: str, seed: int = 2):
    return REACH_PROBLEMS[name].build(seed=seed, dtype=torch.float64)


def _small_di():
    system = ro.systems.DoubleIntegrator(control_limits=(-1.0, 1.0))
    policy = ro.policies.MLP(2, [6, 4], 1, init="glorot", generator=torch.Generator().manual_seed(4))
    return ro.ClosedLoop(system, policy).double(), ro.Box([2.5, -0.25], [3.0, 0.25], dtype=torch.float64)


@pytest.mark.parametrize("name", sorted(REACH_PROBLEMS))
def test_casadi_rollout_matches_torch(name):
    loop, x0 = _loop(name)
    xs, states = rollout(loop, 3)
    f = ca.Function("f", [xs], [ca.horzcat(*states[1:])])
    pts = torch.cat([x0.sample(50, generator=torch.Generator().manual_seed(0)), x0.corners()])
    with torch.no_grad():
        traj = [pts]
        for _ in range(3):
            traj.append(loop(traj[-1]))
    for k, p in enumerate(pts):
        got = np.asarray(f(p.numpy()))  # [n, 3]
        want = torch.stack([traj[t][k] for t in (1, 2, 3)], dim=1).numpy()
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12)


def test_sampling_inner_inside_crown_and_reproducible():
    loop, x0 = _loop("unicycle")
    s = Sampling(samples=10_000, seed=3)
    tube = s.tube(loop, x0, 4)
    again = Sampling(samples=10_000, seed=3).tube(loop, x0, 4)
    crown = ro.reach(loop, x0, 4, method="crown")
    for t in range(5):
        assert torch.equal(tube[t].lower, again[t].lower) and torch.equal(tube[t].upper, again[t].upper)
        assert crown[t].contains(tube[t], tol=1e-9)
    # through reach(): the stepper follows its own trajectories, so it equals the whole-horizon tube
    via_reach = ro.reach(loop, x0, 4, method="sampling", samples=10_000, seed=3)
    assert all(torch.equal(a.upper, b.upper) for a, b in zip(tube, via_reach, strict=True))
    assert Sampling.capabilities.sound is False


def test_sampling_partition_cells_inside_crown_cells():
    loop, x0 = _loop("double_integrator")
    inner = ro.reach(loop, x0, 3, method="sampling", partition=2, samples=2000)
    outer = ro.reach(loop, x0, 3, method="crown", partition=2)
    for t in range(1, 4):
        assert inner.cells[t].lower.shape == (4, 2)
        for c in range(4):
            assert outer.cells[t][c].contains(inner.cells[t][c], tol=1e-9)


def test_nlp_exact_on_linear_loop():
    """Affine policy, unclipped double integrator: the reachable box is known in closed form."""
    torch.manual_seed(0)
    system = ro.systems.DoubleIntegrator()
    policy = ro.policies.Affine(2, 1, init="glorot", generator=torch.Generator().manual_seed(1))
    loop = ro.ClosedLoop(system, policy).double()
    x0 = ro.Box([2.5, -0.25], [3.0, 0.25], dtype=torch.float64)
    res = worst_case(loop, x0, 4, starts=2, seed_samples=16)
    K, k = policy[0].weight.detach(), policy[0].bias.detach()
    A = system.A.double() + system.B.double() @ K
    c, r = x0.center, x0.radius
    M, off = torch.eye(2, dtype=torch.float64), torch.zeros(2, dtype=torch.float64)
    for t in range(1, 5):
        off = A @ off + system.B.double() @ k
        M = A @ M
        exact_c, exact_r = M @ c + off, M.abs() @ r
        torch.testing.assert_close(res.tube[t].lower, exact_c - exact_r, rtol=0, atol=1e-6)
        torch.testing.assert_close(res.tube[t].upper, exact_c + exact_r, rtol=0, atol=1e-6)
    assert res.model_error < 1e-9 and not res.falsified


def test_nlp_points_are_real_and_inside_sound_bounds():
    loop, x0 = _small_di()
    res = worst_case(loop, x0, 3, starts=2, seed=1)
    crown = ro.reach(loop, x0, 3, method="crown")
    sampled = Sampling(samples=256, seed=1).tube(loop, x0, 3)  # the same seed points nlp starts from
    for t in range(1, 4):
        assert crown[t].contains(res.tube[t], tol=1e-9)
        assert res.tube[t].contains(sampled[t], tol=0.0)  # local search only adds states
        # the start states recorded for each extreme really reach it (torch re-simulation)
        for rows, side in ((res.argmin[t], res.tube[t].lower), (res.argmax[t], res.tube[t].upper)):
            assert bool(x0.contains(rows, tol=0.0).all())
            x = rows.clone()
            with torch.no_grad():
                for _ in range(t):
                    x = loop(x)
            torch.testing.assert_close(torch.diagonal(x), side, rtol=0, atol=1e-12)
    assert "never a proof" in res.label and NLP.capabilities.sound is False


def test_nlp_counterexamples_obstacle_and_goal():
    loop, x0 = _small_di()
    res = worst_case(loop, x0, 3, starts=2)
    target = res.argmax[2][0]  # a start state reaching the largest position at step 2
    with torch.no_grad():
        hit = loop(loop(target.reshape(1, -1)))[0]
    tiny = ro.Ball(hit, 1e-3, dims=[0, 1])
    far = ro.Box([50.0, 50.0], [51.0, 51.0], dtype=torch.float64)
    goal = ro.Box(res.tube[3].lower + 0.05, res.tube[3].upper, dtype=torch.float64)
    found = worst_case(loop, x0, 3, obstacles=[far, tiny], goal=goal, starts=2)
    kinds = {(c.kind, c.region) for c in found.counterexamples}
    assert ("obstacle", 1) in kinds and ("obstacle", 0) not in kinds and ("goal", 0) in kinds
    for c in found.counterexamples:
        assert bool(x0.contains(c.x0.reshape(1, -1))[0])
        x = c.x0.reshape(1, -1)
        with torch.no_grad():
            for _ in range(c.step):
                x = loop(x)
        torch.testing.assert_close(x[0], c.state)
        if c.kind == "obstacle":
            assert bool(tiny.contains(c.state.reshape(1, -1))[0])
        else:
            assert not bool(goal.contains(c.state.reshape(1, -1))[0])
    # the same through a spec object, and a spec the loop meets is not falsified
    spec = ReachAvoid(Goal.box(res.tube[3].center.tolist(), (res.tube[3].width / 2 + 1).tolist(), [0, 1]),
                      [Obstacle.box([50.0, 50.0], 1.0, [0, 1])], 3)
    assert not worst_case(loop, x0, 3, spec=spec, starts=1).falsified


def test_nlp_verifier_interface_and_errors():
    loop, x0 = _small_di()
    v = NLP(starts=1, seed_samples=32)
    one = v.bounds(loop, x0)
    assert "not a proof" in one.status and one.info["inner"] and not one.exact
    tube = ro.reach(loop, x0, 2, method="nlp", starts=1)
    crown = ro.reach(loop, x0, 2, method="crown")
    assert crown[2].contains(tube[2], tol=1e-9)
    with pytest.raises(InvalidSetError):
        worst_case(loop, ro.Box([0.0], [1.0]), 2)
    with pytest.raises(InvalidSetError):
        worst_case(loop, x0, 1, obstacles=[ro.Ball([0.0, 0.0], 1.0, dims=[0, 5])])
    with pytest.raises(TypeError):
        worst_case(loop, x0, 1, obstacles=["not a region"])
