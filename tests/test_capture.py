"""Graph capture: the captured graph computes exactly what the loop computes, once, with live parameters."""

from __future__ import annotations

import math

import pytest
import torch
from torch import nn

import reachopt as ro
from reachopt.bounds.crown import crown_bounds
from reachopt.errors import UnsupportedOperationError
from reachopt.graph.capture import capture
from reachopt.graph.closed_loop import _Traceable
from reachopt.workflows.reach_problems import REACH_PROBLEMS

DT = torch.float64


def _states(n: int, dim: int, seed: int = 0, scale: float = 2.0) -> torch.Tensor:
    return scale * torch.randn(n, dim, generator=torch.Generator().manual_seed(seed), dtype=DT)


def _assert_graph_matches(loop: ro.ClosedLoop, x: torch.Tensor) -> None:
    with torch.no_grad():
        ref = loop(x)
        got = loop.graph.forward(x)
    assert got.shape == ref.shape
    assert torch.allclose(got, ref, rtol=1e-12, atol=1e-12), f"max error {(got - ref).abs().max().item()}"


def _loop(step, n: int, m: int, controller: nn.Module | None = None) -> ro.ClosedLoop:
    system = ro.System.from_function(step, state_dim=n, control_dim=m)
    ctrl = controller if controller is not None else ro.policies.MLP(
        n, [8], m, init="glorot", generator=torch.Generator().manual_seed(1))
    return ro.ClosedLoop(system, ctrl).to(DT)


# ----------------------------------------------------------------------------- presets and random nets
def test_graph_forward_equals_loop_every_preset(preset_problem):
    _name, loop, x0 = preset_problem
    inside = x0.sample(500, generator=torch.Generator().manual_seed(0))
    _assert_graph_matches(loop, inside)
    _assert_graph_matches(loop, _states(500, loop.state_dim, seed=1, scale=3.0))  # far outside X_0 too


def test_graph_forward_every_preset_with_control_limits():
    systems = [ro.systems.Unicycle.notebook(), ro.systems.Quadrotor6D(accel_limit=5.0),
               ro.systems.DoubleIntegrator(control_limits=(-1.0, 1.0)),
               ro.systems.Pendulum(torque_limits=(-2.0, 2.0), damping=0.1), ro.systems.CruiseControl()]
    for i, system in enumerate(systems):
        policy = ro.policies.MLP(system.state_dim, [8, 8], system.control_dim, init="glorot",
                                 generator=torch.Generator().manual_seed(i))
        loop = ro.ClosedLoop(system, policy).to(DT)
        x = _states(400, system.state_dim, seed=i, scale=5.0)
        _assert_graph_matches(loop, x)
        assert "clamp" in loop.graph.op_counts(), type(system).__name__


@pytest.mark.parametrize("act", [nn.ReLU, nn.Tanh, nn.Sigmoid, nn.Hardtanh, nn.LeakyReLU, nn.ReLU6])
def test_random_sequential_nets(act):
    torch.manual_seed(3)
    layers = [nn.Linear(3, 12), act(), nn.Linear(12, 7), act(), nn.Linear(7, 2)]
    ctrl = nn.Sequential(*layers, ro.policies.Clamp([-1.0, -0.5], [1.0, 0.5]))
    loop = ro.ClosedLoop(ro.systems.Unicycle(), ctrl).to(DT)
    _assert_graph_matches(loop, _states(300, 3, seed=2, scale=3.0))


@pytest.mark.parametrize("activation", ["relu", "tanh", "sigmoid"])
def test_mlp_activations_and_output_limits(activation):
    policy = ro.policies.MLP(2, [6, 5], 1, activation=activation, init="glorot", output_limits=(-0.3, 0.3),
                             generator=torch.Generator().manual_seed(4))
    loop = ro.ClosedLoop(ro.systems.VanDerPol(), policy).to(DT)
    _assert_graph_matches(loop, _states(300, 2, seed=5))
    counts = loop.graph.op_counts()
    assert counts[activation] == 2 and counts["clamp"] == 1


def test_functional_activations():
    class Net(nn.Module):
        def __init__(self):
            super().__init__()
            self.a = nn.Linear(2, 6)
            self.b = nn.Linear(6, 1)

        def forward(self, x):
            h = torch.relu(self.a(x)) + torch.nn.functional.hardtanh(self.a(x), -0.5, 0.5)
            return torch.sigmoid(self.b(torch.tanh(h)))

    torch.manual_seed(0)
    loop = _loop(lambda x, u: x + u, 2, 1, Net())
    _assert_graph_matches(loop, _states(300, 2))


