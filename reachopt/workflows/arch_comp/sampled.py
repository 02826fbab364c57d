"""Sampled-data loops: a plant (continuous-time ODE or discrete-time map) and one state-feedback controller.

Simulation for screening uses classical Runge-Kutta with held controls (batched torch, differentiable in the start
states); confirmation re-simulates one start with scipy's ``solve_ivp`` (DOP853) at two tolerances; reachable sets
come from the tube loop of [reachopt.engine][] through its public contract: ``reach(loop, X_0, K, method=...)``
returns boxes ``tube[k]`` at the sample times and, for continuous-time plants, ``tube.enclosures[k]`` over each
period. Where the bound methods cannot capture the loop (a continuous-time plant before validated integration is
available, an operation without a primitive),
[reach_cell][reachopt.workflows.arch_comp.sampled.SampledDataInstance.reach_cell] raises
[ReachUnavailableError][reachopt.workflows.arch_comp.instance.ReachUnavailableError] with the reason.
"""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np
import torch
from torch import nn

from ...engine.chains import make_chain
from ...engine.registry import get_verifier
from ...engine.tube import reach
from ...errors import ConfigError, ReachoptError, UnsupportedOperationError, VerifierRejectedError
from ...graph.closed_loop import ClosedLoop
from ...sets import Box
from ...specs.temporal import PropertyCheck
from ...systems.base import ODESystem, System
from .batch import BatchRun, StepChecks, bound_batch
from .instance import AbstractInstance, CellTube, Confirmation, ReachUnavailableError, Simulation

__all__ = ["SampledDataInstance"]

CONFIRM_TOLERANCES = (1e-10, 1e-12)
"""Relative and absolute tolerances of the two confirming ``solve_ivp`` runs."""
DENSE_PER_PERIOD = 32
"""Times per period (strictly inside it) at which confirmation checks continuous clauses."""
BATCH = 256
"""Cells of ``X_0`` bounded together in one computation (``[verify] batch`` overrides it)."""


def set_options(verify: dict[str, Any]) -> dict[str, Any]:
    """The set representation keys of a ``[verify]`` table (``sets``, ``order``, ``symbols``) as chain options."""
    return {k: verify[k] for k in ("sets", "order", "symbols") if k in verify}


def default_substeps(period: float) -> int:
    """Runge-Kutta steps per period for screening: steps of at most 0.025 s, 4 to 200 of them (screening only
    proposes candidates; every counterexample is confirmed by ``solve_ivp`` at tight tolerances)."""
    return int(min(200, max(4, math.ceil(period / 0.025 - 1e-9))))


