"""Continuous-time plants under sample-and-hold control: validated integration is sound.

Reference trajectories come from scipy's ``solve_ivp`` (DOP853, rtol 1e-10) from >= 10^3 sampled initial states plus
every corner of ``X_0``; each is checked at the sample times against ``tube[k]`` and at 21 times per period against
``tube.enclosures[k]`` and against the substep enclosure of its substep. The tolerance ``1e-9 (1 + |x|)`` covers the
reference integrator's own error. Plants: every continuous-time preset registered in ``reachopt.systems.PRESETS``
(so presets added later are tested automatically) and plants written here (TORA, Van der Pol, a pendulum with a
state-dependent division, a plant using tanh, sigmoid, exp, tan and a reciprocal). Controllers: random MLPs, tanh
and ReLU.
"""

from __future__ import annotations

import pytest
import torch

import reachopt as ro
from reachopt.errors import DomainError, IntegrationError
from reachopt.integration.reference import reference_trajectories
from reachopt.systems import PRESETS, ODESystem, TaylorIntegration

DT = torch.float64
N_SAMPLES = 1000


# ----------------------------------------------------------------------------- plants written here
def tora(x, u):
    return torch.stack([x[:, 1], -x[:, 0] + 0.1 * torch.sin(x[:, 2]), x[:, 3], u[:, 0]], dim=1)


def van_der_pol(x, u):
    return torch.stack([x[:, 1], (1 - x[:, 0] ** 2) * x[:, 1] - x[:, 0] + u[:, 0]], dim=1)


def pendulum_division(x, u):
    th, om = x[:, 0], x[:, 1]
    return torch.stack([om, (u[:, 0] - 2 * torch.sin(th) - 0.1 * om) / (1 + 0.5 * torch.cos(th) ** 2)], dim=1)


def smooth_mix(x, u):
    a, b = x[:, 0], x[:, 1]
    return torch.stack([torch.tanh(b) - 0.5 * a + u[:, 0],
                        torch.sigmoid(a) * u[:, 1] - torch.exp(-b * b) + torch.tan(0.3 * a) + 1 / (2 + a)], dim=1)


OWN = {
    "tora": (tora, 4, 1, 0.5, ([0.6, -0.7, -0.4, 0.5], [0.7, -0.6, -0.3, 0.6])),
    "van-der-pol": (van_der_pol, 2, 1, 0.2, ([0.9, 0.9], [1.1, 1.1])),
    "pendulum-division": (pendulum_division, 2, 1, 0.1, ([0.4, -0.2], [0.6, 0.0])),
    "smooth-mix": (smooth_mix, 2, 2, 0.25, ([0.1, -0.3], [0.3, -0.1])),
}


def own_plant(name: str, integration: TaylorIntegration | None = None) -> tuple[ODESystem, ro.Box]:
    rhs, n, m, period, (lo, up) = OWN[name]
    plant = ro.System.from_ode(rhs, state_dim=n, control_dim=m, period=period, integration=integration, name=name)
    return plant, ro.Box(lo, up, dtype=DT)


def preset_names() -> list[str]:
    return sorted(name for name, cls in PRESETS.items() if issubclass(cls, ODESystem))


def preset_plant(name: str) -> tuple[ODESystem, ro.Box]:
    """A registered preset with a small box near the origin (presets need not declare an initial set)."""
    plant = PRESETS[name]()
    x0 = getattr(plant, "initial_set", None)
    if x0 is None:
        g = torch.Generator().manual_seed(7)
        c = 0.2 * (2 * torch.rand(plant.state_dim, generator=g, dtype=DT) - 1)
        x0 = ro.Box(c - 0.02, c + 0.02)
    return plant, x0.to(DT)


def controller(n: int, m: int, activation: str, seed: int = 0, scale: float = 0.5) -> torch.nn.Module:
    net = ro.policies.MLP(n, [12, 12], m, activation=activation, init="glorot",
                          generator=torch.Generator().manual_seed(seed)).double()
    with torch.no_grad():
        for p in net.parameters():
            p.mul_(scale)
    return net


# ----------------------------------------------------------------------------- the check
def tol(box: ro.Box) -> float:
    return 1e-9 * (1.0 + float(torch.maximum(box.lower.abs(), box.upper.abs()).max().detach()))


def assert_inside(box: ro.Box, points: torch.Tensor, label: str) -> None:
    inside = box.detach().contains(points, tol=tol(box))
    if not bool(inside.all()):
        i = int((~inside).flatten().nonzero()[0])
        flat = points.reshape(-1, points.shape[-1])
        raise AssertionError(f"{label}: point {flat[i].tolist()} escapes {box}")


def start_states(x0: ro.Box, samples: int = N_SAMPLES, seed: int = 0) -> torch.Tensor:
    pts = x0.sample(samples, generator=torch.Generator().manual_seed(seed))
    return torch.cat([pts, x0.corners()]) if x0.dim <= 12 else pts


