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
