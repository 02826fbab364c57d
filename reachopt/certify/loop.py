"""Float64 certification of a closed loop: reach-avoid and invariance certificates as plain dicts.

Rules (boxes from iterated one-step bounds of the chosen verifier, CROWN by default):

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
from ..reach.registry import get_verifier
from ..reach.tube import reach, simulate
from ..sets import Box
from ..specs import Invariance, ReachAvoid
from .invariant import find_invariant_set
from .rules import DEFAULT_TOLERANCE, inflate

__all__ = ["certify", "versions"]


def versions() -> dict[str, str]:
    """Versions recorded in certificates (reachopt, torch, python)."""
    return {"reachopt": __version__, "torch": torch.__version__, "python": platform.python_version()}


def _avoid(spec, lower: torch.Tensor, upper: torch.Tensor, tol: float) -> tuple[bool, list[float]]:
    ra = ReachAvoid(None, spec.obstacles, max(lower.shape[0] - 1, 0))
    res = ra.evaluate((lower, upper), tol=tol)
    return res.satisfied, res.details["obstacle_margin_per_step"]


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
            invariant_depth: int = 0) -> dict[str, Any]:
    """Certify ``spec`` for the closed loop from ``initial_set`` in float64; returns the certificate dict.

    ``partition`` splits ``X_0`` into cells for the reach tube; ``invariant_partition`` splits each
    candidate invariant box into cells, which are bisected up to ``invariant_depth`` times where they
    fail ([`check_invariant_boxes`][reachopt.certify.invariant.check_invariant_boxes]).

    ``samples`` trajectories (plus the corners of ``X_0``) are also simulated as a sanity check
    (reported under ``"sampled"``; they prove nothing).
    """
    loop = loop.to(torch.float64)
    x0 = initial_set.detach().to(torch.float64)
    v = get_verifier(verifier)
    vname = getattr(v, "name", str(verifier))
    start = time.perf_counter()
    with torch.no_grad():
        tube = reach(loop, x0, spec.horizon, method=v, partition=partition)
    lower = torch.stack([b.lower for b in tube])
    upper = torch.stack([b.upper for b in tube])
    i_lo, i_up = inflate(lower, upper, tolerance)
    cert: dict[str, Any] = {"spec": spec.to_dict(), "spec_kind": spec.kind, "verifier": vname, "dtype": "float64",
                            "tolerance": tolerance, "horizon": spec.horizon, "partition": partition,
                            "initial_set": x0.tolist(), "boxes": [b.tolist() for b in tube],
                            "statuses": list(tube.statuses)}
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
        sampled = spec.evaluate_trajectories(states, None if inv is None else Box(inv["lower"], inv["upper"],
                                                                                   dtype=torch.float64))
        cert.update(verified=bool(ok and avoid_ok), invariant_set=inv, obstacle_margin_per_step=margins,
                    invariant_search={"partition": invariant_partition, "depth": invariant_depth})
    cert["sampled"] = {"n": int(states.shape[1]), "satisfied": sampled.satisfied, "step": sampled.step,
                       "outside_boxes": escaped, **sampled.details}
    cert["seconds"] = time.perf_counter() - start
    cert["versions"] = versions()
    return cert
