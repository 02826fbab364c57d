"""The paper's 6D quadrotor with two ball obstacles."""

from __future__ import annotations

from ...specs import Goal, Obstacle, ReachAvoid
from .base import Experiment, TrainSettings

__all__ = ["QUADROTOR_OBSTACLES"]

_XYZ = [0, 1, 2]

QUADROTOR_OBSTACLES = Experiment(
    name="quadrotor-obstacles",
    description="Paper, quadrotor: dt 0.4, cd 0.01, cc 0.005, X_0 = [0, 1]^3 x [-0.5, 0.5]^3, goal (3, 3, 3) (a "
                "+-0.5 box here; the paper gives no size), ball obstacles (2.5, 1.5, 1.0) r 0.5 and (3, 4, 3) r 0.3, "
                "T = 20, MLP [24, 48, 24], Adam 3e-3, 3,000 epochs, weights goal 50, goal overlap -50, vel 0.05, "
                "vol 40, obs_entry 500, obs_prox 100 (m = 1). From the authors' notebook, as the paper leaves them "
                "open: acceleration clipped to +-5, gradient clip 1.0, lr x0.5 at 1000 and x0.1 at 2000, volume "
                "term |vol - vol(X_0)| / vol(X_0) on the position box. Paper loss: 2,382.",
    system="quadrotor6d",
    system_kwargs={"dt": 0.4, "cd": 0.01, "cc": 0.005, "accel_limit": 5.0},
    policy={"kind": "mlp", "hidden": [24, 48, 24], "activation": "relu", "init": "glorot"},
    initial_set=([0.0, 0.0, 0.0, -0.5, -0.5, -0.5], [1.0, 1.0, 1.0, 0.5, 0.5, 0.5]),
    spec=ReachAvoid(Goal.box([3.0, 3.0, 3.0], 0.5, _XYZ),
                    [Obstacle.ball([2.5, 1.5, 1.0], 0.5, _XYZ), Obstacle.ball([3.0, 4.0, 3.0], 0.3, _XYZ)],
                    20).to_dict(),
    loss={"weights": {"goal": 50.0, "goal_overlap": -50.0, "vel": 0.05, "vol": 40.0, "obs_entry": 500.0,
                      "obs_prox": 100.0},
          "vol_dims": _XYZ, "vol_mode": "bias", "vel_dims": [3, 4, 5], "prox_margin": 1.0},
    train=TrainSettings(epochs=3000, lr=3e-3, grad_clip=1.0, lr_milestones=(1000, 2000), lr_factors=(0.5, 0.1),
                        check_every=100, checkpoint_every=250),
    reference={"loss": 2382, "epochs": 3000},
)
