"""Where each side of a solver-based box came from, and the per-step record certificates keep of it.

The ``lp``, ``sdp`` and ``milp`` verifiers bound every side (the lower and upper bound of each output, per cell)
twice: rigorously from the solver's dual point ([reachopt.solvers.safe_bounds][]) and by CROWN. The box is the
intersection; [`combine_bounds`][reachopt.solvers.provenance.combine_bounds] names, per side, which of the two it
kept (``SAFE_DUAL``, ``SAFE_BNB``, ``SAFE_BNB_FRONTIER`` or ``CROWN``) and the step's ``info["bounds"]`` carries those
names with the largest residual correction applied and the largest gap to the solver's own value.
[`BoundRecorder`][reachopt.solvers.provenance.BoundRecorder] wraps any verifier to collect these records over a
reach computation, reduced to one record per step of the tube (for a partition, the cell that attains each side of
the hull names its source).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import torch

from ..reach.interface import AbstractVerifier, StepResult
from ..sets import Box

__all__ = ["CROWN", "SAFE_BNB", "SAFE_BNB_FRONTIER", "SAFE_DUAL", "BoundRecorder", "Sides", "bounds_info",
           "check_provenance", "combine_bounds", "step_record"]

SAFE_DUAL = "safe-dual"
"""A weak-duality bound from the solver's dual point, residual and rounding bounded (rigorous)."""
SAFE_BNB = "safe-bnb"
"""MILP: the solver's bound re-proved by a branch and bound whose every leaf has a safe dual bound (rigorous)."""
SAFE_BNB_FRONTIER = "safe-bnb-frontier"
"""MILP: that branch and bound stopped on its node or time limit; the bound is its frontier's (rigorous, looser)."""
CROWN = "crown"
"""CROWN's bound was kept: tighter than the safe bound, or the safe bound could not be established."""


class Sides:
    """Per side (``[B, m]`` each): the source kept and its lead (how far it beat the other bound; ``inf`` when
    the other was not finite)."""

    def __init__(self, lower: np.ndarray, upper: np.ndarray, lower_lead: np.ndarray, upper_lead: np.ndarray) -> None:
        self.lower, self.upper, self.lower_lead, self.upper_lead = lower, upper, lower_lead, upper_lead


def combine_bounds(values: np.ndarray, sources: np.ndarray, crown_out: tuple, like: Box,
                   shape) -> tuple[Box, Sides]:
    """Box from rigorous minima ``values [B, 2m]`` (rows ``+e_i`` then ``-e_i``) intersected with CROWN's box.

    ``sources [B, 2m]`` names the rigorous bound of each objective. Returns the box (dtype and device of ``like``)
    and the [`Sides`][reachopt.solvers.provenance.Sides]: ``CROWN`` wherever CROWN's side was kept.
    """
    m = values.shape[1] // 2
    safe_lo, safe_up = values[:, :m], -values[:, m:]
    c_lo, c_up = (t.detach().double().cpu().numpy() for t in crown_out)
    lo, up = np.maximum(safe_lo, c_lo), np.minimum(safe_up, c_up)
    with np.errstate(invalid="ignore"):  # a safe bound of -inf leads by inf (CROWN's bound is kept)
        lead_lo, lead_up = np.abs(safe_lo - c_lo), np.abs(safe_up - c_up)
    sides = Sides(np.where(safe_lo > c_lo, sources[:, :m], CROWN), np.where(safe_up < c_up, sources[:, m:], CROWN),
                  np.nan_to_num(lead_lo, nan=np.inf), np.nan_to_num(lead_up, nan=np.inf))
    crossed = lo > up  # two outer bounds of a nonempty image cannot cross; keep the hull if rounding made them
    lo, up = np.where(crossed, np.minimum(lo, up), lo), np.where(crossed, np.maximum(lo, up), up)
    lo_t = torch.as_tensor(lo).reshape(lo.shape[0], *shape).to(like.dtype).to(like.device)
    up_t = torch.as_tensor(up).reshape(up.shape[0], *shape).to(like.dtype).to(like.device)
    if like.lower.dim() == 1:
        lo_t, up_t = lo_t[0], up_t[0]
    return Box(lo_t, up_t, validate=False), sides


def bounds_info(sides: Sides, corrections: np.ndarray, gaps: np.ndarray,
                safe_seconds: float, solve_seconds: float, **extra: Any) -> dict[str, Any]:
    """The ``info["bounds"]`` record of one step: per-side sources ``[B, m]``, largest correction and gap.

    The gap is the solver's own value minus the rigorous bound: for ``lp`` and ``sdp`` the primal objective, for
    ``milp`` HiGHS's dual bound. Non-finite entries are left out of the maxima.
    """
    def top(a: np.ndarray) -> float | None:
        a = np.asarray(a, dtype=np.float64)
        a = a[np.isfinite(a)]
        return float(a.max()) if a.size else None

    return {"lower": sides.lower.tolist(), "upper": sides.upper.tolist(), "lower_lead": sides.lower_lead.tolist(),
            "upper_lead": sides.upper_lead.tolist(), "max_residual_correction": top(corrections),
            "max_gap": top(gaps), "safe_seconds": float(safe_seconds),
            "solve_seconds": float(solve_seconds), **extra}


