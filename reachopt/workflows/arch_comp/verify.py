"""Sound verification with automatic splitting of ``X_0``.

Start from the ``[verify] split`` grid of ``X_0`` (default: ``X_0`` itself); bound each cell
([reach_cell][reachopt.workflows.arch_comp.instance.AbstractInstance.reach_cell]) and check the property on its
sample-time boxes and between-sample enclosures, on every piece of each (the sets that the ``--json`` file's
``cell_sets`` writes, so that the file proves a verified verdict alone); a cell that fails is
bisected and its halves are queued (breadth first), until every cell passes (verified), the time limit is reached,
or the cells would exceed ``max_cells`` (unknown). The coordinate to bisect is the one whose spread moves the failing
clause's margin most in a simulation from the cell's centre and the midpoints of its faces; when simulation shows
no difference, the widest coordinate relative to ``X_0``.
"""

from __future__ import annotations

import itertools
import time
from dataclasses import dataclass, field
from typing import Any

import torch

from ...sets import Box
from ...specs.temporal import PropertyCheck
from .batch import StepChecks
from .instance import AbstractInstance, CellTube, ReachUnavailableError

__all__ = ["VerificationResult", "split_dimensions", "verify"]

MAX_CELLS = 4096
PROBE_SUBSTEPS = 4
"""Integrator steps per period of the simulations that choose a split coordinate (a heuristic: coarse is enough)."""


@dataclass
class VerificationResult:
    """Outcome of the splitting loop.

    Attributes:
        verified: every cell's sets satisfy the property.
        reason: why not, when not.
        cells: the final partition: ``(cell, tube, check)``; ``tube``/``check`` are ``None`` for cells never bounded.
        bounded: reach computations run.
        seconds: time spent.
    """

    verified: bool
    reason: str = ""
    cells: list[tuple[Box, CellTube | None, PropertyCheck | None]] = field(default_factory=list)
    bounded: int = 0
    seconds: float = 0.0

    @property
    def complete(self) -> bool:
        """Whether every cell of the final partition was bounded (so the hull of their sets is sound)."""
        return bool(self.cells) and all(t is not None for _, t, _ in self.cells)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready summary."""
        return {"verified": self.verified, "reason": self.reason, "cells": len(self.cells),
                "reach_computations": self.bounded, "seconds": self.seconds}


def initial_cells(box: Box, split: Any) -> list[Box]:
    """The grid of ``box`` with ``split[i]`` cells along coordinate ``i`` (an int: along every free coordinate)."""
    if split is None:
        return [box]
    n = box.dim
    counts = [int(split)] * n if isinstance(split, int) else [int(c) for c in split]
    if len(counts) != n or any(c < 1 for c in counts):
        from ...errors import ConfigError

        raise ConfigError(f"[verify] split needs {n} positive cell counts, got {split!r}")
    lo, hi = box.lower.to(torch.float64), box.upper.to(torch.float64)
    cells = []
    for idx in itertools.product(*[range(c) for c in counts]):
        i = torch.tensor(idx, dtype=torch.float64)
        c = torch.tensor(counts, dtype=torch.float64)
        cl = lo + (hi - lo) * i / c
        cu = torch.where(i + 1 == c, hi, lo + (hi - lo) * (i + 1) / c)
        cells.append(Box(cl, cu))
    return cells


def _bisect(cell: Box, dim: int) -> list[Box]:
    lo, hi = cell.lower.clone(), cell.upper.clone()
    mid = (lo[dim] + hi[dim]) / 2
    a_hi, b_lo = hi.clone(), lo.clone()
    a_hi[dim], b_lo[dim] = mid, mid
    return [Box(lo, a_hi), Box(b_lo, hi)]


def split_dimensions(instance: AbstractInstance, cells: list[Box], checks: list[PropertyCheck]) -> list[int | None]:
    """The coordinate to bisect for each failing cell (module docstring), ``None`` for a point cell.

    One simulation covers every cell's probes: its centre and the midpoints of its faces."""
    width0 = (instance.initial.upper - instance.initial.lower).to(torch.float64)
    lo = torch.stack([c.lower for c in cells]).to(torch.float64)
    hi = torch.stack([c.upper for c in cells]).to(torch.float64)
    n = lo.shape[1]
    rel = torch.where(width0 > 0, (hi - lo) / torch.where(width0 > 0, width0, 1.0), 0.0)
    free = (hi > lo) & (rel > 1e-9)
    centre = (lo + hi) / 2
    probes = centre[:, None, :].repeat(1, 1 + 2 * n, 1)
    dims = torch.arange(n)
    probes[:, 1 + 2 * dims, dims] = lo
    probes[:, 2 + 2 * dims, dims] = hi
    with torch.no_grad():
        sim = instance.simulate(probes.reshape(-1, n), substeps=PROBE_SUBSTEPS)
        per_clause = instance.prop.clause_margins(sim.samples, instance.period, sim.dense_times, sim.dense)
    out: list[int | None] = []
    for c, check in enumerate(checks):
        if not bool(free[c].any()):
            out.append(None)
            continue
        clause = _failing_clause(check, per_clause)
        margins = per_clause[clause][1]
        spread = None
        if margins.shape[0]:
            m = margins.min(0).values.reshape(len(cells), 1 + 2 * n)[c]
            if bool(torch.isfinite(m).all()):
                spread = torch.where(free[c], (m[1::2] - m[2::2]).abs(), -1.0)
        if spread is not None and float(spread.max()) > 0:
            out.append(int(torch.argmax(spread)))
        else:
            out.append(int(torch.argmax(torch.where(free[c], rel[c], -1.0))))
    return out


