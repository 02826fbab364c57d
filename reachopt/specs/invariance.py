"""Invariance specifications: from ``t_inv`` on, the reachable set settles in a forward-invariant box."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch

from ..sets import Box
from .reach_avoid import SpecResult
from .regions import Goal, Obstacle, stack_boxes

__all__ = ["Invariance"]


class Invariance:
    """From step ``t_inv`` on, the reachable set settles in a forward-invariant box.

    On a reach tube without partition ``R_{t+1} = CROWN(R_t)``, so ``R_{t+1} ⊆ R_t`` for some
    ``t >= t_inv`` is itself the certificate ``CROWN(S) ⊆ S`` with ``S = R_t``; the certifier also
    searches hulls and enlarged boxes ([`reachopt.certify`][reachopt.certify]). ``goal`` and ``obstacles`` are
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
