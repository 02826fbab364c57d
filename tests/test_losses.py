"""Each loss term against hand-computed values, and the weighted objective."""

import math

import pytest
import torch

from reachopt.specs import Goal, Invariance, Obstacle, ReachAvoid
from reachopt.training import losses

LO = torch.tensor([[0.0, 0.0, 5.0], [1.0, 2.0, -1.0]], dtype=torch.float64)
UP = torch.tensor([[2.0, 1.0, 6.0], [3.0, 3.0, 1.0]], dtype=torch.float64)


def test_overlap_box_region():
    region = Goal.box([1.5, 1.5], 1.0, [0, 1])  # [0.5, 2.5]^2
    # row 0: x [0,2]∩[0.5,2.5] = 1.5, y [0,1]∩[0.5,2.5] = 0.5 -> 0.75; row 1: x 1.5, y 0.5 -> 0.75
    assert float(losses.overlap(LO, UP, region)) == pytest.approx(1.5)


def test_overlap_disjoint_is_zero_and_ball_uses_bounding_box():
    assert float(losses.overlap(LO, UP, Obstacle.box([10.0, 10.0], 0.5, [0, 1]))) == 0.0
    ball = Obstacle.ball([1.0, 1.0], 1.0, [0, 1])  # bounding box [0, 2]^2
    # row 0: 2 * 1 = 2; row 1: x [1,2] -> 1, y [2,2] -> 0 => 0
    assert float(losses.overlap(LO, UP, ball)) == pytest.approx(2.0)


def test_goal_distance():
    # midpoints (1, 0.5) and (2, 2.5); goal (1, 0.5) -> 0 + sqrt(1 + 4)
    value = losses.goal_distance(LO, UP, torch.tensor([1.0, 0.5]), [0, 1])
    assert float(value) == pytest.approx(math.sqrt(5.0))


def test_volume_modes():
    # xy widths (2,1) and (2,1) -> 2 + 2; full widths (2,1,1),(2,1,2) -> 2 + 4
    assert float(losses.volume(LO, UP, [0, 1])) == pytest.approx(4.0)
    assert float(losses.volume(LO, UP)) == pytest.approx(6.0)
    assert float(losses.volume(LO, UP, [0, 1], reference=4.0, mode="normalized")) == pytest.approx(1.0)
    assert float(losses.volume(LO, UP, None, reference=3.0, mode="bias")) == pytest.approx(1 / 3 + 1 / 3)
    with pytest.raises(ValueError, match="reference"):
        losses.volume(LO, UP, mode="bias")
    with pytest.raises(ValueError, match="unknown volume mode"):
        losses.volume(LO, UP, reference=1.0, mode="cube")


def test_invariance_term():
    # ub diff (1, 2, -5) -> sqrt(30); lb diff (1, 2, -6) -> sqrt(41)
    assert float(losses.invariance(LO, UP)) == pytest.approx(math.sqrt(30) + math.sqrt(41))
    assert float(losses.invariance(LO[:1], UP[:1])) == 0.0


def test_velocity_term():
    # dim 2: |6| + |5| + |1| + |-1| = 13
    assert float(losses.velocity(LO, UP, [2])) == pytest.approx(13.0)


def test_obstacle_entry_and_proximity():
    centre = torch.tensor([4.0, 0.5])
    # nearest points: row 0 (2, 0.5) dist 2; row 1 (3, 2) dist sqrt(1 + 2.25) = 1.8028
    d1 = math.sqrt(1 + 2.25)
    assert float(losses.obstacle_entry(LO, UP, centre, 1.5, [0, 1])) == 0.0
    assert float(losses.obstacle_entry(LO, UP, centre, 2.5, [0, 1])) == pytest.approx(0.25 + (2.5 - d1) ** 2)
    expect = (1.5 + 1 - 2) ** 2 + (1.5 + 1 - d1) ** 2
    assert float(losses.obstacle_proximity(LO, UP, centre, 1.5, [0, 1], margin=1.0)) == pytest.approx(expect)


def test_objective_weighted_sum_and_logged_terms():
    goal = Goal.box([1.0, 0.5], 0.5, [0, 1])
    obstacle = Obstacle.ball([4.0, 0.5], 2.5, [0, 1])
    spec = ReachAvoid(goal, [obstacle], 1)
    cfg = {"weights": {"goal": 2.0, "goal_overlap": -3.0, "vol": 0.5, "obs_entry": 10.0, "vel": 1.0},
           "vol_dims": [0, 1], "vel_dims": [2]}
    obj = losses.Objective.from_config(cfg, spec)
    lower = torch.cat([torch.zeros(1, 3, dtype=torch.float64), LO])  # row 0 (= R_0) is ignored
    upper = torch.cat([torch.zeros(1, 3, dtype=torch.float64), UP])
    loss, terms = obj(lower, upper)
    assert set(terms) == {"goal", "goal_overlap", "vol", "obs_entry", "vel"}
    assert terms["goal"] == pytest.approx(math.sqrt(5))
    expect = sum(cfg["weights"][k] * v for k, v in terms.items())
    assert float(loss) == pytest.approx(expect)


def test_objective_invariance_from_t_inv():
    spec = Invariance(1, 2)
    obj = losses.Objective.from_config({"weights": {"inv": 1.0}}, spec)
    lower = torch.cat([torch.full((1, 3), -9.0, dtype=torch.float64), LO])
    upper = torch.cat([torch.full((1, 3), 9.0, dtype=torch.float64), UP])
    _, terms = obj(lower, upper)  # rows 1..2 only: row 0 would add a large jump
    assert terms["inv"] == pytest.approx(math.sqrt(30) + math.sqrt(41))


