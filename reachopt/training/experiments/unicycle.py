"""Unicycle experiments of the paper (reach-avoid, tightness, invariance) and the authors' notebook variants.

Overlap weights: the paper prints "obstacle overlap -15, goal overlap 20"; read literally the obstacle
term would be a reward. We keep the magnitudes and give each term the sign of its role (obstacle
overlap a penalty, goal overlap a reward): ``obstacle_overlap = 15``, ``goal_overlap = -20``.
"""

from __future__ import annotations

import dataclasses
import math

from ...specs import Goal, Invariance, Obstacle, ReachAvoid
from .base import Experiment, TrainSettings

__all__ = [
    "UNICYCLE_AFFINE",
    "UNICYCLE_INVARIANCE",
    "UNICYCLE_INVARIANCE_REST",
    "UNICYCLE_NOTEBOOK",
    "UNICYCLE_REACH_AVOID",
    "UNICYCLE_TIGHTNESS_VOL005",
    "UNICYCLE_TIGHTNESS_VOL4",
]

_NOTEBOOK_SYSTEM = {"dt": 0.1, "v_limits": [-7.0, 7.0], "w_limits": [-math.pi, math.pi]}
_PAPER_NET = {"kind": "mlp", "hidden": [16, 32, 16], "activation": "relu", "init": "paper"}
_NOTEBOOK_NET = {"kind": "mlp", "hidden": [16, 32, 16], "activation": "relu", "init": "glorot"}
_XY = [0, 1]


def _paper_reach_avoid() -> dict:
    goal = Goal.box([7.0, 7.0], 0.5, _XY)
    obstacles = [Obstacle.box([2.0, 4.0], 0.5, _XY), Obstacle.box([8.0, 2.0], 0.5, _XY)]
    return ReachAvoid(goal, obstacles, 24).to_dict()


UNICYCLE_REACH_AVOID = Experiment(
    name="unicycle-reach-avoid",
    description="Paper, Fig. reach-avoid: unicycle (dt = 1), X_0 = (0, 1) +- 0.1 (theta in [-0.1, 0.1], unstated "
                "in the paper), obstacles (2, 4) and (8, 2) +- 0.5, goal (7, 7) +- 0.5, T = 24, MLP [16, 32, 16] "
                "ReLU with the paper's init, Adam 1e-4, 20,000 epochs.",
    system="unicycle",
    system_kwargs={"dt": 1.0},
    policy=_PAPER_NET,
    initial_set=([-0.1, 0.9, -0.1], [0.1, 1.1, 0.1]),
    spec=_paper_reach_avoid(),
    loss={"weights": {"goal": 8.0, "obstacle_overlap": 15.0, "goal_overlap": -20.0, "vol": 0.5}, "vol_dims": _XY},
    train=TrainSettings(epochs=20000, lr=1e-4, check_every=100, checkpoint_every=500),
    reference={"epochs": 20000, "certified": True},
)

UNICYCLE_AFFINE = Experiment(
    name="unicycle-affine",
    description="The paper's reach-avoid setup with an affine policy u = K x + k instead of the MLP.",
    system="unicycle",
    system_kwargs={"dt": 1.0},
    policy={"kind": "affine", "init": "paper"},
    initial_set=UNICYCLE_REACH_AVOID.initial_set,
    spec=_paper_reach_avoid(),
    loss=UNICYCLE_REACH_AVOID.loss,
    train=TrainSettings(epochs=20000, lr=1e-3, check_every=100, checkpoint_every=500),
)

UNICYCLE_NOTEBOOK = Experiment(
    name="unicycle-notebook",
    description="The authors' notebook variant of the reach-avoid run: dt = 0.1, v in [-7, 7], omega in [-pi, pi], "
                "X_0 = [0, 1] x [0, 1] x [0, pi/6], box obstacles [2, 3] x [4, 5] and [7.75, 8.75] x [1.75, 2.75], "
                "goal (7, 7) +- 0.5, Glorot init, weights goal 8, goal overlap -15 (reward), obstacle overlap 20, "
                "vol 4 on the xy area.",
    system="unicycle",
    system_kwargs=_NOTEBOOK_SYSTEM,
    policy=_NOTEBOOK_NET,
    initial_set=([0.0, 0.0, 0.0], [1.0, 1.0, math.pi / 6]),
    spec=ReachAvoid(Goal.box([7.0, 7.0], 0.5, _XY),
                    [Obstacle.box([2.5, 4.5], 0.5, _XY), Obstacle.box([8.25, 2.25], 0.5, _XY)], 24).to_dict(),
    loss={"weights": {"goal": 8.0, "goal_overlap": -15.0, "obstacle_overlap": 20.0, "vol": 4.0}, "vol_dims": _XY},
    train=TrainSettings(epochs=20000, lr=1e-4, check_every=100, checkpoint_every=500),
)


