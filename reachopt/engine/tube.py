"""Reachable sets: ``reach`` and ``reach_cells``, the public entry points of the one tube loop."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from ..errors import ConfigError, InvalidSetError
from ..graph.closed_loop import ClosedLoop
from ..reach.cells import covers
from ..reach.tube import ReachTube, check_initial
from ..sets import Box
from .chains import make_chain
from .loop import StepRun, drive
from .registry import get_verifier
from .taylor_chain import TaylorChain

__all__ = ["initial_cells", "reach", "reach_cells", "tube_from_run"]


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
    verifier's constructor (e.g. ``steps=`` for alpha-CROWN, ``fast=False`` for CROWN's reference path). Boxes
    follow the dtype and device of ``initial_set`` and are differentiable in the policy parameters for
    differentiable methods. ``method="crown"`` runs the fast path
    ([reachopt.bounds.fast][]: the reference's bounds and gradients, in round-to-nearest); certification and
    ``verify`` run the reference, rounded outward ([rigorous][reachopt.reach.interface.AbstractVerifier.rigorous]).

    With ``partition`` (cells per dimension), ``X_0`` is split into a grid and all cells are
    propagated together in the batch dimension; the tube holds the hull per step and ``tube.cells``
    the per-cell boxes. ``partition`` may also be the cells themselves, a batched box ``[N, n]`` whose union
    covers ``initial_set`` (checked exactly; e.g. the cells of a refinement).

    With ``unroll=k`` (``k >= 1``; ``1`` is the iterated one-step bound) each ``R_t`` is bounded over the
    ``k``-step unrolled loop from ``R_{t-k}`` ([reachopt.bounds.unrolled][]), for discrete-time and
    continuous-time plants; ``ibp``, ``crown`` and ``alpha-crown`` support it (an ``unroll_intermediate`` option,
    ``"window"`` or ``"step"``, says how the last copy's relaxation inputs are bounded).

    For a continuous-time plant a sound method also bounds the state between samples: ``tube.enclosures[k]``
    ([reachopt.engine.sampled_chain][] for ``unroll > 1``).

    With ``sets="taylor"`` (``order=k``, default 2; ``symbols=q``, default ``2 n``) the tube's sets are
    [TaylorSet][reachopt.engine.taylor_chain.TaylorSet]s: Taylor models in the normalised coordinates of ``X_0``
    (or of each cell), each also a [Box][reachopt.sets.Box] (its rigorous bounding box), computed in float64 and
    rounded outward ([reachopt.taylor][]); ``method`` must be ``"crown"``.
    """
    check_initial(loop, initial_set)
    if int(horizon) < 0:
        raise ConfigError(f"horizon must be >= 0, got {horizon}")
    intermediate = options.pop("unroll_intermediate", "window")
    kind = {k: options.pop(k) for k in ("sets", "order", "symbols") if k in options}
    verifier = get_verifier(method, **options)
    start = initial_cells(initial_set, partition)
    chain = make_chain(verifier, loop, start, unroll, intermediate, int(horizon), **kind)
    run = drive(chain, start, int(horizon))
    tube = tube_from_run(initial_set, run, partition is not None, getattr(verifier, "name", type(verifier).__name__),
                         loop)
    if isinstance(chain, TaylorChain):
        tube[:] = chain.sets()
        tube.method = f"{tube.method}, taylor order {chain.order}"
    return tube


def reach_cells(loop: ClosedLoop, cells: Box, horizon: int, method: Any = "crown", unroll: int = 1,
                **options: Any) -> list[Box]:
    """The boxes ``R_0 .. R_T`` of every cell of the batch ``cells`` (``[N, n]``), each a batched box ``[N, n]``.

    The cells need not cover anything (a refinement bounds only the cells it just split); options as in
    [`reach`][reachopt.engine.tube.reach].
    """
    if not isinstance(cells, Box) or cells.lower.dim() != 2 or cells.dim != loop.state_dim:
        raise InvalidSetError(f"cells must be a batched box [N, {loop.state_dim}]")
    intermediate = options.pop("unroll_intermediate", "window")
    chain = make_chain(get_verifier(method, **options), loop, cells, unroll, intermediate, int(horizon))
    return drive(chain, cells, horizon).boxes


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
    if partition.lower.dim() != 2 or partition.dim != initial_set.dim:
        raise InvalidSetError(f"cells must be a batched box [N, {initial_set.dim}], got {tuple(partition.lower.shape)}")
    if not covers(initial_set, partition):
        raise InvalidSetError("the cells given as partition do not cover initial_set")
    return partition.to(initial_set.dtype, initial_set.device)
