"""The verdict logic: falsify first, then verify soundly with splitting, then falsify harder; never a wrong verdict.

1. A quick falsification (screening, confirmation) -> FALSIFIED if a counterexample is confirmed.
2. Sound reachability with automatic splitting of ``X_0`` -> VERIFIED if every cell's sets satisfy the property.
3. If time is left, an intensive falsification (more samples, gradient search, worst-case search) -> FALSIFIED.
4. Otherwise UNKNOWN, with the reason (reachability unavailable, time limit, too many cells, ...).

[Outcome.to_json][reachopt.workflows.arch_comp.runner.Outcome.to_json] writes the ``--json`` contract.
"""

from __future__ import annotations

import math
import platform
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any

import torch

from ..._version import __version__
from .batch import StepChecks
from .falsify import TOLERANCE, FalsificationResult, falsify
from .instance import AbstractInstance
from .verify import VerificationResult, verify

__all__ = ["Outcome", "json_safe", "run_instance", "run_instance_file", "torch_threads", "versions", "warm_up"]

VERDICTS = ("verified", "falsified", "unknown")
QUICK_SHARE = 0.1
"""At most this share of the time limit goes to the first, quick falsification."""
INTENSIVE_BUDGET = 20.0
"""Seconds for the intensive falsification after a failed verification (``[falsify] budget`` overrides it)."""


