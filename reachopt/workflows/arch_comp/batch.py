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
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from ...engine.loop import ChainStep, drive
from ...sets import Box
from ...specs.temporal import TemporalProperty
from .instance import CellTube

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
        the pieces ``[C, P, n]`` of each cell's set: a clause holds on a set when it holds on every piece; the
        ``--json`` file's ``cell_sets`` writes the pieces, so that the file proves the verdict)."""
        table = self.sample if where == "sample" else self.enclosure
        out = []
        for i in table.get(k, []):
            clause = self.prop.clauses[i]
            m = np.asarray(clause.box_margin(lower, upper), dtype=np.float64)
            m = np.atleast_1d(m.min(axis=tuple(range(1, m.ndim))) if m.ndim > 1 else m)
            out.append((i, m, clause.holds(m)))
        return out

    def proof_pieces(self, where: str, cells: Sequence[Sequence[tuple[Tensor, Tensor]]]
                     ) -> list[list[list[list[list[float]]]] | None]:
        """Per cell (its sets per time, each ``lower, upper [P, n]``): ``None`` when the box around each set proves
        the clauses concerning ``(where, k)``, else per time a few boxes ``[lo, hi]`` covering the set's pieces on
        which they hold (consecutive pieces merged while the box around them passes; the time's box where it
        passes whole). What ``cell_sets`` writes: the fewest boxes that still prove the verdict."""
        table = self.sample if where == "sample" else self.enclosure
        out: list[list | None] = [None] * len(cells)
        steps = len(cells[0]) if cells else 0
        hulls = [[(lo.amin(0), hi.amax(0)) for lo, hi in sets] for sets in cells]
        for k in range(steps):
            if not table.get(k):
                continue
            lower = torch.stack([h[k][0] for h in hulls])
            upper = torch.stack([h[k][1] for h in hulls])
            ok = np.ones(len(cells), dtype=bool)
            for _, _, holds in self.margins(where, k, lower, upper):
                ok &= holds
            for c in np.flatnonzero(~ok).tolist():
                if cells[c][k][0].shape[0] < 2:
                    continue
                if out[c] is None:
                    out[c] = [None] * steps
                out[c][k] = self._merged(where, k, *cells[c][k])
        return [None if o is None else [[[a.tolist(), b.tolist()]] if p is None else p
                                        for p, (a, b) in zip(o, h, strict=True)]
                for o, h in zip(out, hulls, strict=True)]

    def _merged(self, where: str, k: int, lo: Tensor, hi: Tensor) -> list[list[list[float]]]:
        """Consecutive pieces of one set merged while the clauses of ``(where, k)`` hold on the box around them."""
        merged, cur = [], (lo[0], hi[0])
        for i in range(1, lo.shape[0]):
            cand = (torch.minimum(cur[0], lo[i]), torch.maximum(cur[1], hi[i]))
            if all(bool(h.all()) for _, _, h in self.margins(where, k, cand[0][None], cand[1][None])):
                cur = cand
            else:
                merged.append(cur)
                cur = (lo[i], hi[i])
        merged.append(cur)
        return [[a.tolist(), b.tolist()] for a, b in merged]

    def piece_failures(self, tubes: Sequence[CellTube]) -> list[dict[str, Any] | None]:
        """Per cell's sets (each complete, ``K + 1`` sample-time sets and, where clauses need them, ``K``
        enclosures): ``None`` when every clause holds on every piece of each set, else the first failure found,
        ``{"clause", "where", "k", "margin"}`` (with ``"reason"`` when needed enclosures are missing)."""
        out: list[dict[str, Any] | None] = [None] * len(tubes)
        missing = [c for c, t in enumerate(tubes) if t.enclosures is None]
        if self.enclosure and missing:
            k = min(self.enclosure)
            for c in missing:
                out[c] = {"clause": self.enclosure[k][0], "where": "enclosure", "k": k, "margin": -math.inf,
                          "reason": "no between-sample enclosures"}
        for where, table in (("sample", self.sample), ("enclosure", self.enclosure)):
            rows = [c for c, t in enumerate(tubes) if where == "sample" or t.enclosures is not None]
            for k in sorted(table) if rows else []:
                sets = [(tubes[c].boxes if where == "sample" else tubes[c].enclosures)[k] for c in rows]
                lower, upper = _stacked(sets)
                for clause, m, holds in self.margins(where, k, lower, upper):
                    for j in np.flatnonzero(~holds).tolist():
                        if out[rows[j]] is None:
                            out[rows[j]] = {"clause": clause, "where": where, "k": k, "margin": float(m[j])}
        return out


