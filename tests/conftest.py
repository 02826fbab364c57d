"""Shared fixtures: small closed loops over every preset system."""

from __future__ import annotations

import pytest
import torch

import reachopt as ro
from reachopt.workflows.reach_problems import REACH_PROBLEMS


@pytest.fixture(params=sorted(REACH_PROBLEMS))
def preset_problem(request):
    """(name, loop, X_0) for every preset, float64, fixed-seed glorot policy."""
    loop, x0 = REACH_PROBLEMS[request.param].build(seed=3, dtype=torch.float64)
    return request.param, loop, x0


@pytest.fixture
def unicycle_loop():
    """The paper's unicycle with a small random policy (float64)."""
    torch.manual_seed(0)
    policy = ro.policies.MLP(3, [16, 32, 16], 2, init="glorot").double()
    return ro.ClosedLoop(ro.systems.Unicycle(), policy)


@pytest.fixture
def round_to_nearest():
    """Float64 bounds without outward rounding (for tests that compare two implementations' arithmetic bit for bit;
    the rounding itself is tested in ``test_exact_arithmetic.py``)."""
    from reachopt.primitives.rounding import outward_rounding

    with outward_rounding(False):
        yield
