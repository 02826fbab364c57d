"""What the verdict logic needs from a problem: simulate it, re-simulate one start accurately, bound it.

[AbstractInstance][reachopt.workflows.arch_comp.instance.AbstractInstance] is that contract. Two kinds implement
it: sampled-data loops (a plant and one controller,
[SampledDataInstance][reachopt.workflows.arch_comp.sampled.SampledDataInstance]) and the VCAS advisory system
([VCASInstance][reachopt.workflows.arch_comp.vcas.VCASInstance]).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from ...errors import ReachoptError
from ...sets import Box
from ...specs.temporal import PropertyCheck, TemporalProperty

__all__ = ["AbstractInstance", "CellTube", "Confirmation", "ReachUnavailableError", "Simulation"]


class ReachUnavailableError(ReachoptError):
    """Sound reachable sets cannot be computed for this problem (the message says why); the verdict is unknown."""


@dataclass
class Simulation:
    """Simulated trajectories (not a bound).

    Attributes:
        samples: states at the sample times ``k h``, ``[K + 1, N, n]``.
        dense_times: times strictly between samples, ``[M]`` (empty for discrete-time problems).
        dense: states at those times, ``[M, N, n]``.
    """

    samples: torch.Tensor
    dense_times: torch.Tensor
    dense: torch.Tensor


@dataclass
class Confirmation:
    """A start state re-simulated accurately, with the property margin of each run.

    Attributes:
        x0: the start state.
        samples: states at the sample times (most accurate run), ``[K + 1, n]``.
        margins: the property margin of each run (for ODE plants, one per integrator tolerance).
        where: ``(time, clause index)`` of the most violated point, for reports.
        method: how it was simulated.
    """

    x0: torch.Tensor
    samples: torch.Tensor
    margins: list[float]
    where: tuple[float, int] | None = None
    method: str = ""


@dataclass
class CellTube:
    """Sound reachable sets from one cell of ``X_0``.

    Attributes:
        boxes: per sample time ``k = 0..K``, ``(lower [P, n], upper [P, n])``: ``P`` boxes covering the states.
        enclosures: per period ``k = 0..K-1``, the same for ``[k h, (k + 1) h]`` (for a sampled-data loop the pieces
            are its substep enclosures, in time order); ``None`` when there are none.
        info: what the reach computation reports (method, times, branches, ...).
    """

    boxes: list[tuple[torch.Tensor, torch.Tensor]]
    enclosures: list[tuple[torch.Tensor, torch.Tensor]] | None
    info: dict[str, Any] = field(default_factory=dict)

    def hull(self, sets: list[tuple[torch.Tensor, torch.Tensor]]) -> list[list[list[float]]]:
        """``[[lower, upper], ...]`` per entry of ``sets`` (the hull of its pieces)."""
        return [[lo.min(0).values.tolist(), hi.max(0).values.tolist()] for lo, hi in sets]


class AbstractInstance:
    """A verification problem: initial set, period, horizon, property, and the three operations below.

    Attributes:
        name: the instance name.
        description: one line.
        initial: ``X_0`` (float64 box).
        period: the sample period ``h`` in seconds.
        steps: the number of periods ``K``.
        prop: the property.
        state_names: names of the state coordinates.
        continuous: whether the plant evolves between samples (enclosures then matter).
        differentiable: whether [simulate][reachopt.workflows.arch_comp.instance.AbstractInstance.simulate] carries
            gradients to ``x0`` (for the gradient search of the falsifier).
        settings: the problem file's ``[falsify]`` / ``[verify]`` tables and defaults.
        plot: the projections to draw, pairs of axis expressions (``"t"`` is time).
        source: the problem file.
        has_controller: whether the problem gives a controller (a problem file for training may leave it out).
    """

    kind = "abstract"
    name: str
    description: str
    initial: Box
    period: float
    steps: int
    prop: TemporalProperty
    state_names: tuple[str, ...]
    continuous: bool = True
    differentiable: bool = False
    settings: dict[str, Any]
    plot: list[tuple[str, str]]
    source: Path | None = None
    has_controller: bool = True

    @property
    def plant_name(self) -> str:
        """The plant's name, for listings."""
        plant = getattr(self, "plant", None)
        return getattr(plant, "name", None) or type(plant).__name__ if plant is not None else self.kind

    @property
    def horizon(self) -> float:
        """``K h`` in seconds."""
        return self.steps * self.period

    def simulate(self, x0: torch.Tensor, substeps: int | None = None) -> Simulation:  # pragma: no cover - abstract
        """Trajectories from start states ``x0 [N, n]`` (fast, for screening; not a bound). ``substeps``: integrator
        steps per period where the instance integrates (fewer for a coarse, cheaper simulation)."""
        raise NotImplementedError

    def confirm(self, x0: torch.Tensor) -> Confirmation:  # pragma: no cover - abstract
        """Re-simulate one start state accurately and measure its property margin."""
        raise NotImplementedError

    def reach_cell(self, cell: Box) -> CellTube:  # pragma: no cover - abstract
        """Sound reachable sets from ``cell``; raises ReachUnavailableError when they cannot be computed."""
        raise NotImplementedError

    def bound_cells(self, cells: list[Box], deadline: float) -> list[tuple[CellTube | None, PropertyCheck | None]]:
        """Sound sets of each cell and the property checked on them; ``(None, None)`` for a cell not bounded before
        ``deadline`` (a ``time.perf_counter()`` value). This default bounds one cell at a time with
        [reach_cell][reachopt.workflows.arch_comp.instance.AbstractInstance.reach_cell]; instances that can bound
        many cells in one computation override it. Raises ReachUnavailableError as ``reach_cell`` does."""
        out: list[tuple[CellTube | None, PropertyCheck | None]] = []
        for cell in cells:
            if time.perf_counter() > deadline:
                out.append((None, None))
                continue
            tube = self.reach_cell(cell)
            out.append((tube, self.prop.check(tube.boxes, tube.enclosures, self.period, self.continuous)))
        return out

    def candidate_starts(self, deadline: float) -> torch.Tensor | None:
        """Extra start states worth trying (e.g. from a worst-case search), or ``None``."""
        return None

    def method_settings(self) -> dict[str, Any]:
        """How this instance simulates, confirms and bounds (recorded in an outcome's ``settings``)."""
        return {}

    def describe(self) -> dict[str, Any]:
        """A JSON-ready summary (for ``list`` and reports)."""
        return {"instance": self.name, "kind": self.kind, "plant": self.plant_name,
                "description": self.description, "state_dim": self.initial.dim, "period": self.period,
                "steps": self.steps, "horizon": self.horizon, "property": self.prop.describe(),
                "initial": self.initial.tolist()}
