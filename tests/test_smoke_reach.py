"""Reach runs on every preset and its boxes contain sampled trajectories."""

import torch

import reachopt as ro


def test_reach_contains_samples_every_preset(preset_problem):
    name, loop, x0 = preset_problem
    tube = ro.reach(loop, x0, horizon=3, method="crown")
    traj = ro.simulate(loop, x0, 3, 2000, generator=torch.Generator().manual_seed(0), include_corners=True)
    assert len(tube) == 4
    for t, box in enumerate(tube):
        assert box.dtype == torch.float64
        assert bool(box.contains(traj[t], tol=1e-9).all()), f"{name}: trajectory escapes R_{t}"
