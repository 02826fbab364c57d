"""Sampled-data loops: the public contract, every backend, gradients, settings, and clear errors on bad input."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy.integrate import solve_ivp
from test_sampled_data import check_tube, controller, own_plant, tora

import reachopt as ro
from reachopt.errors import ConfigError, DomainError, IntegrationError, UnsupportedOperationError
from reachopt.integration import taylor_flow
from reachopt.systems import TaylorIntegration

DT = torch.float64


def tora_loop(activation: str = "relu", integration: TaylorIntegration | None = None, seed: int = 0):
    plant, x0 = own_plant("tora", integration)
    return ro.ClosedLoop(plant, controller(4, 1, activation, seed=seed)), x0


# ----------------------------------------------------------------------------- the public contract
def test_issue_contract_names():
    plant = ro.System.from_ode(tora, state_dim=4, control_dim=1, period=0.5)
    loop = ro.ClosedLoop(plant, controller(4, 1, "tanh"))
    x0 = ro.Box([0.6, -0.7, -0.4, 0.5], [0.7, -0.6, -0.3, 0.6], dtype=DT)
    tube = ro.reach(loop, x0, horizon=10, method="crown")
    assert len(tube) == 11 and len(tube.enclosures) == 10 and tube.period == 0.5
    substeps = plant.integration.substeps
    for k in range(10):
        assert isinstance(tube[k], ro.Box) and isinstance(tube.enclosures[k], ro.Box)
        assert tube.substep_enclosures[k].lower.shape == (substeps, 4)
        # the period's enclosure is the hull of its substeps' and starts from the sample box
        assert torch.equal(tube.enclosures[k].lower, tube.substep_enclosures[k].lower.amin(0))
        assert bool(tube.enclosures[k].contains(tube[k].lower[None], tol=1e-9).all())


def test_discrete_time_loops_have_no_enclosures():
    loop = ro.ClosedLoop(ro.systems.VanDerPol(), ro.policies.MLP(2, [4], 1)).double()
    tube = ro.reach(loop, ro.Box([0.9, 0.9], [1.1, 1.1], dtype=DT), 3)
    assert tube.enclosures is None and tube.period is None
    with pytest.raises(TypeError, match="discrete-time"):
        _ = loop.enclosure_graph


def test_graph_forward_matches_simulation():
    loop, x0 = tora_loop("tanh")
    x = x0.sample(50, generator=torch.Generator().manual_seed(0))
    assert torch.allclose(loop.graph.forward(x), loop(x), atol=1e-9)
    enc = loop.enclosure_graph.forward(x)
    assert torch.allclose(enc[:, :4], loop(x), atol=1e-9)


@pytest.mark.parametrize("order", [1, 2, 3, 4, 5, 6])
def test_taylor_polynomial_has_its_order(order):
    """The full polynomial of degree K-1 errs by O(tau^K): halving tau divides the error by about 2^K."""
    def rhs(x, u):
        a, b, c = x[:, 0], x[:, 1], x[:, 2]
        return torch.stack([torch.sin(b) * c + torch.tanh(a) - torch.clamp(u[:, 0], -1, 1),
                            torch.cos(a - b) / (2 + c * c) + torch.sigmoid(c) * u[:, 0],
                            torch.exp(-a) * 0.3 + torch.tan(0.5 * b) - c ** 3 + 1 / (3 + a)], 1)

    plant = ro.System.from_ode(rhs, state_dim=3, control_dim=1, period=0.1,
                               integration=TaylorIntegration(order=order, substeps=1, graph_degree=max(order - 1, 1)))
    flow = taylor_flow(plant)
    flow.degree = order - 1
    z = torch.tensor([[0.3, -0.2, 0.4, 0.7]], dtype=DT)
    errors = []
    for tau in (0.1, 0.05):
        flow.tau = tau
        sol = solve_ivp(lambda t, y: rhs(torch.tensor(y)[None], z[:, 3:])[0].numpy(), (0, tau), z[0, :3].numpy(),
                        rtol=1e-13, atol=1e-14, method="DOP853")
        errors.append(float(np.abs(flow.polynomial(z)[0].numpy() - sol.y[:, -1]).max()))
    assert abs(math.log2(errors[0] / errors[1]) - order) < 0.25, errors


# ----------------------------------------------------------------------------- every backend, declared once
def test_every_backend_bounds_a_continuous_plant_in_order():
    loop, x0 = tora_loop("relu", TaylorIntegration(order=3, substeps=2))
    tubes = {m: ro.reach(loop, x0, 1, method=m, **o) for m, o in
             [("ibp", {}), ("crown", {}), ("alpha-crown", {"steps": 4}), ("lp", {}), ("milp", {}),
              ("sampling", {"samples": 2000}), ("nlp", {})]}
    chain = ["milp", "lp", "alpha-crown", "crown", "ibp"]
    # as for discrete loops: MILP ⊆ LP ⊆ CROWN ⊆ IBP and alpha-CROWN ⊆ CROWN (the LP reads CROWN's node bounds)
    for inner, outer in [("milp", "lp"), ("lp", "crown"), ("alpha-crown", "crown"), ("crown", "ibp")]:
        for a, b in ((tubes[inner][1], tubes[outer][1]), (tubes[inner].enclosures[0], tubes[outer].enclosures[0])):
            assert bool((a.lower >= b.lower - 1e-7).all() and (a.upper <= b.upper + 1e-7).all()), (inner, outer)
    for inner in ("sampling", "nlp"):
        for m in chain:
            assert bool(tubes[m][1].contains(tubes[inner][1].lower[None], tol=1e-9).all()), (inner, m)
            assert bool(tubes[m][1].contains(tubes[inner][1].upper[None], tol=1e-9).all()), (inner, m)
        assert tubes[inner].substep_enclosures is None  # inner methods: the hull of the two sample boxes
        assert torch.equal(tubes[inner].enclosures[0].lower, torch.minimum(tubes[inner][0].lower,
                                                                           tubes[inner][1].lower))
    check_tube(loop, tubes["milp"], x0, "milp", samples=500)


def test_bounds_differentiable_in_the_policy():
    loop, x0 = tora_loop("tanh")
    tube = ro.reach(loop, x0, 3, method="crown")
    loss = tube[-1].width.sum() + tube.enclosures[-1].width.sum()
    grads = torch.autograd.grad(loss, list(loop.controller.parameters()))
    assert all(bool(torch.isfinite(g).all()) for g in grads)
    assert sum(float(g.abs().sum()) for g in grads) > 0


def test_settings_change_recaptures():
    loop, _ = tora_loop()
    before = loop.graph.op_counts()["flow-remainder"]
    loop.system.integration = TaylorIntegration(order=3, substeps=2)
    assert loop.graph.op_counts()["flow-remainder"] == 2 != before
    loop.system.integration = {"order": 2, "substeps": 3}  # as JSON / TOML gives it
    assert loop.graph.op_counts()["flow-remainder"] == 3


def test_loop_pickles_and_copies_without_its_graph():
    import copy
    import pickle

    loop, x0 = tora_loop()
    box = ro.reach(loop, x0, 1)[1]
    for other in (copy.deepcopy(loop), pickle.loads(pickle.dumps(loop))):
        assert torch.allclose(ro.reach(other, x0, 1)[1].lower, box.lower)


# ----------------------------------------------------------------------------- random boxes (hypothesis)
BOXES = settings(max_examples=12, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])


@BOXES
@given(centre=st.lists(st.floats(-1.0, 1.0), min_size=2, max_size=2),
       width=st.floats(1e-6, 2.0), ratio=st.floats(0.05, 1.0), method=st.sampled_from(["crown", "ibp"]))
def test_random_boxes_sound_or_clear_error(centre, width, ratio, method):
    plant, _ = own_plant("pendulum-division")
    loop = ro.ClosedLoop(plant, controller(2, 1, "tanh", seed=4))
    c = torch.tensor(centre, dtype=DT)
    r = torch.tensor([width, width * ratio], dtype=DT) / 2
    x0 = ro.Box(c - r, c + r)
    try:
        tube = ro.reach(loop, x0, 2, method=method)
    except IntegrationError as exc:  # an honest refusal names the step and the box
        assert "enclosure" in str(exc) or "not finite" in str(exc)
        return
    check_tube(loop, tube, x0, f"box {x0}", samples=300)


@BOXES
@given(centre=st.lists(st.floats(-2.0, 2.0), min_size=5, max_size=5), width=st.floats(0.0, 3.0))
def test_substep_remainder_and_enclosure_sound(centre, width):
    """The oracle alone: for points of a random box (control part included), the true flow minus the polynomial
    lies in the remainder box and the trajectory over the substep in the enclosure."""
    plant, _ = own_plant("tora", TaylorIntegration(order=3, substeps=2))
    flow = taylor_flow(plant)
    c = torch.tensor(centre, dtype=DT)
    lo, up = c - width / 2, c + width / 2
    r_lo, r_hi = flow.remainder_bounds(lo[None], up[None])
    e_lo, e_hi = flow.enclosure_bounds(lo[None], up[None])
    z = ro.Box(lo, up).sample(24, generator=torch.Generator().manual_seed(1))
    z = torch.cat([z, ro.Box(lo, up).corners()])
    for zi in z:
        sol = solve_ivp(lambda t, y, u=zi[None, 4:]: tora(torch.tensor(y)[None], u)[0].numpy(), (0, flow.tau),
                        zi[:4].numpy(), rtol=1e-11, atol=1e-12, method="DOP853", dense_output=True)
        traj = torch.tensor(sol.sol(np.linspace(0, flow.tau, 9)).T)
        true_r = traj[-1] - flow.polynomial(zi[None])[0]
        tol = 1e-9 * (1 + traj.abs().max())
        assert bool((true_r >= r_lo[0, :4] - tol).all() and (true_r <= r_hi[0, :4] + tol).all())
        assert bool((traj >= e_lo[0, :4] - tol).all() and (traj <= e_hi[0, :4] + tol).all())


# ----------------------------------------------------------------------------- bad input
@pytest.mark.parametrize("period", [0.0, -0.5, math.inf, math.nan])
def test_bad_period(period):
    with pytest.raises(ConfigError, match="period"):
        ro.System.from_ode(tora, state_dim=4, control_dim=1, period=period)


@pytest.mark.parametrize("kwargs, match", [({"order": 0}, "order"), ({"substeps": 0}, "substeps"),
                                           ({"order": 3, "graph_degree": 3}, "graph_degree"),
                                           ({"picard_iterations": 0}, "picard")])
def test_bad_integration_settings(kwargs, match):
    with pytest.raises(ConfigError, match=match):
        TaylorIntegration(**kwargs)
    with pytest.raises(ConfigError, match="integration settings"):
        ro.System.from_ode(tora, state_dim=4, control_dim=1, period=1.0, integration={"orderr": 3})


def test_blow_up_within_the_period_is_an_error():
    """``y' = y^2`` from ``y in [0.5, 0.6]`` blows up before ``t = 2``: no enclosure exists, and reach says so."""
    plant = ro.System.from_ode(lambda x, u: (x - 4) ** 2 + 0 * u, state_dim=1, control_dim=1, period=2.5)
    loop = ro.ClosedLoop(plant, controller(1, 1, "tanh"))
    with pytest.raises(IntegrationError, match=r"no a-priori enclosure|not finite"):
        ro.reach(loop, ro.Box([4.5], [4.6], dtype=DT), 1)
    tube = ro.reach(loop, ro.Box([3.0], [3.1], dtype=DT), 1)  # y in [-1, -0.9] decays: fine
    assert bool(torch.isfinite(tube[1].upper).all())


