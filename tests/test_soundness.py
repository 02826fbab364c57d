"""Soundness: no sampled true trajectory leaves a reachable-set box (float64, >= 10^4 samples + corners).

Boxes, widths and policy weights are drawn by hypothesis; the example counts are small to keep the
suite fast, while every example checks 10^4 trajectories plus all corners at every step.
"""

from __future__ import annotations

import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from torch import nn

import reachopt as ro
from reachopt.workflows.reach_problems import REACH_PROBLEMS

DT = torch.float64
N_SAMPLES = 10_000
HORIZON = 3
METHODS = {"ibp": {}, "crown": {}, "alpha-crown": {"steps": 2}}
SETTINGS = settings(max_examples=5, deadline=None, derandomize=True,
                    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])


def tol_of(box: ro.Box) -> float:
    """Absolute tolerance stated for float64 containment: 1e-9 relative to the box magnitude."""
    return 1e-9 * (1.0 + float(torch.maximum(box.lower.abs(), box.upper.abs()).max().detach()))


def assert_tube_contains(tube, traj: torch.Tensor, label: str) -> None:
    assert len(tube) == traj.shape[0]
    for t, box in enumerate(tube):
        assert box.dtype == DT
        assert bool(torch.isfinite(box.lower).all() and torch.isfinite(box.upper).all()), f"{label}: R_{t} not finite"
        inside = box.detach().contains(traj[t], tol=tol_of(box))
        if not bool(inside.all()):
            i = int((~inside).nonzero()[0])
            raise AssertionError(f"{label}: trajectory {i} escapes R_{t}: {traj[t, i].tolist()} not in {box}")


def scaled_box(x0: ro.Box, shift: list[float], scale: float) -> ro.Box:
    """A box around X_0's centre moved by ``shift`` (in widths) and scaled by ``scale``."""
    c = x0.center + torch.tensor(shift, dtype=DT) * x0.width
    r = x0.radius * scale
    return ro.Box(c - r, c + r)


def scale_weights(loop: ro.ClosedLoop, factor: float) -> None:
    with torch.no_grad():
        for p in loop.controller.parameters():
            p.mul_(factor)


def _check_all_methods(loop, box, seed, label, partition=None):
    traj = ro.simulate(loop, box, HORIZON, N_SAMPLES, generator=torch.Generator().manual_seed(seed),
                       include_corners=True)
    assert traj.shape[1] == N_SAMPLES + 2 ** loop.state_dim
    for method, opts in METHODS.items():
        tube = ro.reach(loop, box, HORIZON, method=method, partition=partition, **opts)
        assert_tube_contains(tube, traj, f"{label} {method} partition={partition}")
        if partition is not None:
            for t, cells in enumerate(tube.cells):
                hull = cells.hull()
                assert torch.allclose(hull.lower, tube[t].lower) and torch.allclose(hull.upper, tube[t].upper)


_LOOPS: dict[str, tuple[ro.ClosedLoop, ro.Box]] = {}


def _cached_loop(name: str) -> tuple[ro.ClosedLoop, ro.Box]:
    """One captured loop per preset, reused across examples (new weights are loaded into it)."""
    if name not in _LOOPS:
        _LOOPS[name] = REACH_PROBLEMS[name].build(seed=0, dtype=DT)
    return _LOOPS[name]


@pytest.mark.parametrize("name", sorted(REACH_PROBLEMS))
@SETTINGS
@given(seed=st.integers(0, 10_000), scale=st.floats(0.05, 3.0), factor=st.floats(0.3, 2.5),
       shift=st.lists(st.floats(-1.0, 1.0), min_size=6, max_size=6))
def test_presets_sound(name, seed, scale, factor, shift):
    loop, x0 = _cached_loop(name)
    fresh, _ = REACH_PROBLEMS[name].build(seed=seed, dtype=DT)
    loop.controller.load_state_dict(fresh.controller.state_dict())  # the captured graph reads them live
    scale_weights(loop, factor)
    box = scaled_box(x0, shift[: loop.state_dim], scale)
    _check_all_methods(loop, box, seed, f"{name} seed={seed}")


