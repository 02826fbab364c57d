"""Reachable sets by iterated one-step bounds, and sampled true trajectories."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch

from ..errors import ConfigError, InvalidSetError
from ..graph.closed_loop import ClosedLoop
from ..sets import Box
from .steps import StepRun, make_stepper, run_steps

__all__ = ["ReachTube", "initial_cells", "reach", "reach_cells", "simulate", "tube_from_run"]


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

    For a continuous-time plant a sound method bounds the loop's
    [`enclosure_graph`][reachopt.graph.closed_loop.ClosedLoop.enclosure_graph]: one pass gives ``tube[k + 1]`` and
    the between-sample boxes ``tube.enclosures[k]``.
    """
    from .registry import get_verifier

    _check_initial(loop, initial_set)
    if int(horizon) < 0:
        raise ConfigError(f"horizon must be >= 0, got {horizon}")
    intermediate = options.pop("unroll_intermediate", "window")
    verifier = get_verifier(method, **options)
    whole = getattr(verifier, "reach_tube", None)  # the fast CROWN path bounds the whole tube at once
    if whole is not None and type(unroll) is int and unroll == 1 and not getattr(loop, "sampled_data", False):
        run = whole(loop, initial_cells(initial_set, partition), int(horizon))
        if run is not None:
            return tube_from_run(initial_set, run, partition is not None, verifier.name, loop)
    stepper, splits = make_stepper(verifier, loop, initial_set, unroll, intermediate)
    run = run_steps(stepper, initial_cells(initial_set, partition), horizon, splits, loop.state_dim)
    return tube_from_run(initial_set, run, partition is not None, getattr(verifier, "name", type(verifier).__name__),
                         loop)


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
    stepper, splits = make_stepper(get_verifier(method, **options), loop, cells, unroll, intermediate)
    return run_steps(stepper, cells, horizon, splits, loop.state_dim).boxes


def tube_from_run(initial_set: Box, run: StepRun, partitioned: bool, method: str, loop) -> ReachTube:
    """The [ReachTube][reachopt.reach.tube.ReachTube] of a run from ``initial_set`` (hulls over cells, enclosures)."""
    batched = run.boxes[0].lower.dim() == 2
    hulls = [initial_set] + [b.hull() if batched else b for b in run.boxes[1:]]
    if not partitioned and batched:  # one box run as a batch of one
        hulls = [initial_set] + [Box(b.lower[0], b.upper[0], validate=False) for b in run.boxes[1:]]
    sampled = bool(getattr(loop, "sampled_data", False))
    substeps = enclosure_cells = None
    if run.substeps is not None:
        if batched:
            substeps = [Box(lo.amin(0), up.amax(0), validate=False) for lo, up in run.substeps]
            enclosure_cells = [Box(lo.amin(1), up.amax(1), validate=False) for lo, up in run.substeps]
        else:
            substeps = [Box(lo, up, validate=False) for lo, up in run.substeps]
    if not sampled:
        enclosures = None
    elif substeps is not None:
        enclosures = [Box(s.lower.amin(0), s.upper.amax(0), validate=False) for s in substeps]
    else:
        enclosures = [hulls[k].hull(hulls[k + 1]) for k in range(len(hulls) - 1)]
    tube = ReachTube(hulls, run.boxes if partitioned else None, method, run.times, run.statuses, enclosures,
                     substeps, loop.system.period if sampled else None)
    tube.enclosure_cells = enclosure_cells if partitioned else None
    return tube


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
