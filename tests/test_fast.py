"""The fast CROWN path (planned steps, whole-reach gradients): the reference's boxes and gradients, and sound.

Reference: [`crown_bounds`][reachopt.bounds.crown.crown_bounds] differentiated by autograd (``CROWN(fast=False)``).
Every backward strategy of the fast path is checked: batched state Jacobians (from autograd's stacked cotangents,
or from the one-sweep [`step_jacobian`][reachopt.bounds.jacobian.step_jacobian]) and one VJP per step.
"""

from __future__ import annotations

import pytest
import torch
from problem_helpers import perturbed_problem

import reachopt as ro
from reachopt.bounds.crown import crown_bounds
from reachopt.bounds.fast import FastCrown, crown_plan
from reachopt.verifiers.core import CROWN
from reachopt.workflows.reach_problems import REACH_PROBLEMS

# these tests compare the fast path's arithmetic with the reference's; outward rounding is tested apart
pytestmark = pytest.mark.usefixtures("round_to_nearest")

DT = torch.float64
N_SAMPLES = 10_000


def _perturbed(name: str, seed: int, dtype=DT) -> tuple[ro.ClosedLoop, ro.Box]:
    return perturbed_problem(name, seed, dtype)


def _loss(tube: ro.ReachTube) -> torch.Tensor:
    """A training-like loss on every box: widths, products of widths, distance of centres to a point."""
    return sum(b.width.sum() + b.width[:2].prod() + (b.center - 0.3).norm() for b in tube[1:])


def _rel(a: torch.Tensor, b: torch.Tensor) -> float:
    a, b = a.detach(), b.detach()
    return float((a - b).abs().max() / (1.0 + b.abs().max()))


def _grads(loop, x0, horizon, method, **opts):
    tube = ro.reach(loop, x0, horizon, method=method, **opts)
    return tube, torch.autograd.grad(_loss(tube), list(loop.controller.parameters()))


def _force_backward(monkeypatch, batched: bool | str) -> None:
    """Make the eager backward batched (one pass for all steps) or sequential whatever the problem's size;
    ``"sweep"``: batched with the sweep's Jacobians wherever the plan allows them, ``True``: with autograd's."""
    monkeypatch.setattr(FastCrown, "batched_work", 10**15 if batched else -1)
    monkeypatch.setattr(FastCrown, "batched_elements", 10**15)
    monkeypatch.setattr(FastCrown, "sweep_outputs", 0 if batched == "sweep" else 10**9)
    monkeypatch.setattr(FastCrown, "sweep_rows", 0 if batched == "sweep" else 10**9)


def _assert_fast_matches_reference(loop, x0, horizon: int, box_tol: float, grad_tol: float) -> None:
    """The fast path's boxes and weight gradients are the reference's, within the given relative tolerances."""
    ref, g_ref = _grads(loop, x0, horizon, CROWN(fast=False))
    fast, g_fast = _grads(loop, x0, horizon, CROWN(fast=True))
    for a, b in zip(ref, fast, strict=True):
        assert _rel(b.lower, a.lower) <= box_tol and _rel(b.upper, a.upper) <= box_tol
    for a, b in zip(g_ref, g_fast, strict=True):
        assert _rel(b, a) <= grad_tol


@pytest.mark.parametrize("name", sorted(REACH_PROBLEMS))
def test_fast_boxes_equal_reference(name):
    loop, x0 = _perturbed(name, 1)
    ref = ro.reach(loop, x0, 4, method=CROWN(fast=False))
    fast = ro.reach(loop, x0, 4, method=CROWN(fast=True))
    for a, b in zip(ref, fast, strict=True):
        assert _rel(b.lower, a.lower) <= 1e-12 and _rel(b.upper, a.upper) <= 1e-12


@pytest.mark.parametrize("batched", [True, "sweep", False], ids=["batched", "sweep", "sequential"])
@pytest.mark.parametrize("name", sorted(REACH_PROBLEMS))
def test_fast_gradients_equal_reference_autograd(name, batched, monkeypatch):
    _force_backward(monkeypatch, batched)
    loop, x0 = _perturbed(name, 2)
    _, ref = _grads(loop, x0, 4, CROWN(fast=False))
    _, fast = _grads(loop, x0, 4, CROWN(fast=True))
    assert all(float(g.abs().sum()) > 0 for g in ref)
    for g_ref, g_fast in zip(ref, fast, strict=True):
        assert _rel(g_fast, g_ref) <= 1e-10


@pytest.mark.parametrize("batched", [True, "sweep", False], ids=["batched", "sweep", "sequential"])
def test_fast_gradients_partition_and_initial_box(batched, monkeypatch):
    """Cells of a partition in the batch dimension, and the gradient w.r.t. a differentiable X_0."""
    _force_backward(monkeypatch, batched)
    loop, x0 = _perturbed("unicycle", 3)
    lo, up = x0.lower.clone().requires_grad_(True), x0.upper.clone().requires_grad_(True)
    results = []
    for fast in (False, True):
        tube = ro.reach(loop, ro.Box(lo, up), 3, method=CROWN(fast=fast), partition=(2, 1, 2))
        loss = _loss(tube) + sum(c.width.sum() for c in tube.cells[1:])
        results.append(torch.autograd.grad(loss, [lo, up, *loop.controller.parameters()]))
    for g_ref, g_fast in zip(*results, strict=True):
        assert _rel(g_fast, g_ref) <= 1e-10