def _tightness(name: str, w_vol: float) -> Experiment:
    return Experiment(
        name=name,
        description=f"Tightness study (paper: w_vol = 4 vs 0.05), notebook setup: dt = 0.1 with clipped controls, "
                    f"X_0 = [0, 1] x [9, 10] x [0, pi/6], goal (12, 0) +- 0.5, no obstacles, T = 22, "
                    f"w_vol = {w_vol}.",
        system="unicycle",
        system_kwargs=_NOTEBOOK_SYSTEM,
        policy=_NOTEBOOK_NET,
        initial_set=([0.0, 9.0, 0.0], [1.0, 10.0, math.pi / 6]),
        spec=ReachAvoid(Goal.box([12.0, 0.0], 0.5, _XY), [], 22).to_dict(),
        loss={"weights": {"goal": 8.0, "goal_overlap": -15.0, "vol": w_vol}, "vol_dims": _XY},
        train=TrainSettings(epochs=20000, lr=1e-4, check_every=100, checkpoint_every=500),
    )


UNICYCLE_TIGHTNESS_VOL4 = _tightness("unicycle-tightness-vol4", 4.0)
UNICYCLE_TIGHTNESS_VOL005 = _tightness("unicycle-tightness-vol005", 0.05)

def _invariance(name: str, deadzone: list[float] | None, note: str) -> Experiment:
    policy = dict(_NOTEBOOK_NET) if deadzone is None else {**_NOTEBOOK_NET, "output_deadzone": deadzone}
    return Experiment(
        name=name,
        description="Paper, invariance: X_0 = [0, 1] x [9, 10] x [0, pi/6], obstacles (8, 8) and (4, 4) +- 0.5, "
                    "goal (12, 0) +- 0.5, weights goal 8, obstacle overlap 20, goal overlap 15 (as a reward), inv "
                    "100 from t_inv = 22, T = 40, Adam 1e-4 (notebook dynamics dt = 0.1 with clipped controls). "
                    "Paper: invariant box x in [8.417, 13.911], y in [-0.553, 0.458] (R_23 inside R_22), loss "
                    "1,293 at 16,400 epochs. " + note,
        system="unicycle",
        system_kwargs=_NOTEBOOK_SYSTEM,
        policy=policy,
        initial_set=([0.0, 9.0, 0.0], [1.0, 10.0, math.pi / 6]),
        spec=Invariance(22, 40, Goal.box([12.0, 0.0], 0.5, _XY),
                        [Obstacle.box([8.0, 8.0], 0.5, _XY), Obstacle.box([4.0, 4.0], 0.5, _XY)]).to_dict(),
        loss={"weights": {"goal": 8.0, "obstacle_overlap": 20.0, "goal_overlap": -15.0, "inv": 100.0}},
        train=TrainSettings(epochs=20000, lr=1e-4, check_every=100, checkpoint_every=500),
        reference={"loss": 1293, "epochs": 16400, "invariant_x": [8.417, 13.911], "invariant_y": [-0.553, 0.458],
                   "t": 22},
    )


UNICYCLE_INVARIANCE = _invariance(
    "unicycle-invariance", None,
    "The paper's plain MLP. Its tube converges, but no invariant box can be certified: a unicycle box is invariant "
    "only if v is exactly 0 at two of its corners, which a plain ReLU network does not give (see "
    "unicycle-invariance-rest).")

UNICYCLE_INVARIANCE_REST = dataclasses.replace(
    _invariance("unicycle-invariance-rest", [1.0, 0.05], ""),
    description="Ours: the paper's invariance setup made certifiable. Fine-tunes a trained unicycle-invariance "
                "policy (--init-from DIR) with a dead zone appended (|v| < 1 and |omega| < 0.05 give exactly 0), "
                "a rest term (weight 20) on the dead-zone input bounds of R_22..R_40, and a cert term (weight "
                "1000) that relaxes the invariance check on the 4 x 4 x 1 cells of R_40 enlarged by 10%. Adam "
                "1e-3; the float64 certification rule is checked every 100 epochs and training stops once it "
                "passes. A plain network cannot be certified (docs/concepts/invariance.md).",
    init_from="unicycle-invariance",
    train=TrainSettings(epochs=4000, lr=1e-3, check_every=100, stop_when_certified=True, checkpoint_every=500),
)
UNICYCLE_INVARIANCE_REST.loss = {
    "weights": {**UNICYCLE_INVARIANCE_REST.loss["weights"], "rest": 20.0, "cert": 1000.0},
    "rest_margin": 0.1, "cert_partition": [4, 4, 1], "cert_pad": 0.1,
}
