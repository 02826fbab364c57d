"""Falsification: look for a start state in ``X_0`` whose trajectory violates the property, and confirm it.

Three searches, cheapest first:

1. **Screening**: simulate the corners of ``X_0`` (all of them up to 12 non-degenerate coordinates, else a random
   256), its centre and uniform samples, and score each trajectory by its property margin
   ([TemporalProperty.trajectory_margins][reachopt.specs.temporal.TemporalProperty.trajectory_margins]).
2. **Gradient search** (``intensive``, for instances whose simulation is differentiable): from the best screened
   starts, minimise the margin over ``X_0`` with Adam through the simulation (torch autograd).
3. **Worst-case search** (``intensive``): start states from the CasADi/IPOPT search where the instance offers it
   ([candidate_starts][reachopt.workflows.arch_comp.instance.AbstractInstance.candidate_starts]).

A candidate counts only after [confirm][reachopt.workflows.arch_comp.instance.AbstractInstance.confirm]
re-simulates it accurately (scipy ``solve_ivp`` at two tolerances for ODE plants) and every run violates the
property by more than ``tolerance``: that is when FALSIFIED is reported.
"""

from __future__ import annotations

import itertools
import time
from dataclasses import dataclass, field
from typing import Any

import torch

from .instance import AbstractInstance, Confirmation

__all__ = ["FalsificationResult", "falsify", "screen_starts"]

TOLERANCE = 1e-6
"""A confirmed run must violate the property by more than this margin."""
_CHUNK = 512


