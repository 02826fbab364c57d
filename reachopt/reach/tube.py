"""Reachable sets by iterated one-step bounds, and sampled true trajectories."""

from __future__ import annotations

import operator
import time
from collections.abc import Sequence
from typing import Any

import torch

from ..errors import ConfigError, InvalidSetError
from ..graph.closed_loop import ClosedLoop
from ..sets import Box

__all__ = ["ReachTube", "initial_cells", "make_stepper", "reach", "reach_cells", "simulate"]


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
    partition: int | Sequence[int] | Box | None = None,
    unroll: int = 1,
    **options: Any,
) -> ReachTube:
    """Reachable-set boxes ``R_0 = initial_set, ..., R_T`` of the closed loop.

    Each step bounds the one-step graph over the previous box with ``method`` (a verifier name such
    as ``"ibp"``, ``"crown"``, ``"alpha-crown"``, or a verifier object); ``options`` go to the named
    verifier's constructor (e.g. ``steps=`` for alpha-CROWN). Boxes follow the dtype and device of
    ``initial_set`` and are differentiable in the policy parameters for differentiable methods.

    With ``partition`` (cells per dimension), ``X_0`` is split into a grid and all cells are
    propagated together in the batch dimension; the tube holds the hull per step and ``tube.cells``
    the per-cell boxes. ``partition`` may also be the cells themselves, a batched box ``[N, n]`` whose union
    covers ``initial_set`` (checked exactly; e.g. the cells of a refinement).

    With ``unroll=k`` (``k >= 1``; ``1`` is the iterated one-step bound) each ``R_t`` is bounded over the
    ``k``-step unrolled loop from ``R_{t-k}`` ([reachopt.bounds.unrolled][]); ``ibp``, ``crown`` and
    ``alpha-crown`` support it (an ``unroll_intermediate`` option, ``"window"`` or ``"step"``, says how the
    last copy's relaxation inputs are bounded).
    """
    from .registry import get_verifier

    _check_initial(loop, initial_set)
    if int(horizon) < 0:
        raise ConfigError(f"horizon must be >= 0, got {horizon}")
    intermediate = options.pop("unroll_intermediate", "window")
    verifier = get_verifier(method, **options)
    stepper = make_stepper(verifier, loop, initial_set, unroll, intermediate)
    current = initial_cells(initial_set, partition)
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


def reach_cells(loop: ClosedLoop, cells: Box, horizon: int, method: Any = "crown", unroll: int = 1,
                **options: Any) -> list[Box]:
    """The boxes ``R_0 .. R_T`` of every cell of the batch ``cells`` (``[N, n]``), each a batched box ``[N, n]``.

    The cells need not cover anything (a refinement bounds only the cells it just split); options as in
    [`reach`][reachopt.reach.tube.reach].
    """
    from .registry import get_verifier

    if not isinstance(cells, Box) or cells.lower.dim() != 2 or cells.dim != loop.state_dim:
        raise InvalidSetError(f"cells must be a batched box [N, {loop.state_dim}]")
    intermediate = options.pop("unroll_intermediate", "window")
    stepper = make_stepper(get_verifier(method, **options), loop, cells, unroll, intermediate)
    boxes = [cells]
    for _ in range(int(horizon)):
        boxes.append(stepper(boxes[-1]).box)
    return boxes


def initial_cells(initial_set: Box, partition: Any) -> Box:
    """``initial_set`` (no partition), its grid of ``partition`` cells, or the given cells (checked to cover it)."""
    if partition is None:
        return initial_set
    if not isinstance(partition, Box):
        return initial_set.split(partition)
    from .cells import covers

    if partition.lower.dim() != 2 or partition.dim != initial_set.dim:
        raise InvalidSetError(f"cells must be a batched box [N, {initial_set.dim}], got {tuple(partition.lower.shape)}")
    if not covers(initial_set, partition):
        raise InvalidSetError("the cells given as partition do not cover initial_set")
    return partition.to(initial_set.dtype, initial_set.device)


def make_stepper(verifier: Any, loop: ClosedLoop, initial_set: Box, unroll: Any, intermediate: str):
    """The verifier's one-step stepper, or its unrolled stepper for ``unroll > 1`` (``intermediate``: ``"window"``
    or ``"step"``, see [reachopt.bounds.unrolled][]).

    Raises:
        ConfigError: ``unroll`` is not an integer ``>= 1``, or the verifier cannot unroll.
    """
    try:
        steps = operator.index(unroll)
    except TypeError:
        steps = 0
    if isinstance(unroll, bool) or steps < 1:
        raise ConfigError(f"unroll must be an integer >= 1, got {unroll!r}")
    unroll = steps
    if unroll == 1:
        return verifier.stepper(loop, initial_set.dtype, initial_set.device)
    unrolled = getattr(verifier, "unrolled_stepper", None)
    if unrolled is None:
        name = getattr(verifier, "name", type(verifier).__name__)
        raise ConfigError(f"method {name!r} does not support unroll; use ibp, crown or alpha-crown")
    return unrolled(loop, initial_set.dtype, initial_set.device, unroll, intermediate)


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