# ----------------------------------------------------------------------------- operations of issue 2 part 5
def _step_indexing(x, u):
    a = x[:, 0]
    b = x[:, 1:3]
    c = x[..., -1:]
    return torch.cat([b.flip(1), (a + 1.5).unsqueeze(1) * 2.0 - c + u[:, :1]], dim=1)


def _step_stack_reshape(x, u):
    s = torch.stack([x[:, 2], x[:, 0] - x[:, 1], 0.5 * u[:, 0]], dim=1)
    return s.reshape(-1, 3) - 3.0 + x.view(-1, 3).sum(1, keepdim=True)


def _step_products(x, u):
    return torch.stack([x[:, 0] * x[:, 1], x[:, 2] ** 2 + u[:, 0] * x[:, 0], torch.square(u[:, 1]) - x[:, 1].pow(2)],
                       dim=1)


def _step_trig_abs(x, u):
    return torch.stack([torch.sin(x[:, 0]) * u[:, 0], torch.cos(x[:, 1]) + torch.abs(x[:, 2] - u[:, 1]),
                        x[:, 2].abs() * 0.3], dim=1)


def _step_clamps(x, u):
    y = torch.clamp(x, -1.0, 1.0) + torch.clamp(u[:, :1], min=-0.2) - x.clamp(max=0.5)
    z = torch.minimum(x, torch.tensor(0.3)) + torch.maximum(x, torch.full((3,), -0.4)) + torch.maximum(
        torch.tensor(0.1), x)
    return y + z * 0.1


def _step_zeros_like(x, u):
    out = torch.zeros_like(x)
    out = out + x * 0.9
    ones = torch.ones_like(x[:, :1])
    return out + ones * 0.1 + torch.cat([u, torch.zeros_like(u[:, :1])], dim=1)


@pytest.mark.parametrize("step", [_step_indexing, _step_stack_reshape, _step_products, _step_trig_abs, _step_clamps,
                                  _step_zeros_like])
def test_supported_operations_captured_exactly(step):
    loop = _loop(step, 3, 2)
    _assert_graph_matches(loop, _states(400, 3, seed=7))


def test_buffers_and_matmul_with_transpose():
    class LinearPlant(ro.System):
        def __init__(self):
            super().__init__(3, 2)
            self.register_buffer("A", torch.tensor([[1.0, 0.1, 0.0], [0.0, 1.0, 0.1], [0.2, 0.0, 0.9]]))
            self.register_buffer("B", torch.tensor([[0.0, 0.5], [0.1, 0.0], [1.0, 0.3]]))

        def step(self, x, u):
            return x @ self.A.T + torch.matmul(u, self.B.T)

    loop = ro.ClosedLoop(LinearPlant(), ro.policies.Affine(3, 2, init="glorot")).to(DT)
    _assert_graph_matches(loop, _states(300, 3))
    counts = loop.graph.op_counts()
    assert set(counts) == {"input", "affine"}
    assert counts["affine"] == 1  # controller and plant fused into one affine map


def test_capture_op_kinds():
    """The simplified graph holds exactly the expected primitives."""
    loop = _loop(_step_products, 3, 2)
    counts = loop.graph.op_counts()
    assert counts.get("mul", 0) == 2 and counts.get("square", 0) == 3 and counts["relu"] == 1
    loop = _loop(_step_trig_abs, 3, 2)
    counts = loop.graph.op_counts()
    assert counts["sin"] == 1 and counts["cos"] == 1 and counts["abs"] == 2 and counts["mul"] == 1


def test_capture_of_plain_module_and_output_shape():
    torch.manual_seed(0)
    net = nn.Sequential(nn.Linear(4, 5), nn.Tanh(), nn.Linear(5, 6), nn.Unflatten(1, (2, 3))).double()
    g = capture(net, 4)
    x = _states(50, 4)
    assert g.output_shape == (2, 3)
    assert torch.allclose(g.forward(x), net(x), atol=1e-12)


def test_graph_is_float32_capable_and_dtype_follows_input():
    loop = REACH_PROBLEMS["unicycle"].build(seed=0, dtype=torch.float32)[0]
    x = torch.randn(20, 3)
    out = loop.graph.forward(x)
    assert out.dtype == torch.float32
    assert torch.allclose(out, loop(x), atol=1e-5)
    out64 = loop.graph.forward(x.double())
    assert out64.dtype == torch.float64


