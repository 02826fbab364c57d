"""Ordering of the bound methods, per step, in float64 (tolerance 1e-9).

What is guaranteed, and tested:

* one step from the same input box: alpha-CROWN ⊆ CROWN ⊆ IBP (CROWN intersects with interval bounds
  at every node; alpha-CROWN keeps the best iterate, CROWN's own choice included);
* whole tubes: CROWN's R_t ⊆ IBP's R_t (IBP is monotone in its input box, so the one-step inclusion
  carries over by induction);
* IBP on a partition: the hull of the cells ⊆ the unpartitioned IBP box (monotonicity again).

CROWN and alpha-CROWN are not monotone in the input box (relaxations change with the bounds), so for
them a partitioned tube and the tube of alpha-CROWN need only be sound (tested in test_soundness.py);
here we check that partition cells are bounded in one batched call per step.
"""

from __future__ import annotations

import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import reachopt as ro
from reachopt.engine.registry import get_verifier
from reachopt.workflows.reach_problems import REACH_PROBLEMS

DT = torch.float64
TOL = 1e-9
HORIZON = 4


def assert_inside(inner: ro.Box, outer: ro.Box, label: str) -> None:
    scale = 1.0 + float(torch.maximum(outer.lower.abs(), outer.upper.abs()).detach().max())
    tol = TOL * scale
    lo_bad = (inner.lower.detach() < outer.lower.detach() - tol)
    up_bad = (inner.upper.detach() > outer.upper.detach() + tol)
    if bool(lo_bad.any() or up_bad.any()):
        gap = max(float((outer.lower - inner.lower).detach().max()), float((inner.upper - outer.upper).detach().max()))
        raise AssertionError(f"{label}: inner box exceeds outer by {gap}\n inner {inner}\n outer {outer}")


def one_step(method: str, loop, box: ro.Box, **opts) -> ro.Box:
    return get_verifier(method, **opts).bounds(loop, box).box


_LOOPS: dict[str, tuple] = {}


def _loop(name: str, seed: int):
    if name not in _LOOPS:
        _LOOPS[name] = REACH_PROBLEMS[name].build(seed=0, dtype=DT)
    loop, x0 = _LOOPS[name]
    fresh, _ = REACH_PROBLEMS[name].build(seed=seed, dtype=DT)
    loop.controller.load_state_dict(fresh.controller.state_dict())
    return loop, x0


@pytest.mark.parametrize("name", sorted(REACH_PROBLEMS))
@settings(max_examples=4, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 10_000), scale=st.floats(0.1, 4.0))
def test_one_step_alpha_inside_crown_inside_ibp(name, seed, scale):
    loop, x0 = _loop(name, seed)
    box = ro.Box(x0.center - scale * x0.radius, x0.center + scale * x0.radius)
    crown_tube = ro.reach(loop, box, HORIZON, method="crown")
    for t, start in enumerate(crown_tube[:-1]):
        start = start.detach()
        b_ibp = one_step("ibp", loop, start)
        b_crown = one_step("crown", loop, start)
        b_alpha = one_step("alpha-crown", loop, start, steps=3)
        assert_inside(b_crown, b_ibp, f"{name} t={t}: crown ⊆ ibp")
        assert_inside(b_alpha, b_crown, f"{name} t={t}: alpha-crown ⊆ crown")
        assert torch.allclose(b_crown.lower, crown_tube[t + 1].lower) and torch.allclose(
            b_crown.upper, crown_tube[t + 1].upper)


@pytest.mark.parametrize("name", sorted(REACH_PROBLEMS))
def test_tube_crown_inside_ibp(name):
    loop, x0 = _loop(name, 11)
    ibp = ro.reach(loop, x0, HORIZON, method="ibp")
    crown = ro.reach(loop, x0, HORIZON, method="crown")
    for t in range(HORIZON + 1):
        assert_inside(crown[t], ibp[t], f"{name} R_{t}: crown ⊆ ibp")


def test_crown_strictly_tighter_somewhere():
    """On the paper's unicycle, CROWN is strictly tighter than IBP after a few steps (not a no-op)."""
    loop, x0 = _loop("unicycle", 0)
    ibp = ro.reach(loop, x0, 3, method="ibp")
    crown = ro.reach(loop, x0, 3, method="crown")
    assert float(crown[3].width.detach().sum()) < float(ibp[3].width.detach().sum()) * (1 - 1e-6)


@pytest.mark.parametrize("name", ["unicycle", "double_integrator", "van_der_pol", "pendulum"])
def test_ibp_partition_hull_inside_unpartitioned(name):
    loop, x0 = _loop(name, 4)
    whole = ro.reach(loop, x0, HORIZON, method="ibp")
    parts = ro.reach(loop, x0, HORIZON, method="ibp", partition=[3] * loop.state_dim)
    for t in range(HORIZON + 1):
        assert_inside(parts[t], whole[t], f"{name} R_{t}: ibp partition hull ⊆ ibp")
        assert_inside(parts.cells[t].hull(), parts[t], f"{name} R_{t}: cells inside hull")


@pytest.mark.parametrize("method, target", [("ibp", "ibp_bounds"), ("crown", "crown_bounds"),
                                            ("alpha-crown", "alpha_crown_bounds")])
def test_partition_cells_bounded_in_one_batched_call(monkeypatch, method, target):
    import reachopt.verifiers.core as core

    loop, x0 = _loop("unicycle", 1)
    real = getattr(core, target)
    batches = []

    def spy(graph, lower, upper, *args, **kwargs):
        batches.append(lower.shape[0])
        return real(graph, lower, upper, *args, **kwargs)

    monkeypatch.setattr(core, target, spy)
    opts = {"steps": 1} if method == "alpha-crown" else {"fast": False} if method == "crown" else {}
    tube = ro.reach(loop, x0, 3, method=method, partition=(2, 3, 2), **opts)  # crown: its reference path
    assert batches == [12, 12, 12]
    assert all(c.lower.shape == (12, 3) for c in tube.cells)
    assert len(tube.cells) == 4 and torch.equal(tube.cells[0].lower, x0.split((2, 3, 2)).lower)
