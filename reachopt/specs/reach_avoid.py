"""Reach-avoid specifications, and the result type every spec evaluation returns."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import torch

from .regions import Goal, Obstacle, Region, stack_boxes

__all__ = ["ReachAvoid", "SpecResult"]


@dataclass
class SpecResult:
    """Outcome of evaluating a spec.

    Attributes:
        satisfied: the property holds (on the boxes: for everything they contain).
        margin: signed slack of the tightest condition (``> 0`` with room to spare).
        step: the witnessing step (goal entry ``t`` for reach-avoid, ``t`` with ``R_{t+1} ⊆ R_t``
            for invariance), ``None`` if none.
        details: per-condition numbers.
    """

    satisfied: bool
    margin: float
    step: int | None
    details: dict[str, Any] = field(default_factory=dict)


class ReachAvoid:
    """Every ``R_t`` (``t = 0..horizon``) avoids every obstacle and some ``R_t`` lies inside the goal.

    ``goal=None`` keeps only the avoidance part.
    """

    kind = "reach-avoid"

    def __init__(self, goal: Goal | None, obstacles: Sequence[Obstacle] = (), horizon: int = 0) -> None:
        if goal is not None and not isinstance(goal, Region):
            raise TypeError(f"goal must be a Goal region, got {type(goal).__name__}")
        for o in obstacles:
            if not isinstance(o, Region):
                raise TypeError(f"obstacles must be Obstacle regions, got {type(o).__name__}")
        if int(horizon) < 0:
            raise ValueError(f"horizon must be >= 0, got {horizon}")
        self.goal = goal
        self.obstacles = list(obstacles)
        self.horizon = int(horizon)

    def _margins(self, lower: torch.Tensor, upper: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        steps = lower.shape[0]
        clear = torch.full((steps,), float("inf"), dtype=lower.dtype)
        for o in self.obstacles:
            clear = torch.minimum(clear, o.clear_margin(lower, upper).detach().reshape(steps, -1).min(-1).values)
        goal = None
        if self.goal is not None:
            goal = self.goal.inside_margin(lower, upper).detach().reshape(steps, -1).min(-1).values
        return clear, goal

    def evaluate(self, boxes, tol: float = 0.0) -> SpecResult:
        """Score reachable boxes ``R_0..R_T`` (list of boxes or ``(lower, upper)`` ``[T+1, n]``).

        Obstacles need a separation ``> tol`` at every step and the goal an inside margin ``>= tol``
        at some step (the first such step is reported).
        """
        lower, upper = stack_boxes(boxes)
        clear, goal = self._margins(lower.detach(), upper.detach())
        min_clear = float(clear.min())
        avoid_ok = min_clear > tol
        step, best_goal = None, float("inf")
        if goal is not None:
            best_goal = float(goal.max())
            hits = (goal >= tol).nonzero()
            step = int(hits[0]) if len(hits) else None
        satisfied = avoid_ok and (goal is None or step is not None)
        details = {"obstacle_margin_per_step": clear.tolist(), "min_obstacle_margin": min_clear,
                   "goal_margin_per_step": None if goal is None else goal.tolist(), "best_goal_margin": best_goal}
        return SpecResult(satisfied, min(min_clear, best_goal), step, details)

    def evaluate_trajectories(self, states: torch.Tensor, tol: float = 0.0) -> SpecResult:
        """Score sampled trajectories ``[T+1, N, n]``: no state in an obstacle, all in the goal at a common step."""
        states = states.detach()
        clear, goal = self._margins(states, states)
        min_clear = float(clear.min())
        hit = torch.zeros(states.shape[1], dtype=torch.bool)
        for o in self.obstacles:
            hit |= o.contains_points(states, tol=0.0).any(0)
        step, reached = None, 1.0
        if goal is not None:
            inside = self.goal.contains_points(states, tol=tol)
            reached = float(inside.any(0).double().mean())
            common = inside.all(1).nonzero()
            step = int(common[0]) if len(common) else None
        satisfied = not bool(hit.any()) and (goal is None or step is not None)
        details = {"collided_fraction": float(hit.double().mean()), "reached_fraction": reached,
                   "min_obstacle_margin": min_clear}
        return SpecResult(satisfied, min_clear, step, details)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready description."""
        return {"kind": self.kind, "horizon": self.horizon, "goal": None if self.goal is None else self.goal.to_dict(),
                "obstacles": [o.to_dict() for o in self.obstacles]}

    def __repr__(self) -> str:
        return f"ReachAvoid(goal={self.goal!r}, obstacles={self.obstacles!r}, horizon={self.horizon})"
