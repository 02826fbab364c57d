"""Independent checks of ARCH-COMP outcomes: scipy trajectories against boxes and enclosures, counterexamples."""

from __future__ import annotations

import numpy as np
import torch
from scipy.integrate import solve_ivp

from reachopt.workflows.arch_comp.falsify import screen_starts
from reachopt.workflows.arch_comp.runner import Outcome

TOL = 1e-7


CHUNK = 16
"""Starts integrated together as one stacked system by ``solve_ivp``. Its error control takes the RMS over the
components, so one component's local error may reach ``sqrt(CHUNK * n)`` times the tolerance: with ``rtol = 1e-10``
and at most 16 starts of at most 12 states, about 1.4e-9 relative, far inside :data:`TOL`."""


def scipy_trajectories(inst, x0: torch.Tensor, per_period: int = 12, rtol: float = 1e-10):
    """``(samples [K+1, N, n], times [M], dense [M, N, n])`` with solve_ivp (DOP853), :data:`CHUNK` starts at a time;
    the discrete map (float64) for discrete-time problems."""
    if not getattr(inst, "continuous", False):
        with torch.no_grad():
            sim = inst.simulate(x0)
        return sim.samples.numpy(), np.zeros(0), np.zeros((0, *sim.samples.shape[1:]))
    K, h = inst.steps, inst.period
    frac = np.arange(1, per_period + 1) / (per_period + 1)
    samples, dense = [], []
    starts = x0.numpy().reshape(-1, x0.shape[-1])
    for i in range(0, starts.shape[0], CHUNK):
        x = starts[i : i + CHUNK].copy()
        b, n = x.shape
        xs, ds = [x.copy()], []
        for k in range(K):
            with torch.no_grad():
                u = inst.controller(torch.as_tensor(x))

            def f(_t, y, u=u, b=b, n=n):
                with torch.no_grad():
                    return inst.plant.rhs(torch.as_tensor(y).reshape(b, n), u).reshape(-1).numpy()

            sol = solve_ivp(f, (k * h, (k + 1) * h), x.reshape(-1), method="DOP853", rtol=rtol, atol=rtol,
                            dense_output=True)
            assert sol.success, sol.message
            ds.append(sol.sol(k * h + frac * h).T.reshape(per_period, b, n))
            x = sol.y[:, -1].reshape(b, n).copy()
            xs.append(x.copy())
        samples.append(np.stack(xs))
        dense.append(np.concatenate(ds))
    times = np.concatenate([k * h + frac * h for k in range(K)])
    return np.concatenate(samples, 1), times, np.concatenate(dense, 1)


def _inside_pieces(points: np.ndarray, lo: torch.Tensor, hi: torch.Tensor) -> np.ndarray:
    lo, hi = lo.numpy(), hi.numpy()
    tol = TOL * (1 + np.maximum(np.abs(lo), np.abs(hi)))
    ok = (points[:, None, :] >= lo[None] - tol) & (points[:, None, :] <= hi[None] + tol)
    return ok.all(-1).any(-1)


def assert_contained(outcome: Outcome, starts: int = 100) -> int:
    """Every sampled trajectory (corners, centre and uniform starts of each cell's X_0) lies in a piece of the
    sample-time boxes of its cell and, between samples, of the enclosures; returns the points checked."""
    inst = outcome.instance
    checked = 0
    cells = outcome.verification.cells
    per_cell = max(2, starts // len(cells))
    for cell, tube, _ in cells:
        sub = type(inst).__new__(type(inst))
        sub.__dict__.update(inst.__dict__)
        sub.initial = cell
        x0 = screen_starts(sub, per_cell, seed=3)
        samples, times, dense = scipy_trajectories(inst, x0)
        for k, (lo, hi) in enumerate(tube.boxes):
            assert _inside_pieces(samples[k], lo, hi).all(), f"{inst.name}: a trajectory leaves the box at step {k}"
            checked += samples.shape[1]
        if tube.enclosures is not None and len(times):
            for k, (lo, hi) in enumerate(tube.enclosures):
                sel = (times > k * inst.period) & (times < (k + 1) * inst.period)
                pts = dense[sel].reshape(-1, dense.shape[-1])
                assert _inside_pieces(pts, lo, hi).all(), f"{inst.name}: a trajectory leaves enclosure {k}"
                checked += pts.shape[0]
    return checked


def assert_counterexample(outcome: Outcome) -> float:
    """The counterexample starts in X_0 and, re-simulated here independently, violates the property; the margin."""
    inst = outcome.instance
    cex = outcome.counterexample
    x0 = cex.x0.reshape(1, -1)
    assert bool(inst.initial.contains(x0[0])), "the counterexample starts outside X_0"
    samples, times, dense = scipy_trajectories(inst, x0, per_period=40, rtol=1e-11)
    dt = torch.as_tensor(times) if len(times) else None
    dx = torch.as_tensor(dense) if len(times) else None
    margin = float(inst.prop.trajectory_margins(torch.as_tensor(samples), inst.period, dt, dx)[0])
    assert margin < 0, f"{inst.name}: the counterexample does not violate the property (margin {margin})"
    return margin