def test_objective_rejects_bad_configs():
    spec = ReachAvoid(None, [Obstacle.box([0.0, 0.0], 1.0, [0, 1])], 2)
    with pytest.raises(ValueError, match="unknown loss term"):
        losses.Objective.from_config({"weights": {"speed": 1.0}}, spec)
    with pytest.raises(ValueError, match="need a goal"):
        losses.Objective.from_config({"weights": {"goal": 1.0}}, spec)
    with pytest.raises(ValueError, match="ball obstacles"):
        losses.Objective.from_config({"weights": {"obs_entry": 1.0}}, spec)
    with pytest.raises(ValueError, match="vel_dims"):
        losses.Objective.from_config({"weights": {"vel": 1.0}}, spec)
    with pytest.raises(ValueError, match="t_inv"):
        losses.Objective.from_config({"weights": {"inv": 1.0}}, spec)


def test_every_term_is_differentiable():
    lo = LO.clone().requires_grad_(True)
    up = (UP + 0.1).clone().requires_grad_(True)
    region = Goal.box([1.5, 1.5], 1.0, [0, 1])
    total = (losses.overlap(lo, up, region) + losses.goal_distance(lo, up, torch.tensor([0.0, 0.0]), [0, 1])
             + losses.volume(lo, up) + losses.invariance(lo, up) + losses.velocity(lo, up, [2])
             + losses.obstacle_proximity(lo, up, torch.tensor([4.0, 0.5]), 1.5, [0, 1]))
    total.backward()
    assert torch.isfinite(lo.grad).all() and lo.grad.abs().sum() > 0
    assert torch.isfinite(up.grad).all() and up.grad.abs().sum() > 0


def test_rest_term():
    z_lo, z_up = torch.tensor([[-0.2, -0.01], [-0.6, 0.0]]), torch.tensor([[0.7, 0.02], [0.1, 0.06]])
    w = torch.tensor([0.5, 0.05])
    # row 0: v excess (0.7 - 0.45) / 0.5 = 0.5, omega inside; row 1: v (0.6 - 0.45) / 0.5 = 0.3, omega
    # (0.06 - 0.045) / 0.05 = 0.3
    assert float(losses.rest(z_lo, z_up, w, margin=0.1)) == pytest.approx(1.1)
    assert float(losses.rest(z_lo * 0.1, z_up * 0.1, w, margin=0.1)) == 0.0
    with pytest.raises(ValueError, match="positive dead-zone widths"):
        losses.rest(z_lo, z_up, torch.tensor([0.5, 0.0]))


def test_objective_rest_term_needs_the_loop():
    obj = losses.Objective.from_config({"weights": {"rest": 1.0}}, Invariance(1, 3))
    with pytest.raises(ValueError, match="needs the closed loop"):
        obj(LO, UP)


def test_invariance_violation_term():
    s_lo, s_up = torch.tensor([0.0, 0.0]), torch.tensor([2.0, 4.0])
    c_lo = torch.tensor([[0.0, 0.0], [1.0, 2.0]])
    c_up = torch.tensor([[1.0, 2.0], [2.0, 4.0]])
    i_lo = torch.tensor([[-0.2, 0.5], [1.0, 2.0]])
    i_up = torch.tensor([[1.0, 2.0], [2.5, 4.4]])
    # cell 0: x below by 0.2 (/2 = 0.1); cell 1: x above by 0.5 (/2 = 0.25), y above by 0.4 (/4 = 0.1)
    assert float(losses.invariance_violation(c_lo, c_up, i_lo, i_up, s_lo, s_up)) == pytest.approx(0.45)
    rest = torch.tensor([[0.05, 1.0], [1.0, 0.0]])  # cheaper to prove x of cell 0 and y of cell 1 frozen
    assert float(losses.invariance_violation(c_lo, c_up, i_lo, i_up, s_lo, s_up, rest)) == pytest.approx(0.3)


def test_cert_term_vanishes_on_a_resting_box_and_has_gradients():
    import reachopt as ro
    from reachopt.policies.layers import Deadzone

    torch.manual_seed(0)
    body = torch.nn.Sequential(torch.nn.Linear(3, 8), torch.nn.ReLU(), torch.nn.Linear(8, 2))
    with torch.no_grad():
        body[2].weight.mul_(1e-3)
        body[2].bias.zero_()
    loop = ro.ClosedLoop(ro.systems.Unicycle.notebook(), torch.nn.Sequential(*body, Deadzone([0.5, 0.05])))
    obj = losses.Objective.from_config({"weights": {"cert": 1.0}, "cert_partition": [2, 2, 1]}, Invariance(1, 2))
    lo = torch.tensor([[11.0, -1.0, -0.8]] * 3)
    up = torch.tensor([[13.0, 1.0, -0.7]] * 3)
    assert float(obj(lo, up, loop=loop)[0].detach()) == 0.0
    with torch.no_grad():
        body[2].weight.mul_(5e3)  # now the policy drives: the cells leave the box
    loss, terms = obj(lo, up, loop=loop)
    assert terms["cert"] > 0
    loss.backward()
    assert body[0].weight.grad is not None and float(body[0].weight.grad.abs().sum()) > 0
