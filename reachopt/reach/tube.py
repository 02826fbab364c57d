"""Reachable sets by iterated one-step bounds, and sampled true trajectories."""

from __future__ import annotations

import time
from collections.abc import Sequence
from typing import Any

import torch

from ..errors import ConfigError, InvalidSetError
from ..graph.closed_loop import ClosedLoop
from ..sets import Box

__all__ = ["ReachTube", "reach", "simulate"]


class ReachTube(list):
    """The boxes ``R_0 .. R_T`` (a list of [`Box`][reachopt.sets.Box]), with per-cell boxes when partitioned.

    Attributes:
        cells: per step, the batched box of all partition cells (``None`` without a partition).
        method: name of the bound method used.
        times: wall time of each step in seconds.
        statuses: solver status of each step.
    """

    def __init__(self, boxes: Sequence[Box], cells: list[Box] | None, method: str, times: list[float],
                 statuses: list[str]) -> None:
        super().__init__(boxes)
        self.cells = cells
        self.method = method
        self.times = times
        self.statuses = statuses

    @property
    def horizon(self) -> int:
        """Number of steps ``T``."""
        return len(self) - 1

    def widths(self) -> torch.Tensor:
        """Box widths per step, ``[T + 1, n]`` (detached)."""
        return torch.stack([b.width.detach() for b in self])


def _check_initial(loop: ClosedLoop, initial_set: Box) -> None:
    if not isinstance(initial_set, Box):
        raise TypeError(f"initial_set must be a reachopt Box, got {type(initial_set).__name__}")
    if initial_set.lower.dim() != 1:
        raise InvalidSetError("initial_set must be a single box; use partition= to split it into cells")
    if initial_set.dim != loop.state_dim:
        raise InvalidSetError(f"initial_set has {initial_set.dim} dimensions but the system state has "
                              f"{loop.state_dim}")


def reach(
    loop: ClosedLoop,
    initial_set: Box,
    horizon: int,
    method: Any = "crown",
    partition: int | Sequence[int] | None = None,
    **options: Any,
) -> ReachTube:
    """Reachable-set boxes ``R_0 = initial_set, ..., R_T`` of the closed loop.

    Each step bounds the one-step graph over the previous box with ``method`` (a verifier name such
    as ``"ibp"``, ``"crown"``, ``"alpha-crown"``, or a verifier object); ``options`` go to the named
    verifier's constructor (e.g. ``steps=`` for alpha-CROWN). Boxes follow the dtype and device of
    ``initial_set`` and are differentiable in the policy parameters for differentiable methods.

    With ``partition`` (cells per dimension), ``X_0`` is split into a grid and all cells are
    propagated together in the batch dimension; the tube holds the hull per step and ``tube.cells``
    the per-cell boxes.
    """
    from .registry import get_verifier

    _check_initial(loop, initial_set)
    if int(horizon) < 0:
        raise ConfigError(f"horizon must be >= 0, got {horizon}")
    verifier = get_verifier(method, **options)
    whole = getattr(verifier, "reach_tube", None)  # a verifier may bound the whole tube at once (fast CROWN)
    tube = whole(loop, initial_set, int(horizon), partition) if whole is not None else None
    if tube is not None:
        return tube
    stepper = verifier.stepper(loop, initial_set.dtype, initial_set.device)
    current = initial_set.split(partition) if partition is not None else initial_set
    hulls, cells, times, statuses = [initial_set], [current] if partition is not None else None, [], []
    for _ in range(int(horizon)):
        start = time.perf_counter()
        result = stepper(current)
        times.append(time.perf_counter() - start)
        statuses.append(result.status)
        current = result.box
        if cells is not None:
            cells.append(current)
            hulls.append(current.hull())
        else:
            hulls.append(current)
    return ReachTube(hulls, cells, getattr(verifier, "name", type(verifier).__name__), times, statuses)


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
    _check_initial(loop, initial_set)
    x = initial_set.sample(n, generator=generator)
    if include_corners:
        x = torch.cat([x, initial_set.corners()])
    states = [x]
    with torch.no_grad():
        for _ in range(int(horizon)):
            x = loop(x)
            states.append(x)
    return torch.stack(states)