@pytest.mark.parametrize("batched", [None, "sweep"], ids=["default", "sweep"])
def test_fast_backward_twice_and_on_part_of_the_tube(batched, monkeypatch):
    if batched is not None:
        _force_backward(monkeypatch, batched)
    loop, x0 = _perturbed("double-integrator", 4)
    params = list(loop.controller.parameters())
    tube = ro.reach(loop, x0, 5, method=CROWN(fast=True))
    ref_tube = ro.reach(loop, x0, 5, method=CROWN(fast=False))
    first = torch.autograd.grad(tube[2].width.sum(), params, retain_graph=True)  # only R_1, R_2 get cotangents
    second = torch.autograd.grad(_loss(tube), params)
    ref_first = torch.autograd.grad(ref_tube[2].width.sum(), params, retain_graph=True)
    ref_second = torch.autograd.grad(_loss(ref_tube), params)
    for a, b in zip(first + second, ref_first + ref_second, strict=True):
        assert _rel(a, b) <= 1e-10


@pytest.mark.parametrize("batched", [True, "sweep", False], ids=["batched", "sweep", "sequential"])
def test_fast_stepper_gradients_equal_reference(batched, monkeypatch):
    """The per-step interface (one autograd node per step, a head node for the weights), used outside ``reach``."""
    _force_backward(monkeypatch, batched)
    loop, x0 = _perturbed("unicycle", 9)
    params = list(loop.controller.parameters())
    grads = []
    for fast in (False, True):
        step = CROWN(fast=fast).stepper(loop, DT, "cpu")
        box, boxes = x0, []
        for _ in range(3):
            box = step(box).box
            boxes.append(box)
        loss = sum(b.width.sum() + (b.center - 0.3).norm() for b in boxes)
        grads.append(torch.autograd.grad(loss, params, retain_graph=True) + torch.autograd.grad(loss, params))
    for g_ref, g_fast in zip(*grads, strict=True):
        assert _rel(g_fast, g_ref) <= 1e-10
    with torch.no_grad():
        out = CROWN(fast=True).stepper(loop, DT, "cpu")(x0).box
    assert not out.lower.is_inference()
    out.lower.add_(0.0)  # an ordinary tensor: in-place updates are allowed


def test_fast_without_gradients_records_nothing():
    loop, x0 = _perturbed("pendulum", 5)
    with torch.no_grad():
        tube = ro.reach(loop, x0, 3, method=CROWN(fast=True))
    assert all(b.lower.grad_fn is None and not b.lower.requires_grad for b in tube)
    ref = ro.reach(loop, x0, 3, method=CROWN(fast=False))
    assert torch.allclose(tube[-1].upper, ref[-1].upper.detach(), rtol=0, atol=1e-12)


def test_fast_float32_matches_reference():
    loop, x0 = _perturbed("unicycle", 6, dtype=torch.float32)
    _assert_fast_matches_reference(loop, x0, 6, box_tol=1e-6, grad_tol=1e-4)


def test_plan_step_equals_crown_bounds_on_random_boxes():
    """The plan on its own, on boxes of every scale (wide boxes make sin/cos relax over periods)."""
    gen = torch.Generator().manual_seed(7)
    for name in sorted(REACH_PROBLEMS):
        loop, x0 = _perturbed(name, 7)
        concrete = loop.graph.materialize(DT, "cpu")
        plan = crown_plan(loop.graph)
        c = x0.center + torch.randn(8, x0.dim, generator=gen, dtype=DT) * x0.width
        r = x0.radius * torch.rand(8, 1, generator=gen, dtype=DT) * 20
        ref = crown_bounds(concrete, c - r, c + r)
        got = plan.bounds(plan.tensors(concrete), c - r, c + r)
        assert _rel(got[0], ref[0]) <= 1e-12 and _rel(got[1], ref[1]) <= 1e-12


@pytest.mark.parametrize("name", sorted(REACH_PROBLEMS))
def test_fast_path_is_sound(name):
    """No sampled trajectory (10^4 plus every corner) leaves a fast-path box, with a partition too."""
    loop, x0 = _perturbed(name, 8)
    _assert_contains_samples(loop, x0, 3, N_SAMPLES, 8, name)


def _assert_contains_samples(loop, x0, horizon: int, samples: int, seed: int, name: str) -> None:
    """No sampled trajectory (plus every corner) leaves a fast-path box, without and with a partition."""
    traj = ro.simulate(loop, x0, horizon, samples, generator=torch.Generator().manual_seed(seed),
                       include_corners=True)
    for partition in (None, 2):
        tube = ro.reach(loop, x0, horizon, method=CROWN(fast=True), partition=partition)
        for t, box in enumerate(tube):
            tol = 1e-9 * (1.0 + float(torch.maximum(box.lower.abs(), box.upper.abs()).max().detach()))
            inside = box.detach().contains(traj[t], tol=tol)
            assert bool(inside.all()), f"{name} partition={partition}: a trajectory escapes R_{t}"


