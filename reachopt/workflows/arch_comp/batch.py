"""Bound many cells of ``X_0`` at once: one stepper, the cells in its batch dimension, failing cells dropped early.

The cells of a partition never interact, so one bound computation over a batch ``[C, n]`` gives every cell's boxes
for about the cost of one (most of a bound pass is per-operation overhead, not arithmetic). After each period the
property is checked on every cell's new sample box and between-sample enclosure
([StepChecks][reachopt.workflows.arch_comp.batch.StepChecks]); a cell that fails a clause there is dropped from the
batch (it will be split), so later periods bound only the cells still in play. A cell whose bounds cannot be
computed (an [IntegrationError][reachopt.errors.IntegrationError] or [DomainError][reachopt.errors.DomainError]:
no a-priori enclosure, a divisor whose interval contains 0) fails alone: the batch is bisected until the failing
cells are isolated, and the others go on.

Failing a clause on a sound box, or failing to bound, is never taken as evidence against the property: it only
means the cell is split (or, at the time limit, that the verdict stays unknown).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from ...errors import DomainError, IntegrationError
from ...sets import Box
from ...specs.temporal import TemporalProperty

__all__ = ["BatchRun", "StepChecks", "bound_batch"]

Tensor = torch.Tensor


class StepChecks:
    """Which clauses of a property concern each sample time and each period, checked on batches of boxes.

    Args:
        prop: the property.
        period, steps: the problem's sample period and number of periods.
        between_samples: whether continuous clauses are also checked on the between-sample enclosures.
    """

    def __init__(self, prop: TemporalProperty, period: float, steps: int, between_samples: bool) -> None:
        self.prop = prop
        self.sample: dict[int, list[int]] = {}
        self.enclosure: dict[int, list[int]] = {}
        for i, clause in enumerate(prop.clauses):
            for k in clause.sample_steps(period, steps):
                self.sample.setdefault(k, []).append(i)
            for k in clause.periods(period, steps) if between_samples else []:
                self.enclosure.setdefault(k, []).append(i)

    def margins(self, where: str, k: int, lower: Tensor, upper: Tensor) -> list[tuple[int, np.ndarray, np.ndarray]]:
        """Per clause concerning ``(where, k)``: ``(clause, margins [C], holds [C])`` of the boxes ``[C, n]`` (or of
        the pieces ``[C, P, n]`` of each cell's set: a clause holds on a set when it holds on every piece)."""
        table = self.sample if where == "sample" else self.enclosure
        out = []
        for i in table.get(k, []):
            clause = self.prop.clauses[i]
            m = np.asarray(clause.box_margin(lower, upper), dtype=np.float64)
            m = np.atleast_1d(m.min(axis=tuple(range(1, m.ndim))) if m.ndim > 1 else m)
            out.append((i, m, clause.holds(m)))
        return out


@dataclass
class BatchRun:
    """The sets of a batch of cells, and which cells failed where.

    Attributes:
        boxes: per sample time ``k = 0..K``, ``(lower, upper)`` ``[C, n]`` (NaN for a cell not bounded that far).
        enclosures: per period ``k = 0..K-1``, ``(lower, upper)`` ``[C, S, n]``: the ``S`` substep boxes that cover
            ``[k h, (k + 1) h]``; ``None`` when there are none.
        failures: per cell, ``None`` (every clause held on every set), or where it failed: ``{"clause", "where",
            "k", "margin"}``, with ``"reason"`` when the sets could not be computed (``where`` is then ``"bound"``).
        bounded: per cell, whether its sets were computed to the end or to its failure (``False``: the deadline
            came first).
        margin: per cell, the smallest clause margin met (``-inf`` for a cell that could not be bounded).
        seconds: wall time.
    """

    boxes: list[tuple[Tensor, Tensor]]
    enclosures: list[tuple[Tensor, Tensor]] | None
    failures: list[dict[str, Any] | None]
    bounded: list[bool]
    margin: np.ndarray
    seconds: float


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


def _next(chain, run: _Batch, rows: Tensor, k: int):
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
                run.fail([int(rows[i])], {"clause": None, "where": "bound", "k": k + 1, "margin": -math.inf,
                                          "reason": message})
            keep = torch.tensor([i for i in range(rows.numel()) if i not in errors], dtype=torch.long)
            if keep.numel() == 0:
                return chain, rows[:0], None
            chain, rows = chain.select(keep), rows[keep]
    return chain, rows, None


class _Batch:
    """The running state of [bound_batch][reachopt.workflows.arch_comp.batch.bound_batch]."""

    def __init__(self, cells: Box, checks: StepChecks) -> None:
        self.checks = checks
        self.lo, self.hi = cells.lower.detach(), cells.upper.detach()
        c = self.lo.shape[0]
        self.alive = torch.ones(c, dtype=torch.bool)
        self.failures: list[dict[str, Any] | None] = [None] * c
        self.bounded = [True] * c
        self.margin = np.full(c, np.inf)

    def fail(self, rows: list[int], record: dict[str, Any]) -> None:
        for r in rows:
            if self.failures[r] is None:
                self.failures[r] = dict(record)
            self.alive[r] = False
            self.margin[r] = min(self.margin[r], record["margin"])

    def check(self, where: str, k: int, lower: Tensor, upper: Tensor, rows: Tensor) -> None:
        """Check the clauses of ``(where, k)`` on the boxes of ``rows``; drop the rows that fail one."""
        for clause, m, holds in self.checks.margins(where, k, lower, upper):
            idx = rows.numpy()
            finite = np.where(np.isnan(m), -np.inf, m)
            self.margin[idx] = np.minimum(self.margin[idx], finite)
            for j in np.flatnonzero(~holds).tolist():
                self.fail([int(idx[j])], {"clause": clause, "where": where, "k": k, "margin": float(finite[j])})


def bound_batch(chain, cells: Box, steps: int, enclosures: bool, checks: StepChecks, deadline: float) -> BatchRun:
    """Bound the batch ``cells`` (``[C, n]``) for ``steps`` periods with ``chain`` (a chain of
    [reachopt.reach.sampled_chain][]: ``start``, ``next``, ``select``); see the module docstring.

    ``enclosures``: the chain gives substep enclosures. Stops at ``deadline`` (a ``time.perf_counter()`` value);
    cells still in play then are marked not bounded.
    """
    start = time.perf_counter()
    run = _Batch(cells, checks)
    c, n = run.lo.shape
    nan = run.lo.new_full((c, n), math.nan)
    nan_sub: Tensor | None = None
    boxes = [(run.lo, run.hi)]
    encs: list[tuple[Tensor, Tensor]] | None = [] if enclosures else None
    rows = torch.arange(c)
    run.check("sample", 0, run.lo, run.hi, rows)
    chain, rows = _keep(chain, run, rows, fresh=(run.lo, run.hi))
    for k in range(int(steps)):
        if rows.numel() == 0:
            break
        if time.perf_counter() > deadline:
            for r in rows.tolist():
                run.bounded[r] = False
            break
        chain, rows, out = _next(chain, run, rows, k)
        if out is None:
            break
        x_lo, x_hi, sub_lo, sub_hi = out
        finite = torch.isfinite(x_lo).all(1) & torch.isfinite(x_hi).all(1)
        new_lo, new_hi = nan.clone(), nan.clone()
        new_lo[rows], new_hi[rows] = x_lo, x_hi
        if encs is not None:
            finite &= torch.isfinite(sub_lo).all(2).all(1) & torch.isfinite(sub_hi).all(2).all(1)
            if nan_sub is None:
                nan_sub = run.lo.new_full((c, sub_lo.shape[1], n), math.nan)
            e_lo, e_hi = nan_sub.clone(), nan_sub.clone()
            e_lo[rows], e_hi[rows] = sub_lo, sub_hi
            encs.append((e_lo, e_hi))
        run.fail(rows[~finite].tolist(), {"clause": None, "where": "bound", "k": k + 1, "margin": -math.inf,
                                          "reason": "the bounds are not finite"})
        if encs is not None:
            run.check("enclosure", k, e_lo[rows[finite]], e_hi[rows[finite]], rows[finite])
        alive = rows[run.alive[rows]]
        run.check("sample", k + 1, new_lo[alive], new_hi[alive], alive)
        boxes.append((new_lo, new_hi))
        chain, rows = _keep(chain, run, rows)
    boxes += [(nan, nan)] * (steps + 1 - len(boxes))
    if encs is not None:
        filler = nan[:, None, :] if nan_sub is None else nan_sub
        encs += [(filler, filler)] * (steps - len(encs))
    return BatchRun(boxes, encs, run.failures, run.bounded, run.margin, time.perf_counter() - start)


def _keep(chain, run: _Batch, rows: Tensor, fresh: tuple[Tensor, Tensor] | None = None):
    """The chain and rows without the cells that failed (``fresh``: start the chain from these boxes' live rows)."""
    alive = run.alive[rows]
    if fresh is not None:
        rows = rows[alive]
        chain.start(fresh[0][rows], fresh[1][rows])
        return chain, rows
    if bool(alive.all()):
        return chain, rows
    keep = alive.nonzero().flatten()
    return (chain.select(keep) if keep.numel() else chain), rows[keep]