def check_tube(loop: ro.ClosedLoop, tube, x0: ro.Box, label: str, samples: int = N_SAMPLES) -> None:
    """Every reference trajectory stays in ``tube[k]`` at ``k h`` and in the enclosures in between."""
    horizon = len(tube) - 1
    ref = reference_trajectories(loop, start_states(x0, samples), horizon)
    substeps = loop.system.integration.substeps
    tau = loop.system.period / substeps
    for k in range(horizon + 1):
        assert_inside(tube[k], ref.samples[k], f"{label}: R_{k}")
    for k in range(horizon):
        assert_inside(tube.enclosures[k], ref.dense[k], f"{label}: enclosure {k}")
        if tube.substep_enclosures is None:
            continue
        enc = tube.substep_enclosures[k]
        for i, t in enumerate(ref.times.tolist()):
            j = min(int(t / tau + 1e-12), substeps - 1)
            for jj in {j, max(j - 1, 0)} if abs(t - j * tau) < 1e-12 else {j}:  # substep ends belong to both
                assert_inside(enc[jj], ref.dense[k, i], f"{label}: enclosure {k}, substep {jj}, t = {t:.4f}")


# ----------------------------------------------------------------------------- soundness
@pytest.mark.parametrize("activation", ["tanh", "relu"])
@pytest.mark.parametrize("name", sorted(OWN))
def test_own_plants_sound(name, activation):
    plant, x0 = own_plant(name)
    loop = ro.ClosedLoop(plant, controller(plant.state_dim, plant.control_dim, activation))
    for method in ("crown", "ibp"):
        tube = ro.reach(loop, x0, 4, method=method)
        check_tube(loop, tube, x0, f"{name}/{activation}/{method}")


@pytest.mark.parametrize("activation", ["tanh", "relu"])
@pytest.mark.parametrize("name", preset_names())
def test_every_continuous_preset_sound(name, activation):
    plant, x0 = preset_plant(name)
    loop = ro.ClosedLoop(plant, controller(plant.state_dim, plant.control_dim, activation, seed=1))
    tube = ro.reach(loop, x0, 3, method="crown")
    check_tube(loop, tube, x0, f"{name}/{activation}")


@pytest.mark.slow
@pytest.mark.parametrize("activation", ["tanh", "relu"])
@pytest.mark.parametrize("name", preset_names() + sorted(OWN))
def test_long_horizons_sound(name, activation):
    plant, x0 = preset_plant(name) if name in preset_names() else own_plant(name)  # own van-der-pol: the ODE
    loop = ro.ClosedLoop(plant, controller(plant.state_dim, plant.control_dim, activation, seed=2))
    for method, opts in (("crown", {}), ("alpha-crown", {"steps": 3}), ("ibp", {})):
        try:
            tube = ro.reach(loop, x0, 8, method=method, **opts)
        except (DomainError, IntegrationError):
            assert method == "ibp", f"{name}: {method} boxes left a primitive's domain"
            continue  # IBP's boxes can grow until exp overflows or no enclosure exists: an error, not a bad box
        check_tube(loop, tube, x0, f"{name}/{activation}/{method}", samples=2000)


@pytest.mark.parametrize("order, substeps", [(1, 4), (2, 1), (3, 2), (6, 1)])
def test_orders_and_substeps_sound(order, substeps):
    plant, x0 = own_plant("tora", TaylorIntegration(order=order, substeps=substeps))
    loop = ro.ClosedLoop(plant, controller(4, 1, "tanh"))
    tube = ro.reach(loop, x0, 3, method="crown")
    check_tube(loop, tube, x0, f"tora order {order} substeps {substeps}", samples=300)


def test_partitioned_tube_sound_and_enclosures_hull_cells():
    plant, x0 = own_plant("van-der-pol")
    loop = ro.ClosedLoop(plant, controller(2, 1, "relu"))
    tube = ro.reach(loop, x0, 4, method="crown", partition=2)
    check_tube(loop, tube, x0, "van der pol partitioned")
    assert tube.cells[1].lower.shape == (4, 2)
    assert tube.substep_enclosures[0].lower.shape == (plant.integration.substeps, 2)
    assert tube.enclosure_cells[0].lower.shape == (4, 2)
    assert torch.equal(tube.enclosure_cells[0].lower.amin(0), tube.enclosures[0].lower)


def test_float32_bounds_sound():
    """Training runs in float32; its boxes still contain the true trajectories (margin 64 eps)."""
    plant, x0 = own_plant("tora")
    loop = ro.ClosedLoop(plant, controller(4, 1, "relu").float())
    tube = ro.reach(loop, x0.to(torch.float32), 3, method="crown")
    ref = reference_trajectories(loop, start_states(x0, 300), 3)
    for k in range(4):
        inside = tube[k].to(DT).contains(ref.samples[k], tol=1e-5)
        assert bool(inside.all()), f"float32 R_{k}"
