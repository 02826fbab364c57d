"""Preset systems follow their documented equations; policies follow the paper's init; dtypes are kept."""

from __future__ import annotations

import math

import pytest
import torch
from torch import nn

import reachopt as ro
from reachopt.workflows.reach_problems import REACH_PROBLEMS

DT = torch.float64


def _xu(n: int, m: int, seed: int = 0, batch: int = 64):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(batch, n, generator=g, dtype=DT), torch.randn(batch, m, generator=g, dtype=DT)


# ----------------------------------------------------------------------------- systems
def test_unicycle_equations_and_notebook_variant():
    x, u = _xu(3, 2)
    out = ro.systems.Unicycle().step(x, u)
    expected = torch.stack([x[:, 0] + u[:, 0] * torch.cos(x[:, 2]), x[:, 1] + u[:, 0] * torch.sin(x[:, 2]),
                            x[:, 2] + u[:, 1]], 1)
    assert torch.allclose(out, expected)
    nb = ro.systems.Unicycle.notebook()
    assert nb.dt == 0.1 and nb.v_limits == (-7.0, 7.0) and nb.w_limits == (-math.pi, math.pi)
    u_big = torch.tensor([[20.0, -10.0]], dtype=DT)
    x0 = torch.zeros(1, 3, dtype=DT)
    assert torch.allclose(nb.step(x0, u_big), torch.tensor([[0.7, 0.0, -0.1 * math.pi]], dtype=DT))


def test_quadrotor_equations():
    sysm = ro.systems.Quadrotor6D()
    assert (sysm.dt, sysm.cd, sysm.cc) == (0.4, 0.01, 0.005)
    x, u = _xu(6, 3)
    out = sysm.step(x, u)
    p, v = x[:, :3], x[:, 3:]
    coupling = torch.stack([v[:, 1] * v[:, 2], v[:, 2] * v[:, 0], v[:, 0] * v[:, 1]], 1)
    assert torch.allclose(out[:, :3], p + 0.4 * v)
    assert torch.allclose(out[:, 3:], v + 0.4 * (u - 0.01 * v * v.abs() - 0.005 * coupling))
    lim = ro.systems.Quadrotor6D(accel_limit=5.0)
    big = torch.full((1, 3), 100.0, dtype=DT)
    assert torch.allclose(lim.step(torch.zeros(1, 6, dtype=DT), big)[:, 3:], torch.full((1, 3), 2.0, dtype=DT))


def test_double_integrator_equations():
    x, u = _xu(2, 1)
    out = ro.systems.DoubleIntegrator().double().step(x, u)
    A = torch.tensor([[1.0, 1.0], [0.0, 1.0]], dtype=DT)
    B = torch.tensor([[0.5], [1.0]], dtype=DT)
    assert torch.allclose(out, x @ A.T + u @ B.T)
    lim = ro.systems.DoubleIntegrator(control_limits=(-1.0, 1.0)).double()
    assert torch.allclose(lim.step(torch.zeros(1, 2, dtype=DT), torch.tensor([[5.0]], dtype=DT)),
                          torch.tensor([[0.5, 1.0]], dtype=DT))


def test_van_der_pol_equations():
    x, u = _xu(2, 1)
    out = ro.systems.VanDerPol().step(x, u)
    x1, x2 = x[:, 0], x[:, 1]
    assert torch.allclose(out[:, 0], x1 + 0.1 * x2)
    assert torch.allclose(out[:, 1], x2 + 0.1 * ((1 - x1**2) * x2 - x1 + u[:, 0]))


