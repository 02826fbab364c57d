"""The one tube loop: a chain of bounds driven for ``T`` periods, optionally watched by a monitor.

Every reachable-set computation of the toolkit runs through [drive][reachopt.engine.loop.drive]: ``reach``,
``reach_cells``, certification's tasks, training's tubes and ``verify`` / ``arch-comp run``. What differs between
them is only the *chain* it drives (how one period is bounded: [reachopt.engine.chains][]) and whether a *monitor*
watches the cells:

* without a monitor every cell is bounded to the horizon and the boxes keep their gradients (``reach``);
* with a monitor ([Monitor][reachopt.engine.loop.Monitor]) the monitor sees each period's boxes and drops the cells
  that already failed, a cell whose bounds cannot be computed (an
  [IntegrationError][reachopt.errors.IntegrationError] or [DomainError][reachopt.errors.DomainError]) is isolated
  by bisection and fails alone, and a deadline stops the loop (``verify``). Dropped cells read NaN from then on.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any, Protocol

import torch

from ..errors import DomainError, IntegrationError
from ..sets import Box

__all__ = ["ChainStep", "Monitor", "StepRun", "drive", "join_runs"]

Tensor = torch.Tensor


@dataclass
class ChainStep:
    """One period of a chain: the next sample boxes ``[B, n]`` (or ``[n]``), the substep enclosures ``[B, S, n]``
    (``None`` without them), the stepper's status and info, and the seconds it took (``None``: timed by the loop)."""

    lower: Tensor
    upper: Tensor
    sub_lower: Tensor | None = None
    sub_upper: Tensor | None = None
    status: str = "ok"
    info: dict[str, Any] | None = None
    seconds: float | None = None


class Monitor(Protocol):
    """What watches a monitored loop: it checks the boxes of the cells still in play and records failures."""

    def begin(self, lower: Tensor, upper: Tensor) -> Tensor:
        """Check ``R_0`` of every cell; the rows (cell indices) still in play."""

    def observe(self, k: int, rows: Tensor, step: ChainStep) -> Tensor:
        """Check period ``k``'s boxes of ``rows``; a boolean mask over ``rows`` of the cells still in play."""

    def fail(self, rows: list[int], k: int, reason: str) -> None:
        """Record that the sets of ``rows`` could not be computed at sample time ``k``."""

    def expire(self, rows: Tensor) -> None:
        """The deadline came before ``rows`` were bounded to the end."""


@dataclass
class StepRun:
    """The boxes of one box or batch of cells through every step.

    Attributes:
        boxes: ``R_0 .. R_T`` (batched ``[C, n]`` for cells; NaN rows for cells a monitor dropped).
        substeps: continuous-time loops with a sound method: per step ``1 .. T`` the ``(lower, upper)`` of each
            cell's substep enclosures, ``[C, S, n]`` (``[S, n]`` for one box); else ``None``.
        times, statuses: per step, wall time and solver status.
        infos: per step, the list of the stepper results' ``info`` (one per joined run).
    """

    boxes: list[Box]
    substeps: list[tuple[Tensor, Tensor]] | None
    times: list[float]
    statuses: list[str]
    infos: list[list[dict[str, Any]]]


def drive(chain, start: Box, horizon: int, monitor: Monitor | None = None, deadline: float = math.inf) -> StepRun:
    """Bound ``start`` (one box ``[n]`` or cells ``[C, n]``) for ``horizon`` periods with ``chain`` (``start``,
    ``next``, ``select``; see [reachopt.engine.chains][]); see the module docstring for ``monitor`` and ``deadline``
    (a ``time.perf_counter()`` value)."""
    run = StepRun([start], [] if chain.enclosures else None, [], [], [])
    rows = None if monitor is None else monitor.begin(start.lower, start.upper)
    chain.start(start.lower if rows is None else start.lower[rows], start.upper if rows is None else start.upper[rows])
    for k in range(int(horizon)):
        tick = time.perf_counter()
        if rows is None:
            step = chain.next()
        else:
            if rows.numel() == 0:
                break
            if tick > deadline:
                monitor.expire(rows)
                break
            chain, rows, step = _next_isolating(chain, rows, k, monitor)
            if step is None:
                break
        run.times.append(time.perf_counter() - tick if step.seconds is None else step.seconds)
        run.statuses.append(step.status)
        run.infos.append([step.info if isinstance(step.info, dict) else {}])
        _record(run, step, rows, start)
        if rows is not None:
            keep = monitor.observe(k, rows, step)
            if not bool(keep.all()):
                index = keep.nonzero().flatten()
                chain, rows = (chain.select(index) if index.numel() else chain), rows[index]
    if monitor is not None:
        _pad(run, start, int(horizon))
    return run


