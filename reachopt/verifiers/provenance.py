"""Where each side of a solver-based box came from, and the per-step record certificates keep of it.

The ``lp``, ``sdp`` and ``milp`` verifiers bound every side (the lower and upper bound of each output, per cell)
twice: rigorously from the solver's dual point ([reachopt.verifiers.safe_bounds][]) and by CROWN. The box is the
intersection; [`combine_bounds`][reachopt.verifiers.provenance.combine_bounds] names, per side, which of the two it
kept (``SAFE_DUAL``, ``SAFE_BNB``, ``SAFE_BNB_FRONTIER`` or ``CROWN``) and the step's ``info["bounds"]`` carries those
names with the largest residual correction applied and the largest gap to the solver's own value.
[`BoundRecorder`][reachopt.verifiers.provenance.BoundRecorder] wraps any verifier to collect these records over a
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

__all__ = ["CROWN", "SAFE_BNB", "SAFE_BNB_FRONTIER", "SAFE_DUAL", "BoundRecorder", "bounds_info", "combine_bounds"]

SAFE_DUAL = "safe-dual"
"""A weak-duality bound from the solver's dual point, residual and rounding bounded (rigorous)."""
SAFE_BNB = "safe-bnb"
"""MILP: the solver's bound re-proved by a branch and bound whose every leaf has a safe dual bound (rigorous)."""
SAFE_BNB_FRONTIER = "safe-bnb-frontier"
"""MILP: that branch and bound stopped on its node or time limit; the bound is its frontier's (rigorous, looser)."""
CROWN = "crown"
"""CROWN's bound was kept: tighter than the safe bound, or the safe bound could not be established."""


def combine_bounds(values: np.ndarray, sources: np.ndarray, crown_out: tuple, like: Box,
                   shape) -> tuple[Box, np.ndarray, np.ndarray]:
    """Box from rigorous minima ``values [B, 2m]`` (rows ``+e_i`` then ``-e_i``) intersected with CROWN's box.

    ``sources [B, 2m]`` names the rigorous bound of each objective. Returns the box (dtype and device of ``like``)
    and the source of each lower and upper side, ``[B, m]`` each (``CROWN`` where CROWN's side was kept).
    """
    m = values.shape[1] // 2
    safe_lo, safe_up = values[:, :m], -values[:, m:]
    c_lo, c_up = (t.detach().double().cpu().numpy() for t in crown_out)
    lo, up = np.maximum(safe_lo, c_lo), np.minimum(safe_up, c_up)
    lo_src = np.where(safe_lo > c_lo, sources[:, :m], CROWN)
    up_src = np.where(safe_up < c_up, sources[:, m:], CROWN)
    crossed = lo > up  # two outer bounds of a nonempty image cannot cross; keep the hull if rounding made them
    lo, up = np.where(crossed, np.minimum(lo, up), lo), np.where(crossed, np.maximum(lo, up), up)
    lo_t = torch.as_tensor(lo).reshape(lo.shape[0], *shape).to(like.dtype).to(like.device)
    up_t = torch.as_tensor(up).reshape(up.shape[0], *shape).to(like.dtype).to(like.device)
    if like.lower.dim() == 1:
        lo_t, up_t = lo_t[0], up_t[0]
    return Box(lo_t, up_t, validate=False), lo_src, up_src


def bounds_info(lower: np.ndarray, upper: np.ndarray, corrections: np.ndarray, gaps: np.ndarray,
                safe_seconds: float, solve_seconds: float, **extra: Any) -> dict[str, Any]:
    """The ``info["bounds"]`` record of one step: per-side sources ``[B, m]``, largest correction and gap.

    The gap is the solver's own value minus the rigorous bound: for ``lp`` and ``sdp`` the primal objective, for
    ``milp`` HiGHS's dual bound. Non-finite entries are left out of the maxima.
    """
    def top(a: np.ndarray) -> float | None:
        a = np.asarray(a, dtype=np.float64)
        a = a[np.isfinite(a)]
        return float(a.max()) if a.size else None

    return {"lower": lower.tolist(), "upper": upper.tolist(), "max_residual_correction": top(corrections),
            "max_gap": top(gaps), "safe_seconds": float(safe_seconds),
            "solve_seconds": float(solve_seconds), **extra}


def _hull_sources(cells: Box, src: list, use_min: bool) -> list[str]:
    """Per dimension, the source of the cell attaining the hull's side."""
    side = (cells.lower if use_min else cells.upper).detach().reshape(-1, cells.dim)
    pick = side.argmin(0) if use_min else side.argmax(0)
    flat = np.asarray(src, dtype=object).reshape(side.shape[0], -1)
    return [str(flat[int(c), i]) for i, c in enumerate(pick)]


def step_record(result: StepResult, method: str) -> dict[str, Any]:
    """One step's provenance: the source of each side of the (hull) box, the largest correction and gap."""
    info = result.info.get("bounds") if isinstance(result.info, dict) else None
    n = result.box.dim
    if info is None:
        return {"lower": [method] * n, "upper": [method] * n, "max_residual_correction": None, "max_gap": None}
    return {"lower": _hull_sources(result.box, info["lower"], True),
            "upper": _hull_sources(result.box, info["upper"], False),
            "max_residual_correction": info.get("max_residual_correction"),
            "max_gap": info.get("max_gap")}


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