def _stacked(sets: Sequence[tuple[Tensor, Tensor]]) -> tuple[Tensor, Tensor]:
    """Each set's pieces (``lower, upper [P_c, n]``) stacked as ``[C, P, n]``, shorter sets padded by repeating their
    first piece (which changes no clause's verdict)."""
    most = max(s[0].shape[0] for s in sets)

    def pad(t: Tensor) -> Tensor:
        return torch.cat([t, t[:1].expand(most - t.shape[0], -1)]) if t.shape[0] < most else t

    return torch.stack([pad(s[0]) for s in sets]), torch.stack([pad(s[1]) for s in sets])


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


class _Batch:
    """The monitor of [bound_batch][reachopt.workflows.arch_comp.batch.bound_batch]: which cells failed where (a
    [Monitor][reachopt.engine.loop.Monitor] of the tube loop)."""

    def __init__(self, cells: Box, checks: StepChecks) -> None:
        self.checks = checks
        c = cells.lower.shape[0]
        self.alive = torch.ones(c, dtype=torch.bool)
        self.failures: list[dict[str, Any] | None] = [None] * c
        self.bounded = [True] * c
        self.margin = np.full(c, np.inf)

    def record(self, rows: list[int], record: dict[str, Any]) -> None:
        for r in rows:
            if self.failures[r] is None:
                self.failures[r] = dict(record)
            self.alive[r] = False
            self.margin[r] = min(self.margin[r], record["margin"])

    def fail(self, rows: list[int], k: int, reason: str) -> None:
        self.record(rows, {"clause": None, "where": "bound", "k": k, "margin": -math.inf, "reason": reason})

    def expire(self, rows: Tensor) -> None:
        for r in rows.tolist():
            self.bounded[r] = False

    def check(self, where: str, k: int, lower: Tensor, upper: Tensor, rows: Tensor) -> None:
        """Check the clauses of ``(where, k)`` on the boxes of ``rows``; drop the rows that fail one."""
        for clause, m, holds in self.checks.margins(where, k, lower, upper):
            idx = rows.numpy()
            finite = np.where(np.isnan(m), -np.inf, m)
            self.margin[idx] = np.minimum(self.margin[idx], finite)
            for j in np.flatnonzero(~holds).tolist():
                self.record([int(idx[j])], {"clause": clause, "where": where, "k": k, "margin": float(finite[j])})

    def begin(self, lower: Tensor, upper: Tensor) -> Tensor:
        rows = torch.arange(lower.shape[0])
        self.check("sample", 0, lower, upper, rows)
        return rows[self.alive]

    def observe(self, k: int, rows: Tensor, step: ChainStep) -> Tensor:
        finite = torch.isfinite(step.lower).all(1) & torch.isfinite(step.upper).all(1)
        if step.sub_lower is not None:
            finite &= torch.isfinite(step.sub_lower).all(2).all(1) & torch.isfinite(step.sub_upper).all(2).all(1)
        self.fail(rows[~finite].tolist(), k + 1, "the bounds are not finite")
        if step.sub_lower is not None:
            self.check("enclosure", k, step.sub_lower[finite], step.sub_upper[finite], rows[finite])
        alive = self.alive[rows]
        self.check("sample", k + 1, step.lower[alive], step.upper[alive], rows[alive])
        return self.alive[rows]


def bound_batch(chain, cells: Box, steps: int, enclosures: bool, checks: StepChecks, deadline: float) -> BatchRun:
    """Bound the batch ``cells`` (``[C, n]``) for ``steps`` periods with ``chain`` (a chain of
    [reachopt.engine.chains][]) in the tube loop, watched by the property's checks; see the module docstring.

    ``enclosures``: the chain gives substep enclosures. Stops at ``deadline`` (a ``time.perf_counter()`` value);
    cells still in play then are marked not bounded.
    """
    start = time.perf_counter()
    batch = _Batch(cells, checks)
    cells = Box(cells.lower.detach(), cells.upper.detach(), validate=False)
    with torch.no_grad():
        run = drive(chain, cells, steps, monitor=batch, deadline=deadline)
    boxes = [(b.lower, b.upper) for b in run.boxes]
    encs = run.substeps if enclosures else None
    return BatchRun(boxes, encs, batch.failures, batch.bounded, batch.margin, time.perf_counter() - start)