def _failing_clause(check: PropertyCheck, per_clause: list) -> int:
    """The clause a failed check names; for a cell that could not be bounded, the first clause with margins."""
    clause = check.failures[0].get("clause") if check.failures else None
    if clause is not None:
        return int(clause)
    return next((i for i, (_, m) in enumerate(per_clause) if m.shape[0]), 0)


def verify(instance: AbstractInstance, deadline: float) -> VerificationResult:
    """The splitting loop of the module docstring, until ``deadline`` (a ``time.perf_counter()`` value).

    Raises nothing for an unavailable bound method: the result then says why (``verified`` false).
    """
    cfg = instance.settings.get("verify", {})
    start = time.perf_counter()
    max_cells = int(cfg.get("max_cells", MAX_CELLS))
    queue = initial_cells(instance.initial, cfg.get("split"))
    checks = StepChecks(instance.prop, instance.period, instance.steps, instance.continuous)
    done: list[tuple[Box, CellTube | None, PropertyCheck | None]] = []
    result = VerificationResult(False)
    while queue:
        try:
            bounded = instance.bound_cells(queue, deadline)
        except ReachUnavailableError as exc:
            result.reason = str(exc)
            result.cells = [(c, None, None) for c in queue] + done
            result.seconds = time.perf_counter() - start
            return result
        result.bounded += sum(t is not None or chk is not None for t, chk in bounded)
        bounded = _on_written_sets(checks, bounded)
        failed = [(cell, chk) for cell, (tube, chk) in zip(queue, bounded, strict=True)
                  if chk is not None and not chk.satisfied]
        unbounded = [cell for cell, (_, chk) in zip(queue, bounded, strict=True) if chk is None]
        done += [(cell, tube, chk) for cell, (tube, chk) in zip(queue, bounded, strict=True)
                 if chk is not None and chk.satisfied]
        queue = []
        if unbounded:
            result.reason = f"time limit reached with {len(unbounded) + len(failed)} cell(s) of X_0 left to bound"
            queue = unbounded + [c for c, _ in failed]
            break
        if not failed:
            break
        if time.perf_counter() > deadline:
            result.reason = f"time limit reached with {len(failed)} cell(s) of X_0 left to bound"
            queue = [c for c, _ in failed]
            break
        dims = split_dimensions(instance, [c for c, _ in failed], [chk for _, chk in failed])
        stuck = next(((c, chk, d) for (c, chk), d in zip(failed, dims, strict=True) if d is None), None)
        if stuck is not None or len(done) + 2 * len(failed) > max_cells:
            chk = stuck[1] if stuck is not None else failed[0][1]
            why = "a point cell fails" if stuck is not None else f"more than {max_cells} cells of X_0 would be needed"
            result.reason = f"not verified: {why} ({_where(chk)})"
            done += [(c, None, chk) for c, chk in failed]
            break
        queue = [half for (cell, _), d in zip(failed, dims, strict=True) for half in _bisect(cell, d)]
    result.cells = done + [(c, None, None) for c in queue]
    result.verified = not queue and all(chk is not None and chk.satisfied for _, _, chk in done)
    if result.verified:
        result.reason = ""
    result.seconds = time.perf_counter() - start
    return result


def _on_written_sets(checks: StepChecks, bounded: list[tuple[CellTube | None, PropertyCheck | None]]
              ) -> list[tuple[CellTube | None, PropertyCheck | None]]:
    """``bounded`` with every satisfied cell checked again on the pieces of each of its sets, the sets that the
    ``--json`` file's ``cell_sets`` writes ([Outcome.cell_sets][reachopt.workflows.arch_comp.runner.Outcome.cell_sets]),
    so that a verified verdict follows from the file alone; a cell that fails there fails (and is split)."""
    rows = [i for i, (t, chk) in enumerate(bounded) if t is not None and chk is not None and chk.satisfied]
    out = list(bounded)
    if not rows:
        return out
    for i, failure in zip(rows, checks.piece_failures([bounded[i][0] for i in rows]), strict=True):
        if failure is not None:
            out[i] = (None, PropertyCheck(False, min(failure["margin"], bounded[i][1].margin), [failure]))
    return out


def _where(check: PropertyCheck) -> str:
    f = check.failures[0] if check.failures else {}
    if f.get("reason"):
        return f"{f['reason']} at step {f.get('k')}"
    return f"margin {check.margin:.3g} at {f.get('where')} {f.get('k')}"
