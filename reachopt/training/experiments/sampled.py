"""A continuous-time experiment: the unicycle as an ODE under sample-and-hold control, with reach-avoid."""

from __future__ import annotations

from ...specs import Goal, Obstacle, ReachAvoid
from .base import Experiment, TrainSettings

__all__ = ["UNICYCLE_CT_REACH_AVOID"]

_XY = [0, 1]

UNICYCLE_CT_REACH_AVOID = Experiment(
    name="unicycle-ct-reach-avoid",
    description="Continuous-time unicycle (p_x' = v cos theta, p_y' = v sin theta, theta' = omega) with the policy's "
                "output held over each 0.25 s period; bounds by validated integration (Taylor order 4, one substep, "
                "first-degree terms in the graph). X_0 = [-0.05, 0.05]^2 x [-0.02, 0.02]; reach (2.5, 1) +- 0.4 "
                "within T = 12 (3 s) while avoiding the disc of radius 0.3 around (1.3, -0.1) at every time, "
                "between samples included. MLP [16, 16] tanh with v in [-1, 2], omega in [-1.5, 1.5]; stops when "
                "the training boxes and enclosures satisfy the spec. Ours (no published source).",
    system="unicycle-ct",
    system_kwargs={"period": 0.25, "integration": {"order": 4, "substeps": 1, "graph_degree": 1}},
    policy={"kind": "mlp", "hidden": [16, 16], "activation": "tanh", "init": "glorot",
            "output_limits": [[-1.0, -1.5], [2.0, 1.5]]},
    initial_set=([-0.05, -0.05, -0.02], [0.05, 0.05, 0.02]),
    spec=ReachAvoid(Goal.box([2.5, 1.0], 0.4, _XY), [Obstacle.ball([1.3, -0.1], 0.3, _XY)], 12).to_dict(),
    loss={"weights": {"goal": 1.0, "goal_overlap": -4.0, "obstacle_overlap": 20.0, "obs_prox": 2.0, "vol": 2.0},
          "vol_dims": _XY, "prox_margin": 0.2},
    train=TrainSettings(epochs=400, lr=3e-3, check_every=10, stop_when_certified=True, checkpoint_every=50,
                        compile=False),
)
