"""A continuous-time plant in training and certification: gradients, the between-sample avoidance rule, and the
continuous-time experiment end to end (``reachopt train`` then ``reachopt certify`` in the slow suite)."""

from __future__ import annotations

import pytest
import torch

import reachopt as ro
from reachopt.certify import certify
from reachopt.engine import reach
from reachopt.specs import Goal, Obstacle, ReachAvoid, stack_boxes
from reachopt.training.experiments import get_experiment
from reachopt.training.train import train

DT = torch.float64


def test_experiment_gradients_reach_every_parameter():
    exp = get_experiment("unicycle-ct-reach-avoid")
    loop, obj = exp.build_loop(seed=1), exp.build_objective()
    assert loop.sampled_data
    tube = reach(loop, exp.build_initial_set(), 4, method="crown")
    loss, _ = obj(*stack_boxes(list(tube)), loop=loop)
    loss.backward()
    for name, p in loop.controller.named_parameters():
        assert p.grad is not None and bool(torch.isfinite(p.grad).all()) and float(p.grad.abs().sum()) > 0, name


def test_a_few_epochs_train_and_certify(tmp_path):
    exp = get_experiment("unicycle-ct-reach-avoid").with_overrides(epochs=3, check_every=1)
    result = train(exp, seed=0, out_dir=tmp_path, progress=False)
    assert result.epochs == 3 and all("satisfied" in h for h in result.history)
    cert = certify(result.loop, exp.build_initial_set(DT), exp.build_spec(), samples=200)
    assert len(cert["enclosures"]) == exp.horizon and cert["period"] == 0.25
    assert len(cert["obstacle_margin_between_samples"]) == exp.horizon
    assert cert["sampled"]["outside_boxes"] == 0


def _straight_line_loop():
    """Unit speed to the right whatever the policy: x' = 1, y' = 0 (period 1 s)."""
    plant = ro.System.from_ode(lambda x, u: torch.stack([1 + 0 * u[:, 0], 0 * x[:, 1]], 1), state_dim=2,
                               control_dim=1, period=1.0)
    return ro.ClosedLoop(plant, ro.policies.MLP(2, [4], 1).double())


def test_an_obstacle_between_samples_fails_the_certificate():
    """Samples at x = 0, 1, 2 clear the obstacle [0.4, 0.6]; the trajectory in between does not."""
    loop = _straight_line_loop()
    x0 = ro.Box([-0.01, -0.01], [0.01, 0.01], dtype=DT)
    obstacle = Obstacle.box([0.5, 0.0], [0.1, 0.1], [0, 1])
    spec = ReachAvoid(Goal.box([2.0, 0.0], 0.5, [0, 1]), [obstacle], 2)
    cert = certify(loop, x0, spec, samples=100)
    assert min(cert["obstacle_margin_per_step"]) > 0  # every sample-time box is clear ...
    assert min(cert["obstacle_margin_between_samples"]) < 0  # ... the first period's enclosure is not
    assert not cert["verified"]
    clear = ReachAvoid(spec.goal, [Obstacle.box([0.5, 1.0], [0.1, 0.1], [0, 1])], 2)
    assert certify(loop, x0, clear, samples=100)["verified"]


@pytest.mark.slow
def test_continuous_time_experiment_trains_and_certifies(tmp_path):
    """The shipped experiment reaches its certificate within its epoch budget (about 230 epochs, 1.5 minutes)."""
    from reachopt.workflows.certify_run import certify_run, check_certificate

    exp = get_experiment("unicycle-ct-reach-avoid")
    result = train(exp, seed=0, out_dir=tmp_path, progress=False)
    assert result.stopped == "certified"
    cert = certify_run(tmp_path)
    assert cert["verified"] and cert["goal_step"] is not None
    assert min(cert["obstacle_margin_between_samples"]) > 0
    assert check_certificate(tmp_path / "certificate.json") == []