# ----------------------------------------------------------------------------- captured once, params live
def test_graph_captured_once(monkeypatch):
    loop, x0 = REACH_PROBLEMS["unicycle"].build(seed=0, dtype=DT)
    calls = []
    import reachopt.graph.closed_loop as cl

    real = cl.capture
    monkeypatch.setattr(cl, "capture", lambda *a, **k: calls.append(1) or real(*a, **k))
    g = loop.graph
    for method in ("ibp", "crown", "alpha-crown"):
        opts = {"steps": 1} if method == "alpha-crown" else {}
        ro.reach(loop, x0, horizon=2, method=method, **opts)
        ro.reach(loop, x0, horizon=1, method=method, partition=2, **opts)
    assert loop.graph is g
    assert len(calls) == 1
    loop.recapture()
    assert len(calls) == 2 and loop.graph is not g


def test_params_stay_live_after_optimizer_step():
    loop, x0 = REACH_PROBLEMS["unicycle"].build(seed=2, dtype=DT)
    graph = loop.graph
    before = ro.reach(loop, x0, horizon=3, method="crown")
    loss = sum(b.width.sum() for b in before[1:])
    opt = torch.optim.SGD(loop.controller.parameters(), lr=0.5)
    opt.zero_grad()
    loss.backward()
    opt.step()
    after = ro.reach(loop, x0, horizon=3, method="crown")
    assert loop.graph is graph
    assert not torch.allclose(before[3].upper.detach(), after[3].upper.detach())
    fresh = capture(_Traceable(loop), 3)  # a new capture of the updated loop
    cg = fresh.materialize(DT)
    lo, up = crown_bounds(cg, after[2].lower.detach()[None], after[2].upper.detach()[None])
    assert torch.allclose(lo[0], after[3].lower.detach(), atol=1e-12)
    assert torch.allclose(up[0], after[3].upper.detach(), atol=1e-12)
    x = x0.sample(100, generator=torch.Generator().manual_seed(0))
    _assert_graph_matches(loop, x)


def test_params_live_under_in_place_edit():
    loop, _x0 = REACH_PROBLEMS["double_integrator"].build(seed=1, dtype=DT)
    x = _states(50, 2)
    _assert_graph_matches(loop, x)
    with torch.no_grad():
        for p in loop.controller.parameters():
            p.mul_(-1.7).add_(0.1)
    _assert_graph_matches(loop, x)


# ----------------------------------------------------------------------------- unsupported operations
@pytest.mark.parametrize("step, op_name", [
    (lambda x, u: torch.atan(x) + u, "torch.atan"),
    (lambda x, u: x // 2 + u, "floordiv"),
    (lambda x, u: torch.log(x.abs() + 1) + u, "torch.log"),
    (lambda x, u: x ** 2.5 + u, "exponent 2.5"),
    (lambda x, u: torch.maximum(x, x * 2) + u, "two state-dependent"),
    (lambda x, u: torch.sqrt(x * x + 1) + u, "torch.sqrt"),
])
def test_unsupported_op_named_with_location(step, op_name):
    loop = _loop(step, 2, 2)
    with pytest.raises(UnsupportedOperationError) as info:
        _ = loop.graph
    msg = str(info.value)
    assert op_name in msg
    assert __file__ in msg or "test_capture.py" in msg, f"location missing from: {msg}"


def test_unsupported_module_named():
    ctrl = nn.Sequential(nn.Linear(2, 4), nn.ELU(), nn.Linear(4, 1))
    loop = ro.ClosedLoop(ro.systems.VanDerPol(), ctrl)
    with pytest.raises(UnsupportedOperationError, match="ELU"):
        _ = loop.graph


def test_data_dependent_control_flow_rejected():
    def step(x, u):
        if x.sum() > 0:
            return x + u
        return x - u

    loop = _loop(step, 2, 2)
    with pytest.raises(UnsupportedOperationError, match="trace"):
        _ = loop.graph


def test_batch_mixing_rejected():
    loop = _loop(lambda x, u: x + x.mean(0, keepdim=True) + u, 2, 2)
    with pytest.raises(UnsupportedOperationError, match="batch dimension"):
        _ = loop.graph
    loop = _loop(lambda x, u: x.flip(0) + u, 2, 2)
    with pytest.raises(UnsupportedOperationError, match="mixes samples"):
        _ = loop.graph


def test_reading_shape_rejected():
    loop = _loop(lambda x, u: x + u * x.shape[0], 2, 2)
    with pytest.raises(UnsupportedOperationError):
        _ = loop.graph


def test_sin_of_wide_pendulum_angles_is_still_exact():
    loop = ro.ClosedLoop(ro.systems.Pendulum(), ro.policies.MLP(2, [4], 1)).to(DT)
    x = torch.tensor([[10 * math.pi + 0.3, 1.0], [-7.0, 2.0]], dtype=DT)
    _assert_graph_matches(loop, x)
