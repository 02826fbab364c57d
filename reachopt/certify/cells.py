"""Reach tubes computed as independent units of ``X_0`` cells, on any executor, gathered in a fixed order.

Every cell of a partition of ``X_0`` has its own tube (the cells are never merged between steps), so the
cells split into tasks of [CELLS_PER_TASK][reachopt.certify.cells.CELLS_PER_TASK] each: a task bounds its cells
through every step, and the driver concatenates the tasks' boxes in cell order. The tasks are the same
whatever runs them (each with one torch thread), so a [RayExecutor][reachopt.parallel.ray_executor.RayExecutor]
gives bit for bit the tube of the [SerialExecutor][reachopt.parallel.base.SerialExecutor].
"""

from __future__ import annotations

import time
from typing import Any

import torch

from ..parallel import AbstractExecutor, SerialExecutor
from ..reach.interface import StepResult
from ..reach.registry import get_verifier
from ..reach.tube import ReachTube, initial_cells, make_stepper
from ..sets import Box
from ..verifiers.provenance import step_record

__all__ = ["CELLS_PER_TASK", "reach_in_tasks"]

CELLS_PER_TASK = 8
"""``X_0`` cells bounded together in one task: enough work per task to amortise scheduling."""


def reach_in_tasks(loop, initial_set: Box, horizon: int, verifier: Any = "crown",
                   partition: int | tuple[int, ...] | Box | None = None, executor: AbstractExecutor | None = None,
                   cells_per_task: int = CELLS_PER_TASK, progress: bool = False,
                   unroll: int = 1) -> tuple[ReachTube, list[float], list[dict[str, Any]]]:
    """The reach tube of ``loop`` from ``initial_set`` (split into ``partition`` cells), the per-task seconds, and
    per step the provenance of each side of the hull ([step_record][reachopt.verifiers.provenance.step_record]).

    Equivalent to ``reach(loop, initial_set, horizon, verifier, partition=partition, unroll=unroll)``, computed in
    tasks of ``cells_per_task`` cells on ``executor`` (serial by default); ``partition`` is a grid or the cells
    themselves (a batched box covering ``initial_set``). ``tube.cells`` is ``None`` without a partition.
    """
    executor = executor or SerialExecutor()
    make_stepper(get_verifier(verifier), loop, initial_set, unroll, "window")  # bad options fail here, not on a worker
    cells = initial_cells(initial_set, partition)
    if partition is None:
        cells = Box(cells.lower[None], cells.upper[None], validate=False)
    n = cells.lower.shape[0]
    units = [(cells.lower[i:i + cells_per_task], cells.upper[i:i + cells_per_task])
             for i in range(0, n, cells_per_task)]
    results = executor.map(_tube_of_cells, units, shared=(loop, verifier, int(horizon), unroll), progress=progress,
                           label="X_0 cells", tally=lambda r: "bounded")
    per_step = list(zip(*[r.value["boxes"] for r in results], strict=True))  # [T + 1] tuples over tasks
    stacked = [Box(torch.cat([b[0] for b in step]), torch.cat([b[1] for b in step]), validate=False)
               for step in per_step]
    hulls = [initial_set] + [s.hull() for s in stacked[1:]]
    times = [sum(r.value["times"][t] for r in results) for t in range(int(horizon))]
    statuses = [_combine([r.value["statuses"][t] for r in results]) for t in range(int(horizon))]
    name = results[0].value["method"] if results else getattr(verifier, "name", str(verifier))
    tube = ReachTube(hulls, stacked if partition is not None else None, name, times, statuses)
    records = [_provenance(stacked[t + 1], [r.value["bounds"][t] for r in results], name, partition is None)
               for t in range(int(horizon))]
    return tube, [r.seconds for r in results], records


def _tube_of_cells(shared: tuple, unit: tuple[torch.Tensor, torch.Tensor]) -> dict[str, Any]:
    """One task: bound a batch of cells through every step (runs on a worker)."""
    loop, verifier, horizon, unroll = shared
    lo, up = unit
    v = get_verifier(verifier)
    current = Box(lo, up, validate=False)
    stepper = make_stepper(v, loop, current, unroll, "window")
    boxes, times, statuses, bounds = [(lo, up)], [], [], []
    with torch.no_grad():
        for _ in range(horizon):
            start = time.perf_counter()
            result = stepper(current)
            times.append(time.perf_counter() - start)
            statuses.append(result.status)
            bounds.append(result.info.get("bounds") if isinstance(result.info, dict) else None)
            current = result.box
            boxes.append((current.lower, current.upper))
    return {"boxes": boxes, "times": times, "statuses": statuses, "bounds": bounds,
            "method": getattr(v, "name", type(v).__name__)}


def _provenance(cells: Box, infos: list[dict[str, Any] | None], method: str, single: bool) -> dict[str, Any]:
    """One step's provenance over all tasks: their per-cell ``info["bounds"]`` joined in cell order."""
    if any(i is None for i in infos):
        merged = None
    else:
        merged = {key: [row for i in infos for row in i[key]] for key in ("lower", "upper", "lower_lead",
                                                                          "upper_lead")}
        for key in ("max_residual_correction", "max_gap"):
            values = [i[key] for i in infos if i.get(key) is not None]
            merged[key] = max(values) if values else None
    box = Box(cells.lower[0], cells.upper[0], validate=False) if single else cells
    return step_record(StepResult(box, 0.0, info={} if merged is None else {"bounds": merged}), method)


def _combine(statuses: list[str]) -> str:
    unique = list(dict.fromkeys(statuses))
    return unique[0] if len(unique) == 1 else "; ".join(unique)
