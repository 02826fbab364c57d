"""Float64 certification of a closed loop: reach-avoid and invariance certificates as plain dicts.

Rules (boxes from iterated one-step bounds of the chosen verifier, CROWN by default; only a sound verifier, one
whose boxes are outer bounds, may certify):

* reach-avoid: every ``R_t`` (``t = 0..T``) is disjoint from every obstacle and some ``R_t`` lies
  inside the goal (the first such ``t`` is reported); for a continuous-time plant every between-sample
  enclosure (``tube.enclosures``) must be disjoint from the obstacles too;
* invariance: a box ``S`` that is forward invariant ([reachopt.certify.invariant][]), entered by some ``R_t``,
  with ``R_0..R_t`` and ``S`` clear of the obstacles.

Tolerances are those of [reachopt.certify.rules][]. Certifying a *run directory* (with its recorded settings and
an independent re-check) is [reachopt.workflows.certify_run][], one stage up.
"""

from __future__ import annotations

import platform
import time
from typing import Any

import torch

from .._version import __version__
from ..engine.registry import get_verifier
from ..parallel import AbstractExecutor, SerialExecutor
from ..reach.tube import simulate
from ..sets import Box
from ..specs import Invariance, ReachAvoid
from .cells import CELLS_PER_TASK, reach_in_tasks
from .invariant import find_invariant_set
from .rules import DEFAULT_TOLERANCE, inflate, require_sound

__all__ = ["certify", "versions"]


def versions() -> dict[str, str]:
    """Versions recorded in certificates (reachopt, torch, python)."""
    return {"reachopt": __version__, "torch": torch.__version__, "python": platform.python_version()}


def _avoid(spec, lower: torch.Tensor, upper: torch.Tensor, tol: float) -> tuple[bool, list[float]]:
    ra = ReachAvoid(None, spec.obstacles, max(lower.shape[0] - 1, 0))
    res = ra.evaluate((lower, upper), tol=tol)
    return res.satisfied, res.details["obstacle_margin_per_step"]


def _tube(loop, x0: Box, horizon: int, verifier: Any, partition: Any, verifier_options: dict[str, Any] | None,
          executor: AbstractExecutor, cells_per_task: int, progress: bool):
    """The verifier (with its options; ``"unroll"`` goes to the stepper) and the tube, task seconds, provenance."""
    options = dict(verifier_options or {})
    unroll = int(options.pop("unroll", 1))
    v = get_verifier(verifier, **options)
    require_sound(v)
    v = get_verifier(v, rigorous=True)  # inner bounds (sampling, nlp) never certify
    return (v, *reach_in_tasks(loop, x0, horizon, v, partition, executor, cells_per_task, progress, unroll=unroll))
def _between_samples(spec, tube, tolerance: float) -> dict[str, Any]:
    """For a continuous-time plant: the enclosures of every period checked against the obstacles."""
    if not getattr(tube, "enclosures", None):
        return {}
    lower = torch.stack([b.lower for b in tube.enclosures])
    upper = torch.stack([b.upper for b in tube.enclosures])
    e_lo, e_up = inflate(lower, upper, tolerance)
    clear, margins = _avoid(spec, e_lo, e_up, 0.0) if spec.obstacles else (True, [])
    return {"clear": clear, "record": {"period": tube.period, "enclosures": [b.tolist() for b in tube.enclosures],
                                       "obstacle_margin_between_samples": margins}}