def test_rhs_not_finite_on_the_box_is_an_error():
    plant = ro.System.from_ode(lambda x, u: 1 / (x - 1) + u, state_dim=1, control_dim=1, period=0.1)
    loop = ro.ClosedLoop(plant, controller(1, 1, "tanh"))
    with pytest.raises(DomainError, match="contain 0"):
        ro.reach(loop, ro.Box([0.9], [1.2], dtype=DT), 1)
    exploding = ro.System.from_ode(lambda x, u: torch.exp(50 * x) + u, state_dim=1, control_dim=1, period=0.1)
    with pytest.raises(DomainError, match="overflows"):
        ro.reach(ro.ClosedLoop(exploding, controller(1, 1, "tanh")), ro.Box([14.0], [15.0], dtype=DT), 1)


def test_nonsmooth_rhs_on_the_state_refused_but_allowed_on_the_control():
    bad = ro.System.from_ode(lambda x, u: torch.relu(x) + u, state_dim=1, control_dim=1, period=0.1)
    with pytest.raises(UnsupportedOperationError, match="smooth"):
        _ = ro.ClosedLoop(bad, controller(1, 1, "tanh")).graph
    ok = ro.System.from_ode(lambda x, u: -x + torch.clamp(u, -0.5, 0.5) + torch.relu(u), state_dim=1, control_dim=1,
                            period=0.3)
    loop = ro.ClosedLoop(ok, controller(1, 1, "tanh"))
    x0 = ro.Box([0.2], [0.4], dtype=DT)
    check_tube(loop, ro.reach(loop, x0, 3), x0, "clamped control")


