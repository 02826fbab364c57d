"""Small systems: Van der Pol (the paper's timing comparison), cruise control, double integrator."""

from __future__ import annotations

from ...specs import Goal, Obstacle, ReachAvoid
from .base import Experiment, TrainSettings

__all__ = ["CRUISE_CONTROL", "DOUBLE_INTEGRATOR", "VAN_DER_POL"]

VAN_DER_POL = Experiment(
    name="van-der-pol",
    description="Paper, training-time comparison with numerical gradients (Wang et al. 2021): Van der Pol, dt 0.1, "
                "T = 14, net [2, 2, 1], 5,000 epochs. The paper does not print X_0 or the goal; ours: X_0 = "
                "[0.9, 1.1]^2, goal [-0.4, 0.4]^2. Paper: 44.52 s (ours) vs 187.60 s (numerical gradients).",
    system="van-der-pol",
    system_kwargs={"dt": 0.1, "mu": 1.0},
    policy={"kind": "mlp", "hidden": [2], "activation": "relu", "init": "glorot"},
    initial_set=([0.9, 0.9], [1.1, 1.1]),
    spec=ReachAvoid(Goal.box([0.0, 0.0], 0.4, [0, 1]), [], 14).to_dict(),
    loss={"weights": {"goal": 1.0, "goal_overlap": -2.0, "vol": 1.0}, "vol_dims": [0, 1]},
    train=TrainSettings(epochs=5000, lr=1e-2, check_every=50, checkpoint_every=500),
    reference={"seconds_ours": 44.52, "seconds_numerical": 187.60, "epochs": 5000},
)

CRUISE_CONTROL = Experiment(
    name="cruise-control",
    description="Cruise control behind a lead car at 20 m/s (Wang et al. 2021 publish no details; ours): state "
                "(gap, speed), X_0 = [28, 30] x [22, 24], T = 20 (dt 0.1), goal speed 20 +- 1 with gap 20..30, "
                "obstacle: gap below 20 m.",
    system="cruise-control",
    system_kwargs={},
    policy={"kind": "mlp", "hidden": [16, 16], "activation": "relu", "init": "glorot"},
    initial_set=([28.0, 22.0], [30.0, 24.0]),
    spec=ReachAvoid(Goal.box([25.0, 20.0], [5.0, 1.0], [0, 1]), [Obstacle.box([10.0, 20.0], [10.0, 20.0], [0, 1])],
                    20).to_dict(),
    loss={"weights": {"goal": 1.0, "goal_overlap": -2.0, "obstacle_overlap": 10.0, "vol": 0.5}, "vol_dims": [0, 1]},
    train=TrainSettings(epochs=2000, lr=3e-3, check_every=20, checkpoint_every=200),
)

DOUBLE_INTEGRATOR = Experiment(
    name="double-integrator",
    description="Small, quick check: double integrator x+ = [[1, 1], [0, 1]] x + [0.5, 1] u with u in [-1, 1], "
                "X_0 = [2.5, 3] x [-0.25, 0.25] (the nfl_veripy set), reach [-1, 1]^2 within T = 8 while avoiding "
                "the overshoot region x < -1.5.",
    system="double-integrator",
    system_kwargs={"control_limits": [-1.0, 1.0]},
    policy={"kind": "mlp", "hidden": [10, 5], "activation": "relu", "init": "glorot"},
    initial_set=([2.5, -0.25], [3.0, 0.25]),
    spec=ReachAvoid(Goal.box([0.0, 0.0], 1.0, [0, 1]), [Obstacle.box([-3.0, 0.0], [1.5, 3.0], [0, 1])], 8).to_dict(),
    loss={"weights": {"goal": 1.0, "goal_overlap": -2.0, "obstacle_overlap": 5.0, "vol": 1.0}, "vol_dims": [0, 1]},
    train=TrainSettings(epochs=300, lr=3e-2, check_every=10, stop_when_certified=True, checkpoint_every=50),
)
