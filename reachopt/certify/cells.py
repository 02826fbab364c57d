"""Reach tubes computed as independent tasks of ``X_0`` cells, on any executor, gathered in a fixed order.

Every cell of a partition of ``X_0`` has its own tube (the cells are never merged between steps), so the cells split
into tasks of [CELLS_PER_TASK][reachopt.certify.cells.CELLS_PER_TASK] each: a task bounds its cells through every step
([drive][reachopt.engine.loop.drive], with the rigorous verifier), and the driver joins the tasks' runs in cell order
([join_runs][reachopt.engine.loop.join_runs]) into the tube. The tasks are the same whatever runs them (each with one
torch thread), so a [RayExecutor][reachopt.parallel.ray_executor.RayExecutor] gives bit for bit the tube of the
[SerialExecutor][reachopt.parallel.base.SerialExecutor]. Continuous-time plants keep their between-sample enclosures,
per cell.
"""

from __future__ import annotations

from typing import Any

import torch

from ..engine.chains import make_chain
from ..engine.loop import StepRun, drive, join_runs
from ..engine.registry import get_verifier
from ..engine.tube import initial_cells, tube_from_run
from ..parallel import AbstractExecutor, SerialExecutor
from ..reach.interface import StepResult
from ..reach.tube import ReachTube
from ..sets import Box
from ..solvers.provenance import step_record

__all__ = ["CELLS_PER_TASK", "reach_in_tasks"]

CELLS_PER_TASK = 8
"""``X_0`` cells bounded together in one task: enough work per task to amortise scheduling."""


def reach_in_tasks(loop, initial_set: Box, horizon: int, verifier: Any = "crown",
                   partition: int | tuple[int, ...] | Box | None = None, executor: AbstractExecutor | None = None,
                   cells_per_task: int = CELLS_PER_TASK, progress: bool = False,
                   unroll: int = 1) -> tuple[ReachTube, list[float], list[dict[str, Any]]]:
    """The reach tube of ``loop`` from ``initial_set`` (split into ``partition`` cells), the per-task seconds, and
    per step the provenance of each side of the hull ([step_record][reachopt.solvers.provenance.step_record]).

    Equivalent to ``reach(loop, initial_set, horizon, verifier, partition=partition, unroll=unroll)``, computed in
    tasks of ``cells_per_task`` cells on ``executor`` (serial by default); ``partition`` is a grid or the cells
    themselves (a batched box covering ``initial_set``). ``tube.cells`` is ``None`` without a partition.
    """
    executor = executor or SerialExecutor()
    v = get_verifier(verifier, rigorous=True)
    make_chain(v, loop, initial_set, unroll)  # a bad option fails here, before any task
    cells = initial_cells(initial_set, partition)
    if partition is None:
        cells = Box(cells.lower[None], cells.upper[None], validate=False)
    n = cells.lower.shape[0]
    units = [(cells.lower[i:i + cells_per_task], cells.upper[i:i + cells_per_task])
             for i in range(0, n, cells_per_task)]
    results = executor.map(_run_cells, units, shared=(loop, v, int(horizon), unroll), progress=progress,
                           label="X_0 cells", tally=lambda r: "bounded")
    run = join_runs([r.value for r in results])
    name = getattr(v, "name", type(v).__name__)
    tube = tube_from_run(initial_set, run, partition is not None, name, loop)
    records = [_provenance(run.boxes[t + 1], run.infos[t], name) for t in range(int(horizon))]
    return tube, [r.seconds for r in results], records


def _run_cells(shared: tuple, unit: tuple[torch.Tensor, torch.Tensor]) -> StepRun:
    """One task: bound a batch of cells through every step (runs on a worker)."""
    loop, verifier, horizon, unroll = shared
    cells = Box(unit[0], unit[1], validate=False)
    chain = make_chain(get_verifier(verifier, rigorous=True), loop, cells, unroll)
    with torch.no_grad():
        return drive(chain, cells, horizon)


def _provenance(cells: Box, infos: list[dict[str, Any]], method: str) -> dict[str, Any]:
    """One step's provenance over all tasks: their per-cell ``info["bounds"]`` joined in cell order."""
    bounds = [i.get("bounds") for i in infos]
    if any(b is None for b in bounds):
        merged = None
    else:
        merged = {key: [row for b in bounds for row in b[key]] for key in ("lower", "upper", "lower_lead",
                                                                           "upper_lead")}
        for key in ("max_residual_correction", "max_gap"):
            values = [b[key] for b in bounds if b.get(key) is not None]
            merged[key] = max(values) if values else None
    state = Box(cells.lower, cells.upper, validate=False)
    return step_record(StepResult(state, 0.0, info={} if merged is None else {"bounds": merged}), method)
