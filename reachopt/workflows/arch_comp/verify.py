"""Sound verification with automatic splitting of ``X_0``.

Start from the ``[verify] split`` grid of ``X_0`` (default: ``X_0`` itself); bound each cell
([reach_cell][reachopt.workflows.arch_comp.instance.AbstractInstance.reach_cell]) and check the property on its
sample-time boxes and between-sample enclosures; a cell that fails is bisected and its halves are queued (breadth
first), until every cell passes (verified), the time limit is reached, or the cells would exceed ``max_cells``
(unknown). The coordinate to bisect is the one whose spread moves the failing clause's margin most in a simulation
from the cell's centre and the midpoints of its faces; when simulation shows no difference, the widest coordinate
relative to ``X_0``.
"""

from __future__ import annotations

import itertools
import time
from dataclasses import dataclass, field
from typing import Any

import torch

from ...sets import Box
from ...specs.temporal import PropertyCheck
from .instance import AbstractInstance, CellTube, ReachUnavailableError

__all__ = ["VerificationResult", "split_dimension", "verify"]

MAX_CELLS = 4096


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


def split_dimension(instance: AbstractInstance, cell: Box, check: PropertyCheck) -> int | None:
    """The coordinate to bisect (module docstring), or ``None`` if the cell is a point."""
    lo, hi = cell.lower.to(torch.float64), cell.upper.to(torch.float64)
    width0 = (instance.initial.upper - instance.initial.lower).to(torch.float64)
    free = [i for i in range(cell.dim) if hi[i] > lo[i] and float((hi[i] - lo[i]) / width0[i]) > 1e-9]
    if not free:
        return None
    centre = (lo + hi) / 2
    probes = [centre]
    for i in free:
        for side in (lo[i], hi[i]):
            p = centre.clone()
            p[i] = side
            probes.append(p)
    clause = check.failures[0]["clause"] if check.failures else 0
    with torch.no_grad():
        sim = instance.simulate(torch.stack(probes))
        times_margins = instance.prop.clause_margins(sim.samples, instance.period, sim.dense_times, sim.dense)
    m = times_margins[clause][1].min(0).values if times_margins[clause][1].shape[0] else None
    if m is not None and torch.isfinite(m).all():
        spread = torch.stack([(m[1 + 2 * j] - m[2 + 2 * j]).abs() for j in range(len(free))])
        if float(spread.max()) > 0:
            return free[int(torch.argmax(spread))]
    rel = torch.stack([(hi[i] - lo[i]) / width0[i] for i in free])
    return free[int(torch.argmax(rel))]


def verify(instance: AbstractInstance, deadline: float) -> VerificationResult:
    """The splitting loop of the module docstring, until ``deadline`` (a ``time.perf_counter()`` value).

    Raises nothing for an unavailable bound method: the result then says why (``verified`` false).
    """
    cfg = instance.settings.get("verify", {})
    start = time.perf_counter()
    max_cells = int(cfg.get("max_cells", MAX_CELLS))
    queue = initial_cells(instance.initial, cfg.get("split"))
    done: list[tuple[Box, CellTube | None, PropertyCheck | None]] = []
    result = VerificationResult(False)
    while queue:
        if time.perf_counter() > deadline:
            result.reason = f"time limit reached with {len(queue)} cell(s) of X_0 left to bound"
            break
        cell = queue.pop(0)
        try:
            tube = instance.reach_cell(cell)
        except ReachUnavailableError as exc:
            result.reason = str(exc)
            result.cells = [(c, None, None) for c in [cell, *queue]] + done
            result.seconds = time.perf_counter() - start
            return result
        result.bounded += 1
        check = instance.prop.check(tube.boxes, tube.enclosures, instance.period, instance.continuous)
        if check.satisfied:
            done.append((cell, tube, check))
            continue
        dim = split_dimension(instance, cell, check)
        if dim is None or len(done) + len(queue) + 2 > max_cells:
            done.append((cell, tube, check))
            why = "a point cell fails" if dim is None else f"more than {max_cells} cells of X_0 would be needed"
            result.reason = f"not verified: {why} (margin {check.margin:.3g} at {check.failures[0]['where']} " \
                            f"{check.failures[0]['k']})"
            break
        queue.extend(_bisect(cell, dim))
    result.cells = done + [(c, None, None) for c in queue]
    result.verified = not queue and all(chk is not None and chk.satisfied for _, _, chk in done)
    if result.verified:
        result.reason = ""
    result.seconds = time.perf_counter() - start
    return result