def test_compile_refused_for_continuous_time_plants():
    """Compiled kernels cannot trace validated integration: a clear ConfigError, not a tracing failure."""
    from reachopt.errors import ConfigError

    loop, x0 = REACH_PROBLEMS["unicycle-ct"].build(seed=0, dtype=torch.float32)
    with pytest.raises(ConfigError, match="continuous-time"):
        ro.reach(loop, x0, 1, method="crown", compile=True)
    tube = ro.reach(loop, x0, 1, method="crown", fast=True)  # the eager fast path bounds it
    assert tube.enclosures is not None and len(tube) == 2


def test_grouped_sines_and_cosines_relax_as_their_members():
    """``SinCos`` (the plan's relaxation of a sine and a cosine side by side) gives each member's own planes and
    range, on narrow and wide intervals (over several periods), and the planes hold at sampled points."""
    from reachopt.primitives.trig import Cos, Sin, SinCos

    gen = torch.Generator().manual_seed(3)
    centre = torch.randn(64, 1, 4, generator=gen, dtype=DT) * 4
    width = torch.rand(64, 1, 4, generator=gen, dtype=DT) * torch.tensor([0.01, 1.0, 7.0, 20.0], dtype=DT)
    l, u = centre - width, centre + width
    cos = torch.tensor([0.0, 1.0, 1.0, 0.0], dtype=DT)
    params = {"cos": cos, "phase": cos * (torch.pi / 2)}
    rel, (lo, up) = SinCos().relax_interval(l, u, params)
    for j, prim in enumerate((Sin(), Cos(), Cos(), Sin())):
        ref, (ref_lo, ref_up) = prim.relax_interval(l[..., j:j + 1], u[..., j:j + 1], {})
        for a, b in zip(rel, ref, strict=True):
            assert torch.equal(a[..., j:j + 1], b)
        assert torch.equal(lo[..., j:j + 1], ref_lo) and torch.equal(up[..., j:j + 1], ref_up)
    x = l + (u - l) * torch.rand(256, 64, 1, 4, generator=gen, dtype=DT)
    fx = torch.where(cos > 0.5, torch.cos(x), torch.sin(x))
    tol = 1e-12
    assert bool((rel.k_l * x + rel.b_l <= fx + tol).all()) and bool((fx <= rel.k_u * x + rel.b_u + tol).all())
    assert bool((lo <= fx + tol).all()) and bool((fx <= up + tol).all())


@pytest.mark.parametrize("name", sorted(REACH_PROBLEMS))
def test_factored_coefficients_equal_reference(name, monkeypatch):
    """Every relaxation met by shared coefficients kept factored (the rule for large batches, forced here)."""
    from reachopt.bounds import plan as plan_module

    monkeypatch.setattr(plan_module, "FACTORED_MIN", 0)
    _force_backward(monkeypatch, True)
    loop, x0 = _perturbed(name, 10)
    _assert_fast_matches_reference(loop, x0, 4, box_tol=1e-12, grad_tol=1e-10)
    concrete, plan = loop.graph.materialize(DT, "cpu"), crown_plan(loop.graph)
    c = x0.center + torch.randn(8, x0.dim, generator=torch.Generator().manual_seed(10), dtype=DT) * x0.width
    got, want = plan.bounds(plan.tensors(concrete), c - x0.radius, c + x0.radius), crown_bounds(
        concrete, c - x0.radius, c + x0.radius)
    assert _rel(got[0], want[0]) <= 1e-12 and _rel(got[1], want[1]) <= 1e-12
    _assert_contains_samples(loop, x0, 4, 2_000, 10, name)  # and sampled: no trajectory leaves a box


def test_batched_jacobians_fall_back_to_replicated_rows(monkeypatch):
    """Where the backward over stacked cotangents fails, the state Jacobians come from replicated rows instead."""
    from reachopt.bounds import fast as fast_module

    grad = torch.autograd.grad

    def refuse_batched(*args, **kwargs):
        if kwargs.get("is_grads_batched"):
            raise RuntimeError("no batching rule (simulated)")
        return grad(*args, **kwargs)

    calls = []
    replicated = fast_module._replicated_jacobians
    monkeypatch.setattr(fast_module, "_replicated_jacobians", lambda *a: calls.append(1) or replicated(*a))
    monkeypatch.setattr(fast_module.torch.autograd, "grad", refuse_batched)
    _force_backward(monkeypatch, True)
    loop, x0 = _perturbed("unicycle", 11)
    lo, up = x0.lower.clone().requires_grad_(True), x0.upper.clone().requires_grad_(True)
    results = []
    for fast in (False, True):
        tube = ro.reach(loop, ro.Box(lo, up), 3, method=CROWN(fast=fast))
        results.append(torch.autograd.grad(_loss(tube), [lo, up, *loop.controller.parameters()]))
    assert calls, "the fallback did not run"
    for g_ref, g_fast in zip(*results, strict=True):
        assert _rel(g_fast, g_ref) <= 1e-10
