"""Numerical-gradient baseline (Wang et al. 2021 style) -- UNSOUND bounds, for timing comparisons only.

Each step's "box" is the min/max over the images of the previous box's corners: real reachable sets
can leave it (a nonlinear loop maps interior points outside the corners' hull), so nothing it
produces is a certificate. The gradient is estimated by central differences on every parameter and
the policy follows plain gradient descent. The loss is the experiment's own objective.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import torch

from ..graph.closed_loop import ClosedLoop
from ..sets import Box
from .experiments import Experiment

__all__ = ["BaselineResult", "corner_tube", "train_numerical_gradient"]


def corner_tube(loop: ClosedLoop, initial_set: Box, horizon: int) -> tuple[torch.Tensor, torch.Tensor]:
    """UNSOUND boxes ``[T+1, n]``: each step the hull of the images of the previous box's corners."""
    lo, up = initial_set.lower.detach(), initial_set.upper.detach()
    lows, ups = [lo], [up]
    with torch.no_grad():
        for _ in range(int(horizon)):
            img = loop(Box(lo, up, validate=False).corners())
            lo, up = img.min(0).values, img.max(0).values
            lows.append(lo)
            ups.append(up)
    return torch.stack(lows), torch.stack(ups)


@dataclass
class BaselineResult:
    """Outcome of [`train_numerical_gradient`][reachopt.training.baselines.train_numerical_gradient]: the loop, losses
    per epoch, wall time. Not a certificate."""

    loop: ClosedLoop
    losses: list[float] = field(default_factory=list)
    seconds: float = 0.0
    sound: bool = False


def train_numerical_gradient(experiment: Experiment, epochs: int | None = None, lr: float | None = None,
                             eps: float = 1e-4, seed: int = 0) -> BaselineResult:
    """Train by central-difference gradients of the corner-bound loss and plain gradient descent (UNSOUND)."""
    loop = experiment.build_loop(seed=seed, dtype=torch.float64)
    x0 = experiment.build_initial_set(torch.float64)
    objective = experiment.build_objective()
    epochs = experiment.train.epochs if epochs is None else int(epochs)
    lr = experiment.train.lr if lr is None else float(lr)
    params = [p for p in loop.controller.parameters()]

    def loss() -> float:
        lo, up = corner_tube(loop, x0, experiment.horizon)
        return float(objective(lo, up)[0])

    result = BaselineResult(loop)
    start = time.perf_counter()
    for _ in range(epochs):
        result.losses.append(loss())
        grads = []
        with torch.no_grad():
            for p in params:
                g = torch.zeros_like(p)
                flat, gflat = p.view(-1), g.view(-1)
                for i in range(flat.numel()):
                    old = float(flat[i])
                    flat[i] = old + eps
                    plus = loss()
                    flat[i] = old - eps
                    minus = loss()
                    flat[i] = old
                    gflat[i] = (plus - minus) / (2 * eps)
                grads.append(g)
            for p, g in zip(params, grads, strict=True):
                p -= lr * g
    result.seconds = time.perf_counter() - start
    return result
