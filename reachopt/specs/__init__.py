"""Specifications on reachable boxes: goal and obstacle regions, reach-avoid, invariance."""

from __future__ import annotations

from typing import Any

from .invariance import Invariance as Invariance
from .reach_avoid import ReachAvoid as ReachAvoid
from .reach_avoid import SpecResult as SpecResult
from .regions import Goal as Goal
from .regions import Obstacle as Obstacle
from .regions import Region as Region
from .regions import stack_boxes as stack_boxes

__all__ = ["Goal", "Invariance", "Obstacle", "ReachAvoid", "Region", "SpecResult", "spec_from_dict", "stack_boxes"]


def spec_from_dict(d: dict[str, Any]) -> ReachAvoid | Invariance:
    """Rebuild a spec from [`ReachAvoid.to_dict`][reachopt.specs.reach_avoid.ReachAvoid.to_dict] /
    [`Invariance.to_dict`][reachopt.specs.invariance.Invariance.to_dict]."""
    goal = Goal.from_dict(d["goal"]) if d.get("goal") else None
    obstacles = [Obstacle.from_dict(o) for o in d.get("obstacles", [])]
    if d.get("kind") == ReachAvoid.kind:
        return ReachAvoid(goal, obstacles, d["horizon"])
    if d.get("kind") == Invariance.kind:
        return Invariance(d["t_inv"], d["horizon"], goal, obstacles)
    raise ValueError(f"unknown spec kind {d.get('kind')!r}; expected 'reach-avoid' or 'invariance'")
