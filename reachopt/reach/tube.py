"""Reach tubes (the boxes a reach computation gives) and sampled true trajectories."""

from __future__ import annotations

from collections.abc import Sequence

import torch

from ..errors import InvalidSetError
from ..graph.closed_loop import ClosedLoop
from ..sets import Box

__all__ = ["ReachTube", "check_initial", "simulate"]


class ReachTube(list):
    """The boxes ``R_0 .. R_T`` (a list of [`Box`][reachopt.sets.Box]), with per-cell boxes when partitioned.

    ``tube[k]`` bounds the state at step ``k`` (at time ``k h`` for a continuous-time plant of period ``h``).

    Attributes:
        cells: per step, the batched box of all partition cells (``None`` without a partition).
        method: name of the bound method used.
        times: wall time of each step in seconds.
        statuses: solver status of each step.
        enclosures: continuous-time plants only (else ``None``): ``enclosures[k]`` (``k = 0 .. T-1``) bounds the
            state at every time in ``[k h, (k + 1) h]``. Sound for sound methods; for inner-bound methods
            (sampling, nlp) it is the hull of ``tube[k]`` and ``tube[k + 1]``, an inner bound.
        substep_enclosures: continuous-time plants and sound methods only: ``substep_enclosures[k]`` is a batched
            box ``[S, n]``, row ``j`` bounding the state over ``[k h + j tau, k h + (j + 1) tau]``.
        enclosure_cells: with a partition (continuous-time plants, sound methods): per period, the batched box
            ``[C, n]`` of each cell's enclosure over the period.
        period: the sample period ``h`` (``None`` for discrete-time systems).
    """

    def __init__(self, boxes: Sequence[Box], cells: list[Box] | None, method: str, times: list[float],
                 statuses: list[str], enclosures: list[Box] | None = None,
                 substep_enclosures: list[Box] | None = None, period: float | None = None) -> None:
        super().__init__(boxes)
        self.cells = cells
        self.method = method
        self.times = times
        self.statuses = statuses
        self.enclosures = enclosures
        self.substep_enclosures = substep_enclosures
        self.period = period
        self.enclosure_cells: list[Box] | None = None

    @property
    def horizon(self) -> int:
        """Number of steps ``T``."""
        return len(self) - 1

    def widths(self) -> torch.Tensor:
        """Box widths per step, ``[T + 1, n]`` (detached)."""
        return torch.stack([b.width.detach() for b in self])


def check_initial(loop: ClosedLoop, initial_set: Box) -> None:
    """Raise a clear error unless ``initial_set`` is one box of the loop's state dimension."""
    if not isinstance(initial_set, Box):
        raise TypeError(f"initial_set must be a reachopt Box, got {type(initial_set).__name__}")
    if initial_set.lower.dim() != 1:
        raise InvalidSetError("initial_set must be a single box; use partition= to split it into cells")
    if initial_set.dim != loop.state_dim:
        raise InvalidSetError(f"initial_set has {initial_set.dim} dimensions but the system state has "
                              f"{loop.state_dim}")


def simulate(
    loop: ClosedLoop,
    initial_set: Box,
    horizon: int,
    n: int,
    generator: torch.Generator | None = None,
    include_corners: bool = False,
) -> torch.Tensor:
    """Sample ``n`` initial states uniformly from ``initial_set`` and roll the true loop forward.

    Returns the states as a tensor ``[horizon + 1, n (+ 2**dim corners), state_dim]`` (no gradients).
    """
    check_initial(loop, initial_set)
    x = initial_set.sample(n, generator=generator)
    if include_corners:
        x = torch.cat([x, initial_set.corners()])
    states = [x]
    with torch.no_grad():
        for _ in range(int(horizon)):
            x = loop(x)
            states.append(x)
    return torch.stack(states)
