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

    For a continuous-time plant a sound method bounds the loop's
    [`enclosure_graph`][reachopt.graph.closed_loop.ClosedLoop.enclosure_graph]: one pass gives ``tube[k + 1]`` and
    the between-sample boxes ``tube.enclosures[k]``.
    """
    from .registry import get_verifier

    _check_initial(loop, initial_set)
    if int(horizon) < 0:
        raise ConfigError(f"horizon must be >= 0, got {horizon}")
    verifier = get_verifier(method, **options)
    sampled = bool(getattr(loop, "sampled_data", False))
    sound = bool(getattr(getattr(verifier, "capabilities", None), "sound", True))
    split = sampled and sound
    stepper = verifier.stepper(loop.enclosure_view() if split else loop, initial_set.dtype, initial_set.device)
    current = initial_set.split(partition) if partition is not None else initial_set
    hulls, cells, times, statuses = [initial_set], [current] if partition is not None else None, [], []
    substeps: list[Box] | None = [] if split else None
    enclosure_cells: list[Box] | None = [] if split and cells is not None else None
    for _ in range(int(horizon)):
        start = time.perf_counter()
        result = stepper(current)
        times.append(time.perf_counter() - start)
        statuses.append(result.status)
        current = result.box
        if split:
            current, during, per_cell = _split_enclosures(current, loop.state_dim)
            substeps.append(during)
            if enclosure_cells is not None:
                enclosure_cells.append(per_cell)
        if cells is not None:
            cells.append(current)
            hulls.append(current.hull())
        else:
            hulls.append(current)
    enclosures = _period_enclosures(hulls, substeps) if sampled else None
    tube = ReachTube(hulls, cells, getattr(verifier, "name", type(verifier).__name__), times, statuses,
                     enclosures, substeps, loop.system.period if sampled else None)
    tube.enclosure_cells = enclosure_cells
    return tube


def _split_enclosures(box: Box, n: int) -> tuple[Box, Box, Box | None]:
    """``(state box, substep enclosures [S, n] hulled over cells, per-cell period enclosures [C, n] or None)``
    from an enclosure graph's output box."""
    lo, up = box.lower, box.upper
    state = Box(lo[..., :n], up[..., :n], validate=False)
    s_lo, s_up = lo[..., n:].unflatten(-1, (-1, n)), up[..., n:].unflatten(-1, (-1, n))
    per_cell = None
    if s_lo.dim() == 3:  # cells: hull over them
        per_cell = Box(s_lo.amin(1), s_up.amax(1), validate=False)
        s_lo, s_up = s_lo.amin(0), s_up.amax(0)
    return state, Box(s_lo, s_up, validate=False), per_cell


def _period_enclosures(hulls: list[Box], substeps: list[Box] | None) -> list[Box]:
    """One box per period: the hull of its substep enclosures (sound methods) or of its two ends (inner)."""
    if substeps is not None:
        return [Box(s.lower.amin(0), s.upper.amax(0), validate=False) for s in substeps]
    return [hulls[k].hull(hulls[k + 1]) for k in range(len(hulls) - 1)]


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
