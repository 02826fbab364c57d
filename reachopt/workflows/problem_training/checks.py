"""Is the controller being trained verified yet? Simulate first (cheap), then the sound splitting verifier."""

from __future__ import annotations

import copy
import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import nn

from ...training.files import atomic_write_text
from ..arch_comp.falsify import TOLERANCE
from ..arch_comp.runner import Outcome, json_safe
from ..arch_comp.sampled import SampledDataInstance
from ..arch_comp.verify import verify

__all__ = ["ControllerCheck", "check_controller", "corners", "simulated_margin", "simulation_starts",
           "with_controller"]

SIMULATED_STARTS = 512
"""Uniform starts in ``X_0`` (and its corners) simulated before a verification is attempted."""


def with_controller(inst: SampledDataInstance, policy: nn.Module) -> SampledDataInstance:
    """A copy of the problem whose controller is a frozen float64 copy of ``policy``."""
    controller = copy.deepcopy(policy).double()
    for p in controller.parameters():
        p.requires_grad_(False)
    out = SampledDataInstance(inst.name, inst.description, inst.plant, controller, inst.initial, inst.period,
                              inst.steps, inst.prop, copy.deepcopy(inst.settings), inst.plot)
    out.source, out.has_controller = inst.source, True
    return out


@dataclass
class ControllerCheck:
    """One check: ``verified``, a JSON-ready ``summary``, when verification ran its ``outcome``, and the simulated
    starts closest to violating the property (``hard``, for training)."""

    verified: bool
    summary: dict[str, Any]
    outcome: Outcome | None = None
    hard: torch.Tensor | None = None

    def write(self, path: Path | None) -> None:
        """Write the outcome's ``--json`` record (with the per-cell proof) atomically to ``path``."""
        if path is not None and self.outcome is not None:
            atomic_write_text(path, json.dumps(json_safe(self.outcome.to_json())))


def corners(inst: SampledDataInstance, limit: int = 256) -> torch.Tensor:
    """Up to ``limit`` corners of ``X_0`` over its coordinates of nonzero width (all of them up to 8 such
    coordinates), ``[C, n]``."""
    lo, hi = inst.initial.lower.to(torch.float64), inst.initial.upper.to(torch.float64)
    free = (hi > lo).nonzero().reshape(-1).tolist()
    count = min(2 ** len(free), limit)
    r = torch.zeros(count, lo.shape[0], dtype=torch.float64)
    for bit, d in enumerate(free):
        r[:, d] = torch.tensor([(i >> bit) & 1 for i in range(count)], dtype=torch.float64)
    return lo + r * (hi - lo)


def simulation_starts(inst: SampledDataInstance, count: int = SIMULATED_STARTS) -> torch.Tensor:
    """The starts a check simulates: ``count`` uniform in ``X_0`` (a fixed seed) and its corners."""
    n = inst.initial.dim
    lo, hi = inst.initial.lower.to(torch.float64), inst.initial.upper.to(torch.float64)
    r = torch.rand(count, n, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    return torch.cat([lo + r * (hi - lo), corners(inst)])


def simulated_margin(inst: SampledDataInstance, count: int = SIMULATED_STARTS,
                     worst: int = 16) -> tuple[float, torch.Tensor]:
    """The smallest property margin over ``count`` simulated trajectories (RK4 screening, not a bound), and the
    ``worst`` starts with the smallest margins."""
    starts = simulation_starts(inst, count)
    with torch.no_grad():
        sim = inst.simulate(starts)
        m = torch.nan_to_num(inst.prop.trajectory_margins(sim.samples, inst.period, sim.dense_times, sim.dense),
                             nan=float("-inf"))
    order = torch.argsort(m)[:worst]
    return float(m.min()), starts[order]


def check_controller(inst: SampledDataInstance, policy: nn.Module, seconds: float,
                     split: list[int] | None = None) -> ControllerCheck:
    """Simulate ``policy`` in the loop; if no start violates the property, verify it soundly within ``seconds``,
    from the grid of ``X_0`` with ``split[i]`` cells along coordinate ``i`` (``[verify] split``) when given."""
    candidate = with_controller(inst, policy)
    if split is not None:
        candidate.settings.setdefault("verify", {})["split"] = [int(c) for c in split]
    start = time.perf_counter()
    margin, hard = simulated_margin(candidate)
    if margin < 0:
        return ControllerCheck(False, {"verified": False, "simulated_margin": margin,
                                       "reason": "a simulated trajectory violates the property",
                                       "seconds": time.perf_counter() - start}, None, hard)
    ver = verify(candidate, time.perf_counter() + float(seconds))
    summary = {"verified": ver.verified, "simulated_margin": margin, "cells": len(ver.cells),
               "reason": ver.reason, "seconds": time.perf_counter() - start}
    if split is not None:
        summary["split"] = [int(c) for c in split]
    settings = {"time_limit": float(seconds), **{k: dict(v) for k, v in candidate.settings.items()},
                "method": candidate.method_settings(), "confirm_margin": TOLERANCE}
    verdict = "verified" if ver.verified else "unknown"
    outcome = Outcome(candidate, verdict, time.perf_counter() - start, ver.reason, None, ver, settings)
    return ControllerCheck(ver.verified, summary, outcome, hard)
