"""Named experiments (the paper's setups, the authors' notebook variants, small quick ones) and their registry."""

from __future__ import annotations

from ...names import NameTable
from .base import Experiment as Experiment
from .base import TrainSettings as TrainSettings
from .quadrotor import QUADROTOR_OBSTACLES
from .sampled import UNICYCLE_CT_REACH_AVOID
from .small import CRUISE_CONTROL, DOUBLE_INTEGRATOR, VAN_DER_POL
from .unicycle import (
    UNICYCLE_AFFINE,
    UNICYCLE_INVARIANCE,
    UNICYCLE_INVARIANCE_REST,
    UNICYCLE_NOTEBOOK,
    UNICYCLE_REACH_AVOID,
    UNICYCLE_TIGHTNESS_VOL005,
    UNICYCLE_TIGHTNESS_VOL4,
)

__all__ = ["EXPERIMENTS", "Experiment", "TrainSettings", "get_experiment"]

EXPERIMENTS: NameTable[Experiment] = NameTable("experiment", {e.name: e for e in (
    UNICYCLE_REACH_AVOID, UNICYCLE_NOTEBOOK, UNICYCLE_AFFINE, UNICYCLE_TIGHTNESS_VOL4, UNICYCLE_TIGHTNESS_VOL005,
    UNICYCLE_INVARIANCE, UNICYCLE_INVARIANCE_REST, QUADROTOR_OBSTACLES, VAN_DER_POL, CRUISE_CONTROL, DOUBLE_INTEGRATOR,
    UNICYCLE_CT_REACH_AVOID,
)})
"""Experiment name -> [Experiment][reachopt.training.experiments.base.Experiment]. Adding one is a record in a
module here plus its entry."""


def get_experiment(name: str) -> Experiment:
    """A copy of the named experiment.

    Raises:
        UnknownNameError: no such experiment (the message names the closest ones).
    """
    return EXPERIMENTS[name].with_overrides()