@pytest.mark.parametrize("name", sorted(REACH_PROBLEMS))
def test_presets_sound_with_partition(name):
    loop, x0 = REACH_PROBLEMS[name].build(seed=5, dtype=DT)
    cells = [2] * loop.state_dim if loop.state_dim <= 3 else [2, 1, 1, 2, 1, 1]
    _check_all_methods(loop, x0, 1, name, partition=cells)


_ACTS = {"relu": nn.ReLU, "tanh": nn.Tanh, "sigmoid": nn.Sigmoid, "hardtanh": nn.Hardtanh,
         "leaky": lambda: nn.LeakyReLU(0.1)}
_SYSTEMS = {
    "unicycle": ro.systems.Unicycle,
    "unicycle_notebook": ro.systems.Unicycle.notebook,
    "quadrotor_limited": lambda: ro.systems.Quadrotor6D(accel_limit=5.0),
    "double_integrator_limited": lambda: ro.systems.DoubleIntegrator(control_limits=(-1.0, 1.0)),
    "pendulum": lambda: ro.systems.Pendulum(damping=0.1, torque_limits=(-1.0, 1.0)),
    "van_der_pol": ro.systems.VanDerPol,
}


@settings(SETTINGS, max_examples=12)
@given(system=st.sampled_from(sorted(_SYSTEMS)), act=st.sampled_from(sorted(_ACTS)),
       hidden=st.lists(st.integers(2, 12), min_size=1, max_size=3), seed=st.integers(0, 10_000),
       width=st.floats(1e-3, 2.0), wscale=st.floats(0.2, 3.0), clamp_out=st.booleans())
def test_random_networks_sound(system, act, hidden, seed, width, wscale, clamp_out):
    sysm = _SYSTEMS[system]()
    n, m = sysm.state_dim, sysm.control_dim
    gen = torch.Generator().manual_seed(seed)
    sizes = [n, *hidden, m]
    layers: list[nn.Module] = []
    for i in range(len(sizes) - 1):
        lin = nn.Linear(sizes[i], sizes[i + 1])
        with torch.no_grad():
            lin.weight.copy_(wscale * torch.randn(lin.weight.shape, generator=gen) / sizes[i] ** 0.5)
            lin.bias.copy_(0.5 * torch.randn(lin.bias.shape, generator=gen))
        layers.append(lin)
        if i < len(sizes) - 2:
            layers.append(_ACTS[act]())
    if clamp_out:
        layers.append(ro.policies.Clamp(-1.5, 1.5))
    loop = ro.ClosedLoop(sysm, nn.Sequential(*layers)).to(DT)
    center = torch.randn(n, generator=gen, dtype=DT)
    radius = width * torch.rand(n, generator=gen, dtype=DT) + 1e-6
    box = ro.Box(center - radius, center + radius)
    _check_all_methods(loop, box, seed, f"{system}/{act}/{hidden} seed={seed}")


def test_degenerate_initial_box_sound():
    """A point X_0 (lower == upper): boxes contain the single true trajectory."""
    loop, x0 = REACH_PROBLEMS["unicycle"].build(seed=0, dtype=DT)
    point = ro.Box(x0.center, x0.center.clone())
    x = x0.center[None]
    traj = [x]
    with torch.no_grad():
        for _ in range(HORIZON):
            x = loop(x)
            traj.append(x)
    traj = torch.stack(traj)
    for method, opts in METHODS.items():
        tube = ro.reach(loop, point, HORIZON, method=method, **opts)
        assert_tube_contains(tube, traj, f"point {method}")
        # exact up to round-off for a point input
        assert float(tube[-1].width.detach().max()) < 1e-8


def test_simulate_shapes_and_seed():
    loop, x0 = REACH_PROBLEMS["van_der_pol"].build(seed=0, dtype=DT)
    a = ro.simulate(loop, x0, 4, 100, generator=torch.Generator().manual_seed(3))
    b = ro.simulate(loop, x0, 4, 100, generator=torch.Generator().manual_seed(3), include_corners=True)
    assert a.shape == (5, 100, 2) and b.shape == (5, 104, 2)
    assert torch.equal(a, b[:, :100])
    assert bool(x0.contains(a[0]).all())
    with torch.no_grad():
        assert torch.allclose(a[1], loop(a[0]))
