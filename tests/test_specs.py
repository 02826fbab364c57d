"""Specs: region geometry, reach-avoid and invariance on boxes and on sampled trajectories."""

import pytest
import torch

from reachopt.errors import InvalidSetError
from reachopt.sets import Box
from reachopt.specs import Goal, Invariance, Obstacle, ReachAvoid, spec_from_dict


def _boxes(rows):
    return [Box(lo, up, dtype=torch.float64) for lo, up in rows]


def test_box_region_margins():
    g = Goal.box([0.0, 0.0], 1.0)
    lo, up = torch.tensor([-0.5, -0.2], dtype=torch.float64), torch.tensor([0.5, 0.7], dtype=torch.float64)
    assert float(g.inside_margin(lo, up)) == pytest.approx(0.3)
    o = Obstacle.box([3.0, 0.0], 1.0)
    assert float(o.clear_margin(lo, up)) == pytest.approx(1.5)
    shift = torch.tensor([2.0, 0.0], dtype=torch.float64)
    assert float(o.clear_margin(lo + shift, up + shift)) < 0  # overlapping


def test_ball_region_margins():
    b = Obstacle.ball([0.0, 0.0], 1.0)
    lo, up = torch.tensor([2.0, -1.0], dtype=torch.float64), torch.tensor([3.0, 1.0], dtype=torch.float64)
    assert float(b.clear_margin(lo, up)) == pytest.approx(1.0)  # nearest point (2, 0)
    g = Goal.ball([0.0, 0.0], 2.0)
    assert float(g.inside_margin(-torch.ones(2) * 0.6, torch.ones(2))) == pytest.approx(2 - 2**0.5)


def test_region_rejects_bad_dims():
    with pytest.raises(InvalidSetError, match="dims"):
        Goal.box([0.0, 0.0], 1.0, [0])
    with pytest.raises(InvalidSetError, match="exceed"):
        Goal.box([0.0, 0.0], 1.0, [0, 5]).inside_margin(torch.zeros(2), torch.zeros(2))


def test_reach_avoid_on_boxes():
    spec = ReachAvoid(Goal.box([5.0, 5.0], 1.0), [Obstacle.box([2.5, 0.0], 0.5)], 2)
    ok = _boxes([([0, 0], [1, 1]), ([2, 2], [3, 3]), ([4.5, 4.5], [5.5, 5.5])])
    res = spec.evaluate(ok)
    assert res.satisfied and res.step == 2 and res.margin == pytest.approx(0.5)
    hit = _boxes([([0, 0], [1, 1]), ([2, -0.2], [3, 0.2]), ([4.5, 4.5], [5.5, 5.5])])
    assert not spec.evaluate(hit).satisfied
    miss = _boxes([([0, 0], [1, 1]), ([2, 2], [3, 3]), ([4.5, 4.5], [6.5, 5.5])])
    res = spec.evaluate(miss)
    assert not res.satisfied and res.step is None


def test_reach_avoid_on_trajectories():
    spec = ReachAvoid(Goal.box([5.0, 5.0], 1.0), [Obstacle.box([2.5, 0.0], 0.5)], 2)
    states = torch.tensor([[[0.0, 0.0], [0.1, 0.2]], [[2.0, 2.0], [1.0, 1.0]], [[5.0, 5.0], [5.5, 4.5]]],
                          dtype=torch.float64)
    res = spec.evaluate_trajectories(states)
    assert res.satisfied and res.step == 2 and res.details["collided_fraction"] == 0.0
    states[1, 1] = torch.tensor([2.5, 0.0])
    res = spec.evaluate_trajectories(states)
    assert not res.satisfied and res.details["collided_fraction"] == 0.5


def test_invariance_on_boxes_and_trajectories():
    spec = Invariance(1, 3)
    boxes = _boxes([([0, 0], [9, 9]), ([0, 0], [2, 2]), ([0.5, 0.5], [2.5, 1.5]), ([0.6, 0.6], [2.0, 1.4])])
    res = spec.evaluate(boxes)
    assert res.satisfied and res.step == 2  # R_2 -> R_3 shrinks; R_1 -> R_2 does not
    states = torch.tensor([[[5.0, 5.0]], [[1.0, 1.0]], [[1.1, 1.0]], [[1.05, 1.0]]], dtype=torch.float64)
    s = Box([0.9, 0.9], [1.2, 1.1], dtype=torch.float64)
    assert spec.evaluate_trajectories(states, s).satisfied
    states[3, 0, 0] = 3.0
    assert not spec.evaluate_trajectories(states, s).satisfied


def test_spec_round_trip():
    spec = ReachAvoid(Goal.box([1.0, 2.0], 0.5), [Obstacle.ball([0.0, 0.0, 1.0], 0.3, [0, 1, 2])], 7)
    again = spec_from_dict(spec.to_dict())
    assert again.to_dict() == spec.to_dict()
    inv = Invariance(3, 9, Goal.box([1.0, 2.0], 0.5))
    assert spec_from_dict(inv.to_dict()).to_dict() == inv.to_dict()
    with pytest.raises(ValueError, match="unknown spec kind"):
        spec_from_dict({"kind": "liveness"})
    with pytest.raises(ValueError, match="t_inv"):
        Invariance(5, 3)