def test_pendulum_and_cruise_equations():
    x, u = _xu(2, 1)
    p = ro.systems.Pendulum(dt=0.05, mass=0.5, length=0.5, gravity=1.0, damping=0.2)
    out = p.step(x, u)
    ml2 = 0.5 * 0.25
    assert torch.allclose(out[:, 0], x[:, 0] + 0.05 * x[:, 1])
    assert torch.allclose(out[:, 1], x[:, 1] + 0.05 * (2.0 * torch.sin(x[:, 0]) - 0.2 / ml2 * x[:, 1] + u[:, 0] / ml2))
    c = ro.systems.CruiseControl()
    out = c.step(x, u)
    a = u[:, 0].clamp(-3.0, 3.0)
    v = x[:, 1]
    assert torch.allclose(out[:, 0], x[:, 0] + 0.1 * (20.0 - v))
    assert torch.allclose(out[:, 1], v + 0.1 * (a - (0.1 + 0.003 * v + 0.00015 * v * v)))


def test_presets_registry_dims_and_names():
    for name, cls in ro.systems.PRESETS.items():
        sysm = cls()
        assert isinstance(sysm, ro.System)
        assert len(sysm.state_names) == sysm.state_dim, name
        assert all(0 <= d < sysm.state_dim for d in sysm.positional_dims), name
        x, u = _xu(sysm.state_dim, sysm.control_dim)
        assert sysm.step(x.float(), u.float()).shape == (64, sysm.state_dim)
    # every discrete-time preset has a `reachopt reach` problem; the continuous-time ARCH-COMP plants are reached
    # through their problem files (reachopt.workflows.arch_comp)
    discrete = {n for n, c in ro.systems.PRESETS.items() if not issubclass(c, ro.systems.ODESystem)}
    assert discrete <= set(REACH_PROBLEMS) <= set(ro.systems.PRESETS)


def test_from_function_system():
    sysm = ro.System.from_function(lambda x, u: 2 * x + u, state_dim=2, control_dim=2, name="lin")
    assert sysm.name == "lin" and sysm.state_dim == 2 and sysm.control_dim == 2
    x, u = _xu(2, 2)
    assert torch.allclose(sysm(x, u), 2 * x + u)
    one_d = ro.System.from_function(lambda x, u: x + u, state_dim=1, control_dim=1)
    assert one_d.positional_dims == (0,)


# ----------------------------------------------------------------------------- policies
@pytest.mark.parametrize("init, factor", [("paper", 0.1), ("glorot", 1.0)])
def test_mlp_init_ranges(init, factor):
    mlp = ro.policies.MLP(3, [16, 32, 16], 2, init=init, generator=torch.Generator().manual_seed(0))
    linears = [m for m in mlp if isinstance(m, nn.Linear)]
    assert [(m.in_features, m.out_features) for m in linears] == [(3, 16), (16, 32), (32, 16), (16, 2)]
    assert sum(isinstance(m, nn.ReLU) for m in mlp) == 3
    for m in linears:
        bound = factor * math.sqrt(6.0 / (m.in_features + m.out_features))
        assert float(m.weight.detach().abs().max()) <= bound
        assert float(m.weight.detach().abs().max()) > 0.7 * bound  # actually spread over the range
        assert float(m.bias.detach().abs().max()) == 0.0


def test_mlp_seeded_and_torch_init():
    a = ro.policies.MLP(2, [4], 1, generator=torch.Generator().manual_seed(1))
    b = ro.policies.MLP(2, [4], 1, generator=torch.Generator().manual_seed(1))
    assert all(torch.equal(p, q) for p, q in zip(a.parameters(), b.parameters(), strict=True))
    t = ro.policies.MLP(2, [4], 1, init="torch")
    assert float(t[0].bias.detach().abs().sum()) > 0  # torch's default keeps non-zero biases


def test_output_limits_and_affine():
    mlp = ro.policies.MLP(2, [4], 2, output_limits=([-1.0, -0.5], [1.0, 0.5]), init="torch")
    assert isinstance(mlp[-1], ro.policies.Clamp)
    with torch.no_grad():
        out = mlp(100 * torch.randn(500, 2))
    assert float(out[:, 0].abs().max()) <= 1.0 and float(out[:, 1].abs().max()) <= 0.5
    aff = ro.policies.Affine(3, 2, init="glorot", output_limits=(-2.0, 2.0))
    x = torch.randn(10, 3)
    lin = aff[0]
    assert torch.allclose(aff(x), (x @ lin.weight.T + lin.bias).clamp(-2, 2))