class SampledDataInstance(AbstractInstance):
    """A plant driven by one controller; see the module docstring.

    Args:
        name, description: for reports.
        plant: an [ODESystem][reachopt.systems.base.ODESystem] (its ``period`` is overridden by ``period``) or a
            discrete-time [System][reachopt.systems.base.System].
        controller: state -> control (float64 module).
        initial, period, steps, prop: the problem.
        settings: ``{"falsify": {...}, "verify": {...}}`` (see [reachopt.workflows.arch_comp.problem][]).
        plot: projections to draw.
    """

    kind = "sampled-data"

    def __init__(self, name: str, description: str, plant: System, controller: nn.Module, initial: Box,
                 period: float, steps: int, prop, settings: dict[str, Any], plot: list[tuple[str, str]]) -> None:
        self.name, self.description = name, description
        self.plant, self.controller = plant.double(), controller.double()
        self.continuous = isinstance(plant, ODESystem)
        integration = settings.get("verify", {}).get("integration")
        if self.continuous:
            self.plant.period = float(period)
            if integration is not None:
                self.plant.integration = integration
        elif integration is not None:
            raise ConfigError("[verify] integration applies to continuous-time plants only (this plant is a "
                              "discrete-time map)")
        self.loop = ClosedLoop(self.plant, self.controller).double()
        self.initial, self.period, self.steps, self.prop = initial, float(period), int(steps), prop
        self.settings, self.plot = settings, plot
        names = tuple(getattr(plant, "state_names", ()) or ())
        self.state_names = names if len(names) == initial.dim else tuple(f"x{i + 1}" for i in range(initial.dim))
        self.differentiable = True
        self.substeps = int(settings.get("falsify", {}).get("substeps") or default_substeps(self.period))
        self._checks: StepChecks | None = None

    def method_settings(self) -> dict[str, Any]:
        """Screening substeps, confirmation integrator and tolerances, the bound method."""
        verify = self.settings.get("verify", {})
        out = {"continuous_time": self.continuous, "screening": f"RK4, {self.substeps} substeps per period",
               "confirmation": "solve_ivp DOP853" if self.continuous else "discrete map, float64",
               "confirmation_tolerances": list(CONFIRM_TOLERANCES) if self.continuous else [],
               "reach_method": verify.get("method", "crown"), "reach_options": dict(verify.get("options", {})),
               "batch": int(verify.get("batch", BATCH)), "sets": verify.get("sets", "box")}
        if verify.get("sets") == "taylor":
            out["taylor"] = {"order": int(verify.get("order", 2)),
                             "symbols": int(verify.get("symbols", 2 * self.initial.dim))}
        if self.continuous:
            s = self.plant.integration
            out["integration"] = {"order": s.order, "substeps": s.substeps, "graph_degree": s.degree,
                                  "picard_iterations": s.picard_iterations, "picard_splits": s.picard_splits}
        return out

    # ------------------------------------------------------------- simulation
    def _rk4(self, x: torch.Tensor, u: torch.Tensor, h: float) -> torch.Tensor:
        f = self.plant.rhs
        k1 = f(x, u)
        k2 = f(x + h / 2 * k1, u)
        k3 = f(x + h / 2 * k2, u)
        k4 = f(x + h * k3, u)
        return x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)

    def simulate(self, x0: torch.Tensor, substeps: int | None = None) -> Simulation:
        """Trajectories of start states ``x0 [N, n]``: RK4 with held controls (``substeps`` per period, default the
        screening setting), or the discrete map; differentiable in ``x0``."""
        x = x0.to(torch.float64)
        samples, dense, times = [x], [], []
        count = int(substeps or self.substeps)
        h = self.period / count
        for k in range(self.steps):
            if not self.continuous:
                x = self.loop(x)
            else:
                u = self.controller(x)
                for s in range(count):
                    x = self._rk4(x, u, h)
                    if s < count - 1:
                        dense.append(x)
                        times.append(k * self.period + (s + 1) * h)
            samples.append(x)
        n = x0.shape[-1]
        dense_t = torch.tensor(times, dtype=torch.float64)
        stacked = torch.stack(dense) if dense else x0.new_zeros((0, x0.shape[0], n), dtype=torch.float64)
        return Simulation(torch.stack(samples), dense_t, stacked)

    # ----------------------------------------------------------- confirmation
    def _scipy_run(self, x0: np.ndarray, tol: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(samples [K+1, n], dense times [M], dense states [M, n])`` from ``solve_ivp`` (DOP853)."""
        from scipy.integrate import solve_ivp

        x, samples, dts, dxs = x0.copy(), [x0.copy()], [], []
        frac = (np.arange(1, DENSE_PER_PERIOD + 1) / (DENSE_PER_PERIOD + 1))
        for k in range(self.steps):
            with torch.no_grad():
                u = self.controller(torch.as_tensor(x, dtype=torch.float64).reshape(1, -1))

            def f(_t, y, u=u):
                with torch.no_grad():
                    return self.plant.rhs(torch.as_tensor(y, dtype=torch.float64).reshape(1, -1), u)[0].numpy()

            t0, t1 = k * self.period, (k + 1) * self.period
            sol = solve_ivp(f, (t0, t1), x, method="DOP853", rtol=tol, atol=tol, dense_output=True)
            if not sol.success or not np.all(np.isfinite(sol.y[:, -1])):
                raise ReachoptError(f"solve_ivp failed in period {k}: {sol.message}")
            ts = t0 + frac * self.period
            dts.append(ts)
            dxs.append(sol.sol(ts).T)
            x = sol.y[:, -1].copy()
            samples.append(x.copy())
        return np.stack(samples), np.concatenate(dts), np.concatenate(dxs)

    def confirm(self, x0: torch.Tensor) -> Confirmation:
        """Re-simulate ``x0``: the discrete map in float64, or ``solve_ivp`` at each of
        [CONFIRM_TOLERANCES][reachopt.workflows.arch_comp.sampled.CONFIRM_TOLERANCES]; one margin per run."""
        x0 = x0.detach().to(torch.float64).reshape(-1)
        if not self.continuous:
            with torch.no_grad():
                sim = self.simulate(x0.reshape(1, -1))
            m, t, c = self.prop.worst_point(sim.samples, self.period)
            return Confirmation(x0, sim.samples[:, 0], [m], (t, c), "discrete map, float64")
        margins, where, samples = [], None, None
        for tol in CONFIRM_TOLERANCES:
            s, dt, dx = self._scipy_run(x0.numpy(), tol)
            st = torch.as_tensor(s).unsqueeze(1)
            m, t, c = self.prop.worst_point(st, self.period, torch.as_tensor(dt), torch.as_tensor(dx).unsqueeze(1))
            margins.append(m)
            where, samples = (t, c), st[:, 0]
        tols = ", ".join(f"{t:g}" for t in CONFIRM_TOLERANCES)
        return Confirmation(x0, samples, margins, where, f"scipy solve_ivp DOP853, rtol = atol in {{{tols}}}")

    # ----------------------------------------------------------- reachability
    def reach_cell(self, cell: Box) -> CellTube:
        """Sound boxes (and enclosures) from ``cell`` with the ``[verify]`` method (default CROWN)."""
        verify = self.settings.get("verify", {})
        method, options = verify.get("method", "crown"), dict(verify.get("options", {}))
        start = time.perf_counter()
        try:
            tube = reach(self.loop, cell.to(torch.float64), self.steps, method=method, rigorous=True,
                         unroll=int(verify.get("unroll", 1)),
                         unroll_intermediate=str(verify.get("intermediate", "step")), **set_options(verify),
                         **options)
        except UnsupportedOperationError as exc:
            raise ReachUnavailableError(f"sound reachability is not available for this loop: {exc}") from exc
        boxes = [(b.lower.detach().reshape(1, -1), b.upper.detach().reshape(1, -1)) for b in tube]
        enclosures = getattr(tube, "enclosures", None) if self.continuous else None
        if enclosures is not None:
            enclosures = [(b.lower.detach().reshape(1, -1), b.upper.detach().reshape(1, -1)) for b in enclosures]
        info = {"method": getattr(tube, "method", str(method)), "seconds": time.perf_counter() - start}
        return CellTube(boxes, enclosures, info)

    def bound_cells(self, cells: list[Box], deadline: float) -> list[tuple[CellTube | None, PropertyCheck | None]]:
        """Sound sets of the cells, ``[verify] batch`` of them per bound computation, with the property checked
        after every period and failing cells dropped early ([reachopt.workflows.arch_comp.batch][])."""
        verify = self.settings.get("verify", {})
        method, options = verify.get("method", "crown"), dict(verify.get("options", {}))
        size = max(1, int(verify.get("batch", BATCH)))
        if self._checks is None:
            self._checks = StepChecks(self.prop, self.period, self.steps, self.continuous)
        out: list[tuple[CellTube | None, PropertyCheck | None]] = []
        try:
            chain, enclosures = self._chain(method, options, int(verify.get("unroll", 1)),
                                            str(verify.get("intermediate", "step")))
            for i in range(0, len(cells), size):
                chunk = cells[i : i + size]
                batch = Box(torch.stack([c.lower for c in chunk]).to(torch.float64),
                            torch.stack([c.upper for c in chunk]).to(torch.float64), validate=False)
                run = bound_batch(chain, batch, self.steps, enclosures, self._checks, deadline)
                out += _cell_results(run, str(method))
        except UnsupportedOperationError as exc:
            raise ReachUnavailableError(f"sound reachability is not available for this loop: {exc}") from exc
        return out

    def _chain(self, method: Any, options: dict[str, Any], unroll: int, intermediate: str):
        """``(chain, enclosures)``: the bound computation of ``[verify]`` ([reachopt.engine.chains][]), rounded
        outward."""
        probe = Box(self.initial.lower.to(torch.float64), self.initial.upper.to(torch.float64))
        chain = make_chain(get_verifier(method, rigorous=True, **options), self.loop, probe, unroll, intermediate,
                           **set_options(self.settings.get("verify", {})))
        return chain, chain.enclosures

    def candidate_starts(self, deadline: float) -> torch.Tensor | None:
        """Start states reaching each coordinate's extremes at each step, from the CasADi/IPOPT worst-case search
        ([reachopt.verifiers.nlp][]); only for discrete-time plants (it searches through the captured one-step
        graph), and only for small problems."""
        if self.continuous or self.initial.dim * self.steps > 400 or time.perf_counter() > deadline:
            return None
        from ...verifiers.nlp import worst_case

        try:
            res = worst_case(self.loop, self.initial, self.steps, starts=2, seed_samples=64)
        except (UnsupportedOperationError, VerifierRejectedError, ImportError):
            return None
        return torch.cat([torch.cat(res.argmin), torch.cat(res.argmax)]).to(torch.float64)


def _cell_results(run: BatchRun, method: str) -> list[tuple[CellTube | None, PropertyCheck | None]]:
    """Per cell of a batch run: its sets (``None`` where it failed) and its property check."""
    out: list[tuple[CellTube | None, PropertyCheck | None]] = []
    share = run.seconds / max(1, len(run.failures))
    for c, (failure, bounded) in enumerate(zip(run.failures, run.bounded, strict=True)):
        margin = float(run.margin[c])
        if not bounded:
            out.append((None, None))
        elif failure is not None:
            out.append((None, PropertyCheck(False, margin, [failure])))
        else:
            boxes = [(lo[c : c + 1], hi[c : c + 1]) for lo, hi in run.boxes]
            encs = None if run.enclosures is None else [(lo[c], hi[c]) for lo, hi in run.enclosures]
            info = {"method": method, "seconds": share, "batch": len(run.failures)}
            out.append((CellTube(boxes, encs, info), PropertyCheck(True, margin, [])))
    return out