def test_wrong_rhs_shape_refused():
    plant = ro.System.from_ode(lambda x, u: x[:, :1] + u, state_dim=2, control_dim=1, period=0.1)
    with pytest.raises(UnsupportedOperationError, match="rhs"):
        _ = ro.ClosedLoop(plant, controller(2, 1, "tanh")).graph


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_continuous_plant_on_cuda_matches_cpu():
    loop, x0 = tora_loop("tanh")
    cpu = ro.reach(loop, x0, 3)
    gpu = ro.reach(loop.to("cuda"), x0.to(device="cuda"), 3)
    for a, b in zip([*cpu, *cpu.enclosures], [*gpu, *gpu.enclosures], strict=True):
        assert b.lower.device.type == "cuda"
        assert torch.allclose(a.lower, b.lower.cpu(), atol=1e-9) and torch.allclose(a.upper, b.upper.cpu(), atol=1e-9)


def test_substep_analysis_memo_is_by_value_and_keeps_each_callers_gradient(monkeypatch):
    """The remainder and enclosure nodes of a substep read equal boxes through different tensors: the oracle
    analyses the values once; an input changed in place afterwards is analysed again; each caller's enclosure
    carries the gradient of its own start box."""
    plant, _ = own_plant("tora", TaylorIntegration(order=3, substeps=2))
    flow = taylor_flow(plant)
    calls = []
    analyse = type(flow)._intervals
    monkeypatch.setattr(type(flow), "_intervals", lambda self, lo, up: calls.append(1) or analyse(self, lo, up))
    lo = torch.tensor([[0.6, -0.7, -0.4, 0.5, -0.1]], dtype=DT)
    up = lo + 0.05
    r = flow.remainder_bounds(lo, up)
    a, b = lo.clone().requires_grad_(True), up.clone().requires_grad_(True)
    e = flow.enclosure_bounds(a, b)
    assert len(calls) == 1
    (e[0].sum() + 2 * e[1].sum()).backward()
    assert torch.equal(a.grad, torch.ones_like(a)) and torch.equal(b.grad, 2 * torch.ones_like(b))
    lo.add_(0.01)  # in place: the memo kept a copy of the old values, so this is a new box
    r2 = flow.remainder_bounds(lo, up)
    assert len(calls) == 2 and not torch.equal(r[0], r2[0])
    fresh = type(flow)(flow.rhs, flow.n, flow.m, flow.tau, flow.order, degree=flow.degree)
    assert all(torch.equal(x, y) for x, y in zip(r2, fresh.remainder_bounds(lo, up), strict=True))