# ----------------------------------------------------------------------------- dtype
@pytest.mark.parametrize("method", ["ibp", "crown", "alpha-crown"])
def test_dtype_follows_input(method):
    opts = {"steps": 1} if method == "alpha-crown" else {}
    loop32, x32 = REACH_PROBLEMS["unicycle"].build(seed=0, dtype=torch.float32)
    tube = ro.reach(loop32, x32, 2, method=method, **opts)
    assert all(b.dtype == torch.float32 for b in tube)
    loop64 = loop32.to(torch.float64)
    assert all(p.dtype == torch.float64 for p in loop64.parameters())
    x64 = x32.to(torch.float64)
    tube64 = ro.reach(loop64, x64, 2, method=method, **opts)
    assert all(b.dtype == torch.float64 for b in tube64)
    traj = ro.simulate(loop64, x64, 2, 100, generator=torch.Generator().manual_seed(0))
    assert traj.dtype == torch.float64


def test_float32_and_float64_boxes_agree():
    loop, x0 = REACH_PROBLEMS["van_der_pol"].build(seed=1, dtype=torch.float64)
    t64 = ro.reach(loop, x0, 3, method="crown")
    t32 = ro.reach(loop.to(torch.float32), x0.to(torch.float32), 3, method="crown")
    assert torch.allclose(t32[3].lower.double(), t64[3].lower, atol=1e-4)
    assert torch.allclose(t32[3].upper.double(), t64[3].upper, atol=1e-4)


def test_float64_box_on_float32_loop_stays_float64():
    loop32, x32 = REACH_PROBLEMS["double_integrator"].build(seed=0, dtype=torch.float32)
    tube = ro.reach(loop32, x32.to(torch.float64), 2, method="crown")
    assert tube[2].dtype == torch.float64


def test_reach_tube_metadata():
    loop, x0 = REACH_PROBLEMS["double_integrator"].build(seed=0, dtype=DT)
    tube = ro.reach(loop, x0, 3, method="crown")
    assert tube.horizon == 3 and tube.method == "crown" and tube.cells is None
    assert len(tube.times) == 3 and all(t >= 0 for t in tube.times)
    assert tube.statuses == ["ok"] * 3
    assert tube.widths().shape == (4, 2)


def test_ode_plant_simulates_accurately_and_is_bounded_by_validated_integration():
    """``System.from_ode``: RK4 simulation matches the exact flow; bounds come from validated integration."""
    import math

    import pytest

    def rhs(x, u):  # harmonic oscillator driven by a held input: x1' = x2, x2' = -x1 + u
        return torch.stack([x[:, 1], -x[:, 0] + u[:, 0]], dim=1)

    plant = ro.System.from_ode(rhs, state_dim=2, control_dim=1, period=0.5)
    x = torch.tensor([[1.0, 0.0]], dtype=torch.float64)
    u = torch.tensor([[0.3]], dtype=torch.float64)
    c, s = math.cos(0.5), math.sin(0.5)
    exact = torch.tensor([[0.3 + 0.7 * c, -0.7 * s]], dtype=torch.float64)
    assert torch.allclose(plant.step(x, u), exact, atol=1e-9)
    loop = ro.ClosedLoop(plant, ro.policies.MLP(2, [4], 1).double())
    x0 = ro.Box([0.9, -0.1], [1.1, 0.1], dtype=torch.float64)
    tube = ro.reach(loop, x0, 1)
    assert bool(tube[1].contains(loop(x0.corners()), tol=1e-9).all())
    assert tube.enclosures[0].contains(x0.corners(), tol=1e-9).all()
    with pytest.raises(ValueError, match="positive finite"):
        ro.System.from_ode(rhs, state_dim=2, control_dim=1, period=0.0)
