"""Specifications on reachable boxes: goal and obstacle regions, reach-avoid, invariance.

A region is a box or a ball over chosen state coordinates (``dims``, usually the positional ones).
Geometry works on stacked box corners ``lower, upper`` of shape ``[..., n]`` so the same code
scores a list of reachable boxes and sampled trajectories (a point is a box with ``lower == upper``).
Margins are signed distances: positive means the property holds with that much room.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import torch

from .errors import InvalidSetError
from .sets import Ball, Box

__all__ = [
    "Goal",
    "Invariance",
    "Obstacle",
    "ReachAvoid",
    "Region",
    "SpecResult",
    "spec_from_dict",
    "stack_boxes",
]


def stack_boxes(boxes: Sequence[Box] | tuple[torch.Tensor, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
    """``(lower, upper)`` tensors ``[T + 1, n]`` from a list of boxes (or a pair of tensors, unchanged)."""
    if isinstance(boxes, tuple) and len(boxes) == 2 and isinstance(boxes[0], torch.Tensor):
        return boxes
    boxes = list(boxes)
    if not boxes:
        raise InvalidSetError("need at least one box")
    return torch.stack([b.lower for b in boxes]), torch.stack([b.upper for b in boxes])


class Region:
    """A box or ball region over the state coordinates ``dims``.

    Args:
        shape: a :class:`~reachopt.sets.Box` with one entry per dim, or a :class:`~reachopt.sets.Ball`.
        dims: the state coordinates the region constrains (default: the ball's dims, or ``0..k-1``).
    """

    kind = "region"

    def __init__(self, shape: Box | Ball, dims: Sequence[int] | None = None) -> None:
        if isinstance(shape, Ball):
            dims = shape.dims if dims is None else list(dims)
            self.shape: Box | Ball = Ball(shape.center.double(), shape.radius, dims)
        elif isinstance(shape, Box):
            if shape.lower.dim() != 1:
                raise InvalidSetError("a region box must be a single box, not a batch")
            dims = list(range(shape.dim)) if dims is None else list(dims)
            self.shape = shape.detach().to(torch.float64)
        else:
            raise TypeError(f"region shape must be a Box or Ball, got {type(shape).__name__}")
        self.dims = [int(d) for d in dims]
        if len(self.dims) != self._size() or len(set(self.dims)) != len(self.dims) or min(self.dims) < 0:
            raise InvalidSetError(f"region over {self._size()} coordinates needs as many distinct dims, "
                                  f"got dims={self.dims}")

    # ------------------------------------------------------------------ constructors
    @classmethod
    def box(cls, center: Sequence[float], half_width: Sequence[float] | float, dims: Sequence[int] | None = None):
        """Region ``center +- half_width`` (a box)."""
        return cls(Box.from_center(list(center), half_width, dtype=torch.float64), dims)

    @classmethod
    def ball(cls, center: Sequence[float], radius: float, dims: Sequence[int] | None = None):
        """Region ``||x[dims] - center|| <= radius``."""
        return cls(Ball(torch.tensor(list(center), dtype=torch.float64), radius, dims), dims)

    def _size(self) -> int:
        return self.shape.center.numel() if isinstance(self.shape, Ball) else self.shape.dim

    @property
    def is_ball(self) -> bool:
        """Whether the region is a ball."""
        return isinstance(self.shape, Ball)

    @property
    def center(self) -> torch.Tensor:
        """Centre over ``dims`` (float64)."""
        return self.shape.center

    @property
    def half_widths(self) -> torch.Tensor:
        """Half widths ``r_i`` of the region's bounding box (``radius`` in every dim for a ball)."""
        if isinstance(self.shape, Ball):
            return torch.full_like(self.shape.center, self.shape.radius)
        return self.shape.radius

    def bounding_box(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Corners ``(c - r, c + r)`` of the bounding box over ``dims``."""
        return self.center - self.half_widths, self.center + self.half_widths

    # ------------------------------------------------------------------ geometry
    def _sel(self, lower: torch.Tensor, upper: torch.Tensor):
        n = lower.shape[-1]
        if max(self.dims) >= n:
            raise InvalidSetError(f"region dims {self.dims} exceed the state dimension {n}")
        lo, up = lower[..., self.dims], upper[..., self.dims]
        return lo, up, self.center.to(lo), self.half_widths.to(lo)

    def inside_margin(self, lower: torch.Tensor, upper: torch.Tensor) -> torch.Tensor:
        """How far the box ``[lower, upper]`` lies inside the region (``>= 0``: inside), shape ``[...]``."""
        lo, up, c, r = self._sel(lower, upper)
        if self.is_ball:
            far = torch.maximum((lo - c).abs(), (up - c).abs())
            return self.shape.radius - far.norm(dim=-1)
        return torch.minimum(lo - (c - r), (c + r) - up).min(-1).values

    def clear_margin(self, lower: torch.Tensor, upper: torch.Tensor) -> torch.Tensor:
        """Separation of the box from the region (``> 0``: disjoint), shape ``[...]``."""
        lo, up, c, r = self._sel(lower, upper)
        if self.is_ball:
            nearest = torch.minimum(torch.maximum(c, lo), up)
            return (nearest - c).norm(dim=-1) - self.shape.radius
        return torch.maximum((c - r) - up, lo - (c + r)).max(-1).values

    def contains_points(self, points: torch.Tensor, tol: float = 0.0) -> torch.Tensor:
        """Which points ``[..., n]`` lie in the (closed) region, enlarged by ``tol``."""
        return self.inside_margin(points, points) >= -tol

    # ------------------------------------------------------------------ serialisation
    def to_dict(self) -> dict[str, Any]:
        """JSON-ready description."""
        if self.is_ball:
            return {"shape": "ball", "center": self.center.tolist(), "radius": self.shape.radius, "dims": self.dims}
        return {"shape": "box", "lower": self.shape.lower.tolist(), "upper": self.shape.upper.tolist(),
                "dims": self.dims}

    @classmethod
    def from_dict(cls, d: dict[str, Any]):
        """Inverse of :meth:`to_dict`."""
        if d.get("shape") == "ball":
            return cls.ball(d["center"], d["radius"], d["dims"])
        if d.get("shape") == "box":
            return cls(Box(d["lower"], d["upper"], dtype=torch.float64), d["dims"])
        raise InvalidSetError(f"unknown region shape {d.get('shape')!r} (expected 'box' or 'ball')")

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.shape!r}, dims={self.dims})"


class Goal(Region):
    """A region the reachable set must enter."""

    kind = "goal"


class Obstacle(Region):
    """A region every reachable set must avoid."""

    kind = "obstacle"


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


class Invariance:
    """From step ``t_inv`` on, the reachable set settles in a forward-invariant box.

    On a reach tube without partition ``R_{t+1} = CROWN(R_t)``, so ``R_{t+1} ⊆ R_t`` for some
    ``t >= t_inv`` is itself the certificate ``CROWN(S) ⊆ S`` with ``S = R_t``; the certifier also
    searches hulls and enlarged boxes (:mod:`reachopt.certify`). ``goal`` and ``obstacles`` are
    optional: the losses use them, and the certificate reports whether the tube avoids the obstacles.
    """

    kind = "invariance"

    def __init__(self, t_inv: int, horizon: int, goal: Goal | None = None, obstacles: Sequence[Obstacle] = ()) -> None:
        if not 0 <= int(t_inv) <= int(horizon):
            raise ValueError(f"need 0 <= t_inv <= horizon, got t_inv={t_inv}, horizon={horizon}")
        self.t_inv = int(t_inv)
        self.horizon = int(horizon)
        self.goal = goal
        self.obstacles = list(obstacles)

    def evaluate(self, boxes, tol: float = 0.0) -> SpecResult:
        """First ``t >= t_inv`` with ``R_{t+1} ⊆ R_t`` (each face inside by ``>= tol``)."""
        lower, upper = (x.detach() for x in stack_boxes(boxes))
        lo, up = lower.reshape(lower.shape[0], -1), upper.reshape(upper.shape[0], -1)
        margins = torch.minimum(lo[1:] - lo[:-1], up[:-1] - up[1:]).min(-1).values[self.t_inv:]
        if margins.numel() == 0:
            return SpecResult(False, float("-inf"), None, {"containment_margin_per_step": []})
        hits = (margins >= tol).nonzero()
        step = int(hits[0]) + self.t_inv if len(hits) else None
        return SpecResult(step is not None, float(margins.max()), step,
                          {"containment_margin_per_step": margins.tolist()})

    def evaluate_trajectories(self, states: torch.Tensor, invariant_set: Box | None = None,
                              tol: float = 0.0) -> SpecResult:
        """Sampled check: states that are in the box ``S`` stay in ``S`` at every later step.

        ``S`` defaults to the hull of the sampled states at ``t_inv`` (a sampled proxy, not a proof).
        """
        states = states.detach()
        if invariant_set is None:
            s = states[self.t_inv]
            invariant_set = Box(s.min(0).values, s.max(0).values)
        inside = invariant_set.to(states.dtype).contains(states, tol=tol)  # [T+1, N]
        entered = torch.cummax(inside.int(), 0).values.bool()
        escaped = (entered & ~inside).any(0)
        satisfied = not bool(escaped.any())
        first = inside.all(1).nonzero()
        step = int(first[0]) if len(first) else None
        return SpecResult(satisfied, 0.0, step, {"escaped_fraction": float(escaped.double().mean()),
                                                 "entered_fraction": float(inside.any(0).double().mean())})

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready description."""
        return {"kind": self.kind, "t_inv": self.t_inv, "horizon": self.horizon,
                "goal": None if self.goal is None else self.goal.to_dict(),
                "obstacles": [o.to_dict() for o in self.obstacles]}

    def __repr__(self) -> str:
        return f"Invariance(t_inv={self.t_inv}, horizon={self.horizon})"


def spec_from_dict(d: dict[str, Any]) -> ReachAvoid | Invariance:
    """Rebuild a spec from :meth:`ReachAvoid.to_dict` / :meth:`Invariance.to_dict`."""
    goal = Goal.from_dict(d["goal"]) if d.get("goal") else None
    obstacles = [Obstacle.from_dict(o) for o in d.get("obstacles", [])]
    if d.get("kind") == ReachAvoid.kind:
        return ReachAvoid(goal, obstacles, d["horizon"])
    if d.get("kind") == Invariance.kind:
        return Invariance(d["t_inv"], d["horizon"], goal, obstacles)
    raise ValueError(f"unknown spec kind {d.get('kind')!r}; expected 'reach-avoid' or 'invariance'")
