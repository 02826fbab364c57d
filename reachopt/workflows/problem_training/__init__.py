"""Train or repair the controller of any problem file until it verifies (``reachopt train --problem``,
``reachopt repair``); the losses come from the problem's property
([reachopt.training.property_loss][]), the checks from the same verifier as ``reachopt verify``."""

from __future__ import annotations

from .settings import TrainTable as TrainTable
from .trainer import ProblemTrainResult as ProblemTrainResult
from .trainer import train_problem as train_problem

__all__ = ["ProblemTrainResult", "TrainTable", "train_problem"]