@dataclass
class FalsificationResult:
    """What a falsification search found.

    Attributes:
        counterexample: the confirmed violating start, or ``None``.
        best_margin: the smallest property margin seen (negative: a violation, maybe unconfirmed).
        simulations: trajectories simulated.
        confirmations: accurate re-simulations run.
        seconds: time spent.
        searches: which searches ran.
    """

    counterexample: Confirmation | None = None
    best_margin: float = float("inf")
    simulations: int = 0
    confirmations: int = 0
    seconds: float = 0.0
    searches: list[str] = field(default_factory=list)

    def merge(self, other: FalsificationResult) -> FalsificationResult:
        """The two searches together (the later counterexample wins if both found one)."""
        return FalsificationResult(other.counterexample or self.counterexample,
                                   min(self.best_margin, other.best_margin), self.simulations + other.simulations,
                                   self.confirmations + other.confirmations, self.seconds + other.seconds,
                                   self.searches + other.searches)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready summary."""
        return {"best_margin": self.best_margin, "simulations": self.simulations,
                "confirmations": self.confirmations, "seconds": self.seconds, "searches": self.searches}


def screen_starts(instance: AbstractInstance, samples: int, seed: int) -> torch.Tensor:
    """Corners of ``X_0`` (over its non-degenerate coordinates), its centre, and ``samples`` uniform points."""
    box = instance.initial
    lo, hi = box.lower.to(torch.float64), box.upper.to(torch.float64)
    free = [i for i in range(box.dim) if hi[i] > lo[i]]
    gen = torch.Generator().manual_seed(seed)
    if len(free) <= 12:
        patterns = torch.tensor(list(itertools.product((0.0, 1.0), repeat=len(free))), dtype=torch.float64)
    else:
        patterns = torch.randint(0, 2, (256, len(free)), generator=gen).to(torch.float64)
    corners = lo.repeat(patterns.shape[0], 1)
    if free:
        corners[:, free] = lo[free] + patterns * (hi[free] - lo[free])
    uniform = lo + torch.rand(int(samples), box.dim, generator=gen, dtype=torch.float64) * (hi - lo)
    return torch.cat([box.center.to(torch.float64).reshape(1, -1), corners, uniform])


def _margins(instance: AbstractInstance, x0: torch.Tensor, deadline: float = float("inf")) -> torch.Tensor:
    """Margins of the starts ``x0``, chunk by chunk; stops after the chunk that passes ``deadline`` (so the result
    may cover only a prefix of ``x0``, never less than one chunk)."""
    out = []
    with torch.no_grad():
        for chunk in x0.split(_CHUNK):
            sim = instance.simulate(chunk)
            out.append(instance.prop.trajectory_margins(sim.samples, instance.period, sim.dense_times, sim.dense))
            if time.perf_counter() > deadline:
                break
    return torch.cat(out)


def _confirm_best(instance: AbstractInstance, x0: torch.Tensor, margins: torch.Tensor, top: int, tolerance: float,
                  result: FalsificationResult, deadline: float) -> None:
    """Confirm up to ``top`` candidates with a negative screened margin, best first."""
    order = torch.argsort(margins)
    for idx in order[:top].tolist():
        if not float(margins[idx]) < 0 or time.perf_counter() > deadline:
            return
        conf = instance.confirm(_clip(instance, x0[idx]))
        result.confirmations += 1
        if all(m < -tolerance for m in conf.margins):  # NaN never passes
            result.counterexample = conf
            return


def _clip(instance: AbstractInstance, x: torch.Tensor) -> torch.Tensor:
    box = instance.initial
    return torch.minimum(torch.maximum(x.detach(), box.lower.to(x)), box.upper.to(x))


def _gradient(instance: AbstractInstance, starts: torch.Tensor, steps: int, deadline: float) -> tuple[torch.Tensor,
                                                                                                       torch.Tensor]:
    """Adam on the margin over ``X_0`` (``x0 = lo + (hi - lo) sigmoid(z)``); the best start of each run."""
    lo, hi = instance.initial.lower.to(torch.float64), instance.initial.upper.to(torch.float64)
    width = (hi - lo).clamp(min=0)
    frac = ((starts - lo) / torch.where(width > 0, width, 1.0)).clamp(1e-4, 1 - 1e-4)
    z = torch.logit(frac).detach().requires_grad_(True)
    opt = torch.optim.Adam([z], lr=0.1)
    best_x, best_m = starts.clone(), torch.full((starts.shape[0],), float("inf"), dtype=torch.float64)
    for _ in range(int(steps)):
        if time.perf_counter() > deadline:
            break
        x0 = lo + width * torch.sigmoid(z)
        sim = instance.simulate(x0)
        m = instance.prop.trajectory_margins(sim.samples, instance.period, sim.dense_times, sim.dense)
        better = m.detach() < best_m
        best_m = torch.where(better, m.detach(), best_m)
        best_x = torch.where(better.unsqueeze(1), x0.detach(), best_x)
        opt.zero_grad()
        m.sum().backward()
        opt.step()
    return best_x, best_m


def falsify(instance: AbstractInstance, deadline: float, intensive: bool = False,
            tolerance: float = TOLERANCE) -> FalsificationResult:
    """Search for a confirmed counterexample until ``deadline`` (a ``time.perf_counter()`` value).

    The ``[falsify]`` settings of the problem apply: ``samples`` (default 1000; 4000 when ``intensive``),
    ``seed``, ``starts`` (gradient runs, default 4), ``gradient_steps`` (default 60).
    """
    cfg = instance.settings.get("falsify", {})
    start = time.perf_counter()
    result = FalsificationResult()
    seed = int(cfg.get("seed", 0)) + (1 if intensive else 0)
    samples = int(cfg.get("samples", 1000)) * (4 if intensive else 1)
    x0 = screen_starts(instance, samples, seed)
    margins = _margins(instance, x0, deadline)
    x0 = x0[: margins.shape[0]]
    result.simulations += x0.shape[0]
    result.searches.append(f"screening {x0.shape[0]} starts")
    result.best_margin = float(margins.min())
    _confirm_best(instance, x0, margins, 3, tolerance, result, deadline)
    if intensive and result.counterexample is None and instance.differentiable:
        k = min(int(cfg.get("starts", 4)), x0.shape[0])
        best = x0[torch.argsort(margins)[:k]]
        gx, gm = _gradient(instance, best, int(cfg.get("gradient_steps", 60)), deadline)
        result.simulations += k * int(cfg.get("gradient_steps", 60))
        result.searches.append(f"gradient search from {k} starts")
        result.best_margin = min(result.best_margin, float(gm.min()))
        _confirm_best(instance, gx, gm, k, tolerance, result, deadline)
    if intensive and result.counterexample is None:
        extra = instance.candidate_starts(deadline)
        if extra is not None and extra.shape[0]:
            em = _margins(instance, extra, deadline)
            extra = extra[: em.shape[0]]
            result.simulations += extra.shape[0]
            result.searches.append(f"worst-case search (CasADi/IPOPT), {extra.shape[0]} starts")
            result.best_margin = min(result.best_margin, float(em.min()))
            _confirm_best(instance, extra, em, 3, tolerance, result, deadline)
    result.seconds = time.perf_counter() - start
    return result
