"""The step loop shared by every reach computation: a stepper, the boxes it gives, and the tube they make.

[make_stepper][reachopt.reach.steps.make_stepper] picks the verifier's one-step or unrolled stepper, and for a
continuous-time plant bounds the loop's enclosure graph (next state and between-sample enclosures in one pass).
[run_steps][reachopt.reach.steps.run_steps] iterates it over a box or a batch of cells;
[join_runs][reachopt.reach.steps.join_runs] concatenates the runs of several batches of cells in cell order (the
cells of a partition never interact), and [tube_from_run][reachopt.reach.tube.tube_from_run] makes the
[ReachTube][reachopt.reach.tube.ReachTube]. [reach][reachopt.reach.tube.reach] is all four in one process; the
certification stage runs the middle two in tasks on an executor.
"""

from __future__ import annotations

import operator
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import torch

from ..errors import ConfigError
from ..sets import Box

__all__ = ["StepRun", "join_runs", "make_stepper", "run_steps"]


def make_stepper(verifier: Any, loop, box: Box, unroll: Any = 1, intermediate: str = "window"
                 ) -> tuple[Callable[[Box], Any], bool]:
    """``(stepper, splits)``: the verifier's one-step stepper, or its unrolled stepper for ``unroll > 1``
    (``intermediate``: ``"window"`` or ``"step"``, see [reachopt.bounds.unrolled][]); ``splits`` when the stepper
    bounds a continuous-time loop's enclosure graph (its boxes then carry the between-sample enclosures).

    Raises:
        ConfigError: ``unroll`` is not an integer ``>= 1``, the verifier cannot unroll, or unrolling is asked
            for a continuous-time plant (its enclosures are bounded one period at a time).
    """
    try:
        steps = operator.index(unroll)
    except TypeError:
        steps = 0
    if isinstance(unroll, bool) or steps < 1:
        raise ConfigError(f"unroll must be an integer >= 1, got {unroll!r}")
    sampled = bool(getattr(loop, "sampled_data", False))
    splits = sampled and bool(getattr(getattr(verifier, "capabilities", None), "sound", True))
    if steps == 1:
        return verifier.stepper(loop.enclosure_view() if splits else loop, box.dtype, box.device), splits
    if sampled:
        raise ConfigError("unroll > 1 is not available for continuous-time plants (their between-sample "
                          "enclosures are bounded period by period); use unroll=1")
    unrolled = getattr(verifier, "unrolled_stepper", None)
    if unrolled is None:
        name = getattr(verifier, "name", type(verifier).__name__)
        raise ConfigError(f"method {name!r} does not support unroll; use ibp, crown or alpha-crown")
    return unrolled(loop, box.dtype, box.device, steps, intermediate), False


@dataclass
class StepRun:
    """The boxes of one box or batch of cells through every step, as a stepper gave them.

    Attributes:
        boxes: ``R_0 .. R_T`` (batched ``[C, n]`` for cells).
        substeps: continuous-time loops with a sound method: per step ``1 .. T`` the ``(lower, upper)`` of each
            cell's substep enclosures, ``[C, S, n]`` (``[S, n]`` for one box); else ``None``.
        times, statuses: per step, wall time and solver status.
        infos: per step, the list of the stepper results' ``info`` (one per joined run).
    """

    boxes: list[Box]
    substeps: list[tuple[torch.Tensor, torch.Tensor]] | None
    times: list[float]
    statuses: list[str]
    infos: list[list[dict[str, Any]]]


def run_steps(stepper: Callable[[Box], Any], start: Box, horizon: int, splits: bool, state_dim: int) -> StepRun:
    """Iterate ``stepper`` from ``start`` for ``horizon`` steps (see [StepRun][reachopt.reach.steps.StepRun])."""
    boxes, times, statuses, infos = [start], [], [], []
    substeps: list[tuple[torch.Tensor, torch.Tensor]] | None = [] if splits else None
    current = start
    for _ in range(int(horizon)):
        tick = time.perf_counter()
        result = stepper(current)
        times.append(time.perf_counter() - tick)
        statuses.append(result.status)
        infos.append([result.info if isinstance(result.info, dict) else {}])
        current = result.box
        if splits:
            lo, up = current.lower, current.upper
            n = state_dim
            substeps.append((lo[..., n:].unflatten(-1, (-1, n)), up[..., n:].unflatten(-1, (-1, n))))
            current = Box(lo[..., :n], up[..., :n], validate=False)
        boxes.append(current)
    return StepRun(boxes, substeps, times, statuses, infos)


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