def certify(loop, initial_set: Box, spec: ReachAvoid | Invariance, verifier: Any = "crown",
            partition: int | tuple[int, ...] | None = None, tolerance: float = DEFAULT_TOLERANCE,
            samples: int = 10_000, invariant_partition: int | tuple[int, ...] | None = None,
            invariant_depth: int = 0, cells: Box | None = None, verifier_options: dict | None = None,
            executor: AbstractExecutor | None = None, progress: bool = False,
            cells_per_task: int = CELLS_PER_TASK) -> dict[str, Any]:
    """Certify ``spec`` for the closed loop from ``initial_set`` in float64; returns the certificate dict.

    ``partition`` splits ``X_0`` into cells for the reach tube; ``invariant_partition`` splits each
    candidate invariant box into cells, which are bisected up to ``invariant_depth`` times where they
    fail ([`check_invariant_boxes`][reachopt.certify.invariant.check_invariant_boxes]).

    ``cells`` (``[N, n]``, covering ``X_0``; from [refine][reachopt.certify.refine.refine]) replace the grid
    ``partition``; certificates over cells list them (``"cells": [[lower, upper], ...]``). ``verifier_options``
    go to the verifier (``"unroll"`` to [reach][reachopt.engine.tube.reach]) and are recorded.

    ``samples`` trajectories (plus the corners of ``X_0``) are also simulated as a sanity check
    (reported under ``"sampled"``; they prove nothing). ``"bound_provenance"`` records, per step of the tube, the
    source of each side of the box and the largest residual correction
    ([`step_record`][reachopt.solvers.provenance.step_record]).

    The tube is bounded in tasks of ``X_0`` cells ([reach_in_tasks][reachopt.certify.cells.reach_in_tasks]) on
    ``executor`` (serial by default; a [RayExecutor][reachopt.parallel.ray_executor.RayExecutor] gives the same
    certificate bit for bit), ``cells_per_task`` cells per task; ``"settings"`` records the executor and each
    task's seconds.

    Raises:
        ConfigError: ``verifier`` gives inner bounds (``sampling``, ``nlp``: they can falsify, never prove; see
            [require_sound][reachopt.certify.rules.require_sound]); an unknown name raises ``UnknownVerifierError``.
    """
    loop = loop.to(torch.float64)
    x0 = initial_set.detach().to(torch.float64)
    start = time.perf_counter()
    executor = executor or SerialExecutor()
    v, tube, task_seconds, provenance = _tube(loop, x0, spec.horizon, verifier, cells if cells is not None else
                                              partition, verifier_options, executor, cells_per_task, progress)
    i_lo, i_up = inflate(torch.stack([b.lower for b in tube]), torch.stack([b.upper for b in tube]), tolerance)
    cert = _header(spec, getattr(v, "name", str(verifier)), tolerance, partition, x0, tube, verifier_options)
    cert["bound_provenance"] = provenance
    states = simulate(loop, x0, spec.horizon, samples, generator=torch.Generator().manual_seed(0),
                      include_corners=x0.dim <= 12)
    escaped = sum(int((~tube[t].contains(states[t], tol=tolerance)).sum()) for t in range(len(tube)))
    if isinstance(spec, ReachAvoid):
        res = spec.evaluate((i_lo, i_up), tol=0.0)
        sampled = spec.evaluate_trajectories(states)
        between = _between_samples(spec, tube, tolerance)
        cert.update(verified=res.satisfied and between.get("clear", True), goal_step=res.step,
                    obstacle_margin_per_step=res.details["obstacle_margin_per_step"],
                    goal_margin_per_step=res.details["goal_margin_per_step"], **between.get("record", {}))
    else:
        updates, inv = _invariance(loop, tube, spec, v, tolerance, invariant_partition, invariant_depth, i_lo, i_up)
        sampled = spec.evaluate_trajectories(states, None if inv is None else Box(inv["lower"], inv["upper"],
                                                                                   dtype=torch.float64))
        cert.update(updates)
    cert["sampled"] = {"n": int(states.shape[1]), "satisfied": sampled.satisfied, "step": sampled.step,
                       "outside_boxes": escaped, **sampled.details}
    cert["seconds"] = time.perf_counter() - start
    cert["settings"] = {**executor.describe(), "cells_per_task": cells_per_task, "task_seconds": task_seconds}
    cert["versions"] = versions()
    return cert


def _header(spec, vname: str, tolerance: float, partition, x0: Box, tube, verifier_options) -> dict[str, Any]:
    """The certificate's settings and boxes (what ``check`` recomputes), and the cells when partitioned."""
    cert: dict[str, Any] = {"spec": spec.to_dict(), "spec_kind": spec.kind, "verifier": vname, "dtype": "float64",
                            "tolerance": tolerance, "horizon": spec.horizon, "partition": partition,
                            "initial_set": x0.tolist(), "boxes": [b.tolist() for b in tube],
                            "statuses": list(tube.statuses), "verifier_options": dict(verifier_options or {})}
    if tube.cells is not None:
        cert["cells"] = [[lo, up] for lo, up in zip(*tube.cells[0].tolist(), strict=True)]
    return cert


def _invariance(loop, tube, spec, v, tolerance, invariant_partition, invariant_depth, i_lo, i_up):
    """The invariance verdict: a certified box ``S`` entered by the tube, with ``R_0..R_t`` and ``S`` clear."""
    inv = find_invariant_set(loop, list(tube), spec, v, tolerance, invariant_partition, invariant_depth)
    ok = inv is not None
    avoid_ok, margins = _avoid(spec, i_lo, i_up, 0.0)
    if ok:
        s_lo, s_up = torch.tensor(inv["lower"]), torch.tensor(inv["upper"])
        avoid_ok, margins = _avoid(spec, i_lo[: inv["t"] + 1], i_up[: inv["t"] + 1], 0.0)
        s_clear, _ = _avoid(spec, s_lo[None], s_up[None], 0.0)
        inv["clear_of_obstacles"] = s_clear
        inv["inside_goal"] = None if spec.goal is None else bool(spec.goal.inside_margin(s_lo, s_up) >= 0)
        avoid_ok = avoid_ok and s_clear
    return {"verified": bool(ok and avoid_ok), "invariant_set": inv, "obstacle_margin_per_step": margins,
            "invariant_search": {"partition": invariant_partition, "depth": invariant_depth}}, inv
