"""Gradients of a loss on reachable-set boxes w.r.t. the policy parameters, checked by central differences."""

from __future__ import annotations

import pytest
import torch

import reachopt as ro

DT = torch.float64
EPS = 1e-6


def box_loss(loop: ro.ClosedLoop, x0: ro.Box, method: str, horizon: int, goal: torch.Tensor, **opts) -> torch.Tensor:
    """Sum of box widths over the tube plus the distance of the final centre to a goal."""
    tube = ro.reach(loop, x0, horizon, method=method, **opts)
    widths = sum(b.width.sum() for b in tube[1:])
    return widths + (tube[-1].center - goal).norm()


def _loop(system: ro.System, hidden, activation: str, seed: int) -> ro.ClosedLoop:
    policy = ro.policies.MLP(system.state_dim, hidden, system.control_dim, activation=activation, init="glorot",
                             generator=torch.Generator().manual_seed(seed))
    with torch.no_grad():  # non-zero biases, so every parameter matters
        for layer in policy:
            if isinstance(layer, torch.nn.Linear):
                layer.bias.copy_(0.1 * torch.randn(layer.bias.shape, generator=torch.Generator().manual_seed(seed)))
    return ro.ClosedLoop(system, policy).to(DT)


CASES = {
    "unicycle-relu": (lambda: ro.systems.Unicycle(), [5, 4], "relu", ro.Box([-0.1, 0.9, 0.0], [0.1, 1.1, 0.2],
                                                                             dtype=DT)),
    "unicycle-tanh": (lambda: ro.systems.Unicycle(), [5, 4], "tanh", ro.Box([-0.1, 0.9, 0.0], [0.1, 1.1, 0.2],
                                                                             dtype=DT)),
    "vdp-sigmoid": (lambda: ro.systems.VanDerPol(), [4], "sigmoid", ro.Box([0.9, 0.9], [1.1, 1.1], dtype=DT)),
    "quadrotor-relu": (lambda: ro.systems.Quadrotor6D(), [4], "relu",
                       ro.Box([0.0] * 3 + [-0.2] * 3, [0.3] * 3 + [0.2] * 3, dtype=DT)),
}


@pytest.mark.parametrize("method", ["ibp", "crown"])
@pytest.mark.parametrize("case", sorted(CASES))
def test_gradient_matches_central_differences(case, method):
    make_system, hidden, act, x0 = CASES[case]
    loop = _loop(make_system(), hidden, act, seed=3)
    goal = torch.full((loop.state_dim,), 2.0, dtype=DT)
    params = list(loop.controller.parameters())
    loss = box_loss(loop, x0, method, 2, goal)
    grads = torch.autograd.grad(loss, params)
    for p, g in zip(params, grads, strict=True):
        assert g is not None and g.shape == p.shape
        assert bool(torch.isfinite(g).all())
    # every parameter tensor receives a non-zero gradient
    assert all(float(g.abs().sum()) > 0 for g in grads), [float(g.abs().sum()) for g in grads]
    flat_fd, flat_an = [], []
    with torch.no_grad():
        for p, g in zip(params, grads, strict=True):
            for i in range(p.numel()):
                old = p.view(-1)[i].item()
                p.view(-1)[i] = old + EPS
                up = box_loss(loop, x0, method, 2, goal).item()
                p.view(-1)[i] = old - EPS
                dn = box_loss(loop, x0, method, 2, goal).item()
                p.view(-1)[i] = old
                flat_fd.append((up - dn) / (2 * EPS))
                flat_an.append(g.view(-1)[i].item())
    fd, an = torch.tensor(flat_fd, dtype=DT), torch.tensor(flat_an, dtype=DT)
    err = (fd - an).abs()
    tol = 1e-5 * (1 + an.abs())
    assert bool((err <= tol).all()), f"max abs error {err.max().item()} at {int(err.argmax())}"


def test_partitioned_gradient_matches_central_differences():
    make_system, hidden, act, x0 = CASES["unicycle-tanh"]
    loop = _loop(make_system(), hidden, act, seed=5)
    goal = torch.tensor([1.0, 1.0, 0.0], dtype=DT)
    p = loop.controller[0].weight

    def loss_fn():
        return box_loss(loop, x0, "crown", 2, goal, partition=2)

    (g,) = torch.autograd.grad(loss_fn(), [p])
    with torch.no_grad():
        for i in range(0, p.numel(), 3):
            old = p.view(-1)[i].item()
            p.view(-1)[i] = old + EPS
            up = loss_fn().item()
            p.view(-1)[i] = old - EPS
            dn = loss_fn().item()
            p.view(-1)[i] = old
            fd = (up - dn) / (2 * EPS)
            assert abs(fd - g.view(-1)[i].item()) <= 1e-5 * (1 + abs(fd)), (i, fd, g.view(-1)[i].item())


def test_alpha_crown_differentiable_option():
    make_system, hidden, act, x0 = CASES["unicycle-relu"]
    loop = _loop(make_system(), hidden, act, seed=1)
    tube = ro.reach(loop, x0, 2, method="alpha-crown", steps=2, differentiable=True)
    loss = sum(b.width.sum() for b in tube[1:])
    grads = torch.autograd.grad(loss, list(loop.controller.parameters()))
    assert all(g is not None and bool(torch.isfinite(g).all()) for g in grads)
    assert any(float(g.abs().sum()) > 0 for g in grads)
    # the default alpha-CROWN returns detached certification bounds
    tube = ro.reach(loop, x0, 2, method="alpha-crown", steps=2)
    assert not tube[2].lower.requires_grad


def test_gradient_flows_to_initial_box():
    make_system, hidden, act, x0 = CASES["vdp-sigmoid"]
    loop = _loop(make_system(), hidden, act, seed=2)
    lo = x0.lower.clone().requires_grad_(True)
    up = x0.upper.clone().requires_grad_(True)
    tube = ro.reach(loop, ro.Box(lo, up), 2, method="crown")
    gl, gu = torch.autograd.grad(tube[-1].width.sum(), [lo, up])
    # widening the initial box widens the reachable box
    assert bool((gu >= -1e-12).all()) and bool((gl <= 1e-12).all())
    assert float(gu.sum() - gl.sum()) > 0
