"""The step Jacobian from one backward sweep (reachopt.bounds.jacobian) equals autograd's, on every primitive.

Reference: autograd's Jacobian of the same planned step, one backward per output coordinate, and autograd's
vector-Jacobian product for the weights (float64). The sweep relies on relaxations elementwise in their inputs'
bounds; a plan with flow nodes must refuse it.
"""

from __future__ import annotations

import pytest
import torch
from problem_helpers import perturbed_problem

import reachopt as ro
from reachopt.bounds.fast import FastCrown, crown_plan
from reachopt.bounds.jacobian import StepJacobian, step_jacobian
from reachopt.bounds.plan import step_vjp
from reachopt.workflows.reach_problems import REACH_PROBLEMS

# these tests compare the fast path's arithmetic with the reference's; outward rounding is tested apart
pytestmark = pytest.mark.usefixtures("round_to_nearest")

DT = torch.float64


def _autograd_jacobian(plan, tensors, lower, upper) -> torch.Tensor:
    """``[B, 2m, 2n]`` by one autograd backward per output coordinate (rows: lower' then upper')."""
    lo, up = lower.clone().requires_grad_(True), upper.clone().requires_grad_(True)
    out = torch.cat(plan.bounds(tensors, lo, up), -1)  # [B, 2m]
    rows = []
    for k in range(out.shape[1]):
        g_lo, g_up = torch.autograd.grad(out[:, k].sum(), (lo, up), retain_graph=True, allow_unused=True)
        g_lo = torch.zeros_like(lower) if g_lo is None else g_lo
        g_up = torch.zeros_like(upper) if g_up is None else g_up
        rows.append(torch.cat([g_lo, g_up], -1))
    return torch.stack(rows, 1)


def _boxes(x0: ro.Box, rows: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    """``rows`` random sub-boxes of ``x0`` (some thin, some as wide as ``x0``)."""
    gen = torch.Generator().manual_seed(seed)
    a = torch.rand(rows, x0.dim, generator=gen, dtype=DT)
    b = torch.rand(rows, x0.dim, generator=gen, dtype=DT)
    lo, hi = torch.minimum(a, b), torch.maximum(a, b)
    return x0.lower + lo * x0.width, x0.lower + hi * x0.width


def _check(loop: ro.ClosedLoop, x0: ro.Box, rows: int = 6, seed: int = 0) -> None:
    """Bounds, Jacobian and the weights' product (every tensor, the plant's constants too) against autograd."""
    plan = crown_plan(loop.graph)
    tensors = [t.detach() for t in plan.tensors(loop.graph.materialize(DT, "cpu"))]
    lower, upper = _boxes(x0, rows, seed)
    lo, up, jac = step_jacobian(plan, tensors, lower, upper)
    ref_lo, ref_up = plan.bounds(tensors, lower, upper)
    assert torch.allclose(lo, ref_lo, rtol=1e-12, atol=1e-12) and torch.allclose(up, ref_up, rtol=1e-12, atol=1e-12)
    ref = _autograd_jacobian(plan, tensors, lower, upper)
    assert jac.shape == ref.shape == (rows, 2 * plan.output_size, 2 * plan.input_size)
    assert float(ref.abs().sum()) > 0
    assert float((jac - ref).abs().max()) <= 1e-10 * (1 + float(ref.abs().max()))

    g = torch.randn(rows, 2 * plan.output_size, generator=torch.Generator().manual_seed(seed), dtype=DT)
    m = plan.output_size
    want = step_vjp(plan.bounds, tensors, lower, upper, g[:, :m], g[:, m:])[2]
    step = StepJacobian(plan, [t.clone().requires_grad_(True) for t in tensors], lower, upper)
    got = step.param_vjp(g)
    assert any(float(w.abs().sum()) > 0 for w in want)
    for a, b in zip(got, want, strict=True):
        assert a.shape == b.shape
        assert float((a - b).abs().max()) <= 1e-10 * (1 + float(b.abs().max()))
    # only the tensors that require gradients get them; the rest are zeros
    frozen = StepJacobian(plan, [t.clone().requires_grad_(i % 2 == 0) for i, t in enumerate(tensors)], lower, upper)
    for i, (a, b) in enumerate(zip(frozen.param_vjp(g), want, strict=True)):
        assert torch.equal(a, torch.zeros_like(b)) if i % 2 else float((a - b).abs().max()) <= 1e-10 * (
            1 + float(b.abs().max()))


@pytest.mark.parametrize("name", sorted(n for n in REACH_PROBLEMS if crown_plan(
    REACH_PROBLEMS[n].build(seed=0, dtype=DT)[0].graph).elementwise))
def test_step_jacobian_equals_autograd_on_every_problem(name):
    loop, x0 = perturbed_problem(name, 5, DT)
    _check(loop, x0)


def _mixed_step(x, u):
    """A plant that uses every elementwise primitive the capture knows (on domains where each is defined)."""
    a, b, c = x[:, 0], x[:, 1], x[:, 2]
    return torch.stack([
        a + 0.1 * torch.tanh(b) * u[:, 0] + 0.05 * torch.sigmoid(c),
        b + 0.1 * torch.exp(0.3 * a) - 0.05 * torch.abs(c) + 0.02 * b * torch.abs(b),
        c + 0.1 * torch.clamp(u[:, 0], -0.5, 0.5) + 0.05 / (2.0 + a) + 0.01 * torch.square(b)
        + 0.02 * torch.tan(0.3 * c) + 0.05 * torch.sin(a) * torch.cos(b),
    ], dim=1)


@pytest.mark.parametrize("activation", ["relu", "tanh", "sigmoid"])
def test_step_jacobian_equals_autograd_on_every_primitive(activation):
    system = ro.System.from_function(_mixed_step, state_dim=3, control_dim=1)
    policy = ro.policies.MLP(3, [8, 8], 1, activation=activation, generator=torch.Generator().manual_seed(3))
    loop = ro.ClosedLoop(system, policy).double()
    ops = {n.op for n in loop.graph.nodes}
    assert {"tanh", "sigmoid", "exp", "abs", "clamp", "reciprocal", "square", "tan", "sin", "cos", "mul",
            "mul_abs", activation} <= ops, ops
    _check(loop, ro.Box([-0.5, -0.5, -0.5], [0.5, 0.5, 0.5], dtype=DT), rows=5, seed=1)


def test_step_jacobian_refuses_flow_nodes():
    loop, x0 = perturbed_problem("unicycle-ct", 0, DT)
    plan = crown_plan(loop.graph)
    assert not plan.elementwise
    tensors = plan.tensors(loop.graph.materialize(DT, "cpu"))
    with pytest.raises(ValueError, match="elementwise"):
        step_jacobian(plan, tensors, x0.lower[None], x0.upper[None])
    assert not FastCrown(loop.graph, DT, "cpu").sweeps(10**6)  # the fast path keeps autograd's Jacobians there