def _record(run: StepRun, step: ChainStep, rows: Tensor | None, start: Box) -> None:
    """Append a period's boxes (scattered into NaN rows for the cells a monitor dropped)."""
    lo, up, s_lo, s_up = step.lower, step.upper, step.sub_lower, step.sub_upper
    if rows is not None and rows.numel() != start.lower.shape[0]:
        lo, up = _scatter(lo, rows, start.lower.shape[0]), _scatter(up, rows, start.lower.shape[0])
        if s_lo is not None:
            s_lo, s_up = _scatter(s_lo, rows, start.lower.shape[0]), _scatter(s_up, rows, start.lower.shape[0])
    run.boxes.append(Box(lo, up, validate=False))
    if run.substeps is not None:
        run.substeps.append((s_lo, s_up))


def _scatter(values: Tensor, rows: Tensor, total: int) -> Tensor:
    out = values.new_full((total, *values.shape[1:]), math.nan)
    out[rows] = values
    return out


def _pad(run: StepRun, start: Box, horizon: int) -> None:
    """Fill the periods a monitored loop did not reach with NaN boxes."""
    nan = torch.full_like(start.lower, math.nan)
    run.boxes += [Box(nan, nan, validate=False)] * (horizon + 1 - len(run.boxes))
    if run.substeps is not None:
        shape = run.substeps[0][0].shape if run.substeps else (nan.shape[0], 1, nan.shape[-1])
        sub = nan.new_full(shape, math.nan)
        run.substeps += [(sub, sub)] * (horizon - len(run.substeps))


def _isolate(chain, rows: Tensor) -> dict[int, str]:
    """The rows (indices into ``rows``) whose next step raises, by bisection; with the error's message."""
    try:
        chain.select(rows).next()
        return {}
    except (IntegrationError, DomainError) as exc:
        if rows.numel() == 1:
            return {0: f"{type(exc).__name__}: {exc}"}
    half = rows.numel() // 2
    out = _isolate(chain, rows[:half])
    out.update({half + i: m for i, m in _isolate(chain, rows[half:]).items()})
    return out


def _next_isolating(chain, rows: Tensor, k: int, monitor: Monitor):
    """``(chain, rows, step)``: the next step of the chain's rows, after dropping those whose bounds cannot be
    computed (recorded as failures at ``k + 1``); ``step`` is ``None`` when no row is left."""
    while rows.numel():
        try:
            return chain, rows, chain.next()
        except (IntegrationError, DomainError) as exc:
            errors = _isolate(chain, torch.arange(rows.numel()))
            if not errors:  # every row passes alone, not together: fail them all rather than guess
                errors = {i: f"{type(exc).__name__}: {exc}" for i in range(rows.numel())}
            for i, message in errors.items():
                monitor.fail([int(rows[i])], k + 1, message)
            keep = torch.tensor([i for i in range(rows.numel()) if i not in errors], dtype=torch.long)
            if keep.numel() == 0:
                return chain, rows[:0], None
            chain, rows = chain.select(keep), rows[keep]
    return chain, rows, None


def join_runs(runs: list[StepRun]) -> StepRun:
    """The runs of several batches of cells as one run over all their cells (in the order given)."""
    if len(runs) == 1:
        return runs[0]
    steps = range(len(runs[0].boxes))
    boxes = [Box(torch.cat([r.boxes[t].lower for r in runs]), torch.cat([r.boxes[t].upper for r in runs]),
                 validate=False) for t in steps]
    substeps = None
    if runs[0].substeps is not None:
        substeps = [(torch.cat([r.substeps[t][0] for r in runs]), torch.cat([r.substeps[t][1] for r in runs]))
                    for t in range(len(runs[0].substeps))]
    times = [sum(r.times[t] for r in runs) for t in range(len(runs[0].times))]
    statuses = [_combine([r.statuses[t] for r in runs]) for t in range(len(runs[0].statuses))]
    infos = [[i for r in runs for i in r.infos[t]] for t in range(len(runs[0].infos))]
    return StepRun(boxes, substeps, times, statuses, infos)


def _combine(statuses: list[str]) -> str:
    unique = list(dict.fromkeys(statuses))
    return unique[0] if len(unique) == 1 else "; ".join(unique)