def _hull_sides(cells: Box, info: dict[str, Any], use_min: bool) -> tuple[list[str], list[float | None]]:
    """Per dimension, the source and lead of the cell attaining the hull's side."""
    side = (cells.lower if use_min else cells.upper).detach().reshape(-1, cells.dim)
    pick = side.argmin(0) if use_min else side.argmax(0)
    key = "lower" if use_min else "upper"
    src = np.asarray(info[key], dtype=object).reshape(side.shape[0], -1)
    lead = np.asarray(info[key + "_lead"], dtype=np.float64).reshape(side.shape[0], -1)
    leads = [float(lead[int(c), i]) for i, c in enumerate(pick)]
    return [str(src[int(c), i]) for i, c in enumerate(pick)], [v if np.isfinite(v) else None for v in leads]


def step_record(result: StepResult, method: str) -> dict[str, Any]:
    """One step's provenance: per dimension the source of each side of the (hull) box and by how much it beat the
    other bound (``None``: the other was not finite), the largest residual correction and gap."""
    info = result.info.get("bounds") if isinstance(result.info, dict) else None
    n = result.box.dim
    if info is None:
        return {"lower": [method] * n, "upper": [method] * n, "max_residual_correction": None, "max_gap": None}
    lower, lower_lead = _hull_sides(result.box, info, True)
    upper, upper_lead = _hull_sides(result.box, info, False)
    return {"lower": lower, "upper": upper, "lower_lead": lower_lead, "upper_lead": upper_lead,
            "max_residual_correction": info.get("max_residual_correction"), "max_gap": info.get("max_gap")}


def check_provenance(claimed: Any, fresh: list[dict[str, Any]], tolerance: float) -> list[str]:
    """Differences between a certificate's recorded provenance and the recomputed one (empty: consistent).

    A certificate without a record (written before records existed) is not compared. A side whose recomputed lead
    is at most ``tolerance`` plus twice the step's residual correction is a tie (the safe bound and CROWN's agree
    to within the solver's noise) and may legitimately flip between the two on another machine or solver build;
    any other difference is reported.
    """
    if claimed is None:
        return []
    if not isinstance(claimed, list) or len(claimed) != len(fresh):
        return [f"bound_provenance: certificate records {len(claimed) if isinstance(claimed, list) else claimed!r} "
                f"step(s), recomputed {len(fresh)}"]
    problems = []
    for t, (old, new) in enumerate(zip(claimed, fresh, strict=True), start=1):
        noise = tolerance + 2.0 * float(new.get("max_residual_correction") or 0.0)
        for key in ("lower", "upper"):
            said = old.get(key) if isinstance(old, dict) else None
            leads = new.get(key + "_lead") or [None] * len(new[key])
            if not isinstance(said, list) or len(said) != len(new[key]):
                problems.append(f"bound_provenance step {t}: {key} sides malformed: {said!r}")
                continue
            for i, (a, b, lead) in enumerate(zip(said, new[key], leads, strict=True)):
                tie = lead is not None and lead <= noise
                if a != b and not tie:
                    problems.append(f"bound_provenance step {t}: {key} side {i} came from {a!r}, recomputed {b!r}")
    return problems


class BoundRecorder(AbstractVerifier):
    """A verifier that delegates to ``inner`` and records each step's provenance (``records``, in call order).

    Pass it wherever a verifier goes (``reach(..., method=recorder)``); its name and capabilities are the inner's.
    """

    def __init__(self, inner: Any) -> None:
        self.inner = inner
        self.name = getattr(inner, "name", type(inner).__name__)  # type: ignore[misc]
        self.capabilities = inner.capabilities  # type: ignore[misc]
        self.records: list[dict[str, Any]] = []

    def accepts(self, loop, box):
        return self.inner.accepts(loop, box)

    def _keep(self, result: StepResult) -> StepResult:
        self.records.append(step_record(result, self.name))
        return result

    def bounds(self, loop, box: Box) -> StepResult:
        return self._keep(self.inner.bounds(loop, box))

    def stepper(self, loop, dtype, device) -> Callable[[Box], StepResult]:
        step = self.inner.stepper(loop, dtype, device)
        return lambda box: self._keep(step(box))

    def __repr__(self) -> str:
        return f"BoundRecorder({self.inner!r})"
