"""Shared by the fast-path tests: a reach problem whose controller biases are non-zero (so every parameter matters)."""

from __future__ import annotations

import torch

import reachopt as ro
from reachopt.workflows.reach_problems import REACH_PROBLEMS


def perturbed_problem(name: str, seed: int, dtype: torch.dtype) -> tuple[ro.ClosedLoop, ro.Box]:
    """The reach problem ``name`` with its controller's biases set to seeded ``0.1 * randn``."""
    loop, x0 = REACH_PROBLEMS[name].build(seed=seed, dtype=dtype)
    with torch.no_grad():
        for p in loop.controller.parameters():
            if p.dim() == 1:
                p.copy_(0.1 * torch.randn(p.shape, generator=torch.Generator().manual_seed(seed), dtype=dtype))
    return loop, x0