def json_safe(value: Any) -> Any:
    """``value`` with every non-finite float replaced by ``None`` (strict JSON has no NaN or infinity)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [json_safe(v) for v in value]
    return value


def versions() -> dict[str, str]:
    """Versions of the software that computed a verdict."""
    import numpy
    import scipy

    return {"reachopt": __version__, "torch": torch.__version__, "numpy": numpy.__version__,
            "scipy": scipy.__version__, "python": platform.python_version()}


@dataclass
class Outcome:
    """A verdict with its evidence (see the module docstring).

    Attributes:
        instance: the instance's name.
        verdict: ``"verified"``, ``"falsified"`` or ``"unknown"``.
        seconds: wall time of the analysis (falsification and reachability; loading the problem excluded).
        reason: for ``unknown``, why.
        falsification, verification: what each part did.
        settings: the settings used.
    """

    instance: AbstractInstance
    verdict: str
    seconds: float
    reason: str = ""
    falsification: FalsificationResult | None = None
    verification: VerificationResult | None = None
    settings: dict[str, Any] = field(default_factory=dict)

    @property
    def counterexample(self):
        """The confirmed counterexample, if falsified."""
        return None if self.falsification is None else self.falsification.counterexample

    def boxes(self) -> list[list[list[float]]]:
        """Hull of the reachable states at each sample time (over all cells), ``[]`` when incomplete."""
        return self._hulls("boxes")

    def enclosures(self) -> list[list[list[float]]]:
        """Hull of the between-sample enclosures of each period (over all cells), ``[]`` when there are none."""
        return self._hulls("enclosures")

    def _hulls(self, which: str) -> list[list[list[float]]]:
        ver = self.verification
        if ver is None or not ver.complete:
            return []
        per_cell = [getattr(t, which) for _, t, _ in ver.cells]
        if any(p is None for p in per_cell):
            return []
        out = []
        for k in range(len(per_cell[0])):
            lo = torch.cat([p[k][0] for p in per_cell]).min(0).values
            hi = torch.cat([p[k][1] for p in per_cell]).max(0).values
            out.append([lo.tolist(), hi.tolist()])
        return out

    def cell_sets(self) -> list[dict[str, Any]]:
        """When the final partition of ``X_0`` is bounded (a verified verdict): per leaf cell, ``{"x0", "boxes",
        "enclosures"}``, its box and its sound sets, each the box around its pieces: one per sample time and, for a
        continuous-time plant, one per period (``[]`` for a discrete-time one); where some set has several pieces
        (substep enclosures, VCAS's advisories) and the box around them does not prove the property, also
        ``"box_pieces"`` / ``"enclosure_pieces"``: per time a list of ``[lo, hi]`` boxes covering the pieces, merged
        while they still prove it. The property holds on every such box (on the time's box where there are none),
        so the cells prove the verdict alone (``docs/arch-comp.md``, "Checking a verdict from the JSON
        alone"). Else ``[]`` (the sets computed are then in
        [partial_sets][reachopt.workflows.arch_comp.runner.Outcome.partial_sets])."""
        return self._sets_of_cells(complete=True, key="x0")

    def partial_sets(self) -> list[dict[str, Any]]:
        """When [boxes][reachopt.workflows.arch_comp.runner.Outcome.boxes] is empty: the sound sets of each cell of
        ``X_0`` that has them, ``{"cell", "boxes", "enclosures"}`` (each set the hull of its pieces); else ``[]``."""
        return self._sets_of_cells(complete=False, key="cell")

    def _sets_of_cells(self, complete: bool, key: str) -> list[dict[str, Any]]:
        """The bounded cells' sets when the verification's completeness is ``complete``, the cell's box under
        ``key``."""
        ver = self.verification
        if ver is None or ver.complete != complete:
            return []
        inst = self.instance
        checks = StepChecks(inst.prop, inst.period, inst.steps, inst.continuous)
        kept = [(c, t) for c, t, _ in ver.cells if t is not None]
        out = [{key: c.tolist(), "boxes": t.hull(t.boxes), "enclosures": t.hull(t.enclosures or [])} for c, t in kept]
        for name, where, which in (("box_pieces", "sample", "boxes"), ("enclosure_pieces", "enclosure", "enclosures")):
            sets = [getattr(t, which) or [] for _, t in kept]
            longest = max((len(x) for x in sets), default=0)
            full = [i for i, x in enumerate(sets) if x and len(x) == longest]
            for i, pieces in zip(full, checks.proof_pieces(where, [sets[i] for i in full]), strict=True):
                if pieces is not None:
                    out[i][name] = pieces
        return out

    def sets_reason(self) -> str:
        """Why [boxes][reachopt.workflows.arch_comp.runner.Outcome.boxes] is empty, and what
        [partial_sets][reachopt.workflows.arch_comp.runner.Outcome.partial_sets] covers; ``""`` when the boxes
        cover all of ``X_0``."""
        ver = self.verification
        if ver is None:
            first = self.verdict == "falsified"
            return "no reachable set was computed" + (": the quick falsification found a counterexample before any "
                                                      "reach computation" if first else "")
        if ver.complete:
            return ""
        have = sum(t is not None for _, t, _ in ver.cells)
        why = f" ({ver.reason})" if ver.reason else ""
        if not have:
            return f"no cell of X_0 has sound reachable sets{why}"
        return (f"partial_sets holds the sound sets of {have} of the {len(ver.cells)} cells of X_0, each covering "
                f"its own cell only; the others failed the property or were not bounded{why}")

    def to_json(self) -> dict[str, Any]:
        """The ``--json`` contract: instance, verdict, seconds, period, boxes, enclosures, cells, cell_sets (the
        proof of a verified verdict, [cell_sets][reachopt.workflows.arch_comp.runner.Outcome.cell_sets]),
        counterexample (when falsified), settings, versions; plus reason, property, the searches' summaries and,
        when ``boxes`` is empty, ``partial_sets`` and ``sets_reason``."""
        inst = self.instance
        cells = [] if self.verification is None else [c.tolist() for c, _, _ in self.verification.cells]
        out: dict[str, Any] = {
            "instance": inst.name, "verdict": self.verdict, "seconds": self.seconds, "period": inst.period,
            "boxes": self.boxes(), "enclosures": self.enclosures(), "cells": cells, "cell_sets": self.cell_sets(),
            "partial_sets": self.partial_sets(), "sets_reason": self.sets_reason(),
            "settings": self.settings, "versions": versions(), "reason": self.reason,
            "property": inst.prop.to_dict(), "steps": inst.steps, "state_names": list(inst.state_names),
            "falsification": None if self.falsification is None else self.falsification.to_dict(),
            "verification": None if self.verification is None else self.verification.to_dict(),
        }
        cex = self.counterexample
        if self.verdict == "falsified" and cex is not None:
            time_, clause = cex.where if cex.where else (None, None)
            out["counterexample"] = {"x0": cex.x0.tolist(), "trajectory": cex.samples.tolist(),
                                     "margins": cex.margins, "time": time_, "clause": clause,
                                     "method": cex.method}
        return out


_WARM: set[str] = set()


def warm_up(continuous: bool = True) -> float:
    """One-time process warm-up outside the timed analysis (the first ``torch.fx`` trace and CROWN pass and, with
    ``continuous``, the first ``solve_ivp`` call pay for imports and lazy initialisation); seconds spent. Like the
    warm-up runs of the competition's JuliaReach scripts, it makes a first instance's time comparable with later
    ones. Only continuous-time plants are confirmed with ``solve_ivp``: for the others scipy's integrators are never
    imported."""
    start = time.perf_counter()
    if "graph" not in _WARM:
        from torch import nn

        from ...bounds.crown import crown_bounds
        from ...graph.capture import capture

        net = nn.Sequential(nn.Linear(2, 4), nn.ReLU(), nn.Linear(4, 2)).double()
        graph = capture(net, 2).materialize(torch.float64)
        with torch.no_grad():
            crown_bounds(graph, -torch.ones(1, 2, dtype=torch.float64), torch.ones(1, 2, dtype=torch.float64))
        _WARM.add("graph")
    if continuous and "ode" not in _WARM:
        from scipy.integrate import solve_ivp

        solve_ivp(lambda _t, y: -y, (0.0, 1.0), [1.0], method="DOP853", rtol=1e-10, atol=1e-10)
        _WARM.add("ode")
    return time.perf_counter() - start


@contextmanager
def torch_threads(threads: int | None) -> Iterator[None]:
    """Run with ``threads`` torch threads (``None``: leave as is), restoring the previous number afterwards."""
    before = torch.get_num_threads()
    if threads is not None:
        torch.set_num_threads(int(threads))
    try:
        yield
    finally:
        torch.set_num_threads(before)


def run_instance(instance: AbstractInstance, time_limit: float = 600.0, threads: int | None = 1) -> Outcome:
    """Falsify, verify, falsify harder (module docstring), within ``time_limit`` seconds.

    ``threads``: torch threads during the run (default 1: these problems are many small tensor operations, for which
    extra threads cost more in synchronisation than they give; ``None`` keeps the current setting).
    """
    with torch_threads(threads):
        warm_up(instance.continuous)
        outcome = _run(instance, float(time_limit))
    outcome.settings["threads"] = threads
    return outcome


def run_instance_file(shared: tuple[float, int | None], path: str) -> Outcome:
    """One instance as a unit of work (see [reachopt.parallel][]): ``shared`` is ``(time_limit, threads)``."""
    from .problem import load_problem

    time_limit, threads = shared
    return run_instance(load_problem(path), time_limit, threads)


def _run(instance: AbstractInstance, time_limit: float) -> Outcome:
    start = time.perf_counter()
    deadline = start + time_limit
    settings = {"time_limit": time_limit, **{k: dict(v) for k, v in instance.settings.items()},
                "method": instance.method_settings(), "confirm_margin": TOLERANCE}
    quick = falsify(instance, min(deadline, start + QUICK_SHARE * time_limit))
    if quick.counterexample is not None:
        return Outcome(instance, "falsified", time.perf_counter() - start, "", quick, None, settings)
    ver = verify(instance, deadline)
    if ver.verified:
        return Outcome(instance, "verified", time.perf_counter() - start, "", quick, ver, settings)
    found = quick
    if time.perf_counter() < deadline:
        budget = float(instance.settings.get("falsify", {}).get("budget", INTENSIVE_BUDGET))
        found = quick.merge(falsify(instance, min(deadline, time.perf_counter() + budget), intensive=True))
        if found.counterexample is not None:
            return Outcome(instance, "falsified", time.perf_counter() - start, "", found, ver, settings)
    reason = ver.reason or "not verified"
    if found.best_margin < 0:
        reason += (f"; a simulated trajectory violated the property (margin {found.best_margin:.3g}) but accurate "
                   "re-simulation did not confirm it")
    return Outcome(instance, "unknown", time.perf_counter() - start, reason, found, ver, settings)
