"""The primitives continuous-time plants need (reciprocal, tan, exp): the same per-primitive checks as
``test_primitives.py`` on intervals inside each one's domain, a clear error outside it, and capture of the
operations that produce them (division by a state, integer powers, ``exp``, ``tan``)."""

from __future__ import annotations

import math

import pytest
import torch
from test_primitives import _tol, check_planes, dense_points

import reachopt as ro
from reachopt.errors import DomainError
from reachopt.graph.capture import capture
from reachopt.primitives import PRIMITIVES

DT = torch.float64
OPS = ["reciprocal", "tan", "exp"]


def domain_intervals(op: str, n: int = 400, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """Narrow, moderate, wide, degenerate and near-boundary intervals inside the domain of ``op``."""
    g = torch.Generator().manual_seed(seed)
    r = torch.rand(n, generator=g, dtype=DT)
    kind = torch.arange(n) % 4
    frac = torch.where(kind == 0, 10 ** (-8 + 5 * r), torch.where(kind == 1, r, torch.where(kind == 2, 0 * r, r)))
    if op == "reciprocal":
        lo = 10 ** (-4 + 6 * torch.rand(n, generator=g, dtype=DT))
        hi = lo * (1 + 1e3 * frac)
        sign = torch.where(torch.rand(n, generator=g, dtype=DT) < 0.5, -1.0, 1.0)
        return torch.where(sign > 0, lo, -hi), torch.where(sign > 0, hi, -lo)
    if op == "tan":
        branch = torch.randint(-3, 4, (n,), generator=g).to(DT)
        a = -math.pi / 2 + 1e-6 + (math.pi - 2e-6) * torch.rand(n, generator=g, dtype=DT)
        b = a + frac * (math.pi / 2 - 1e-6 - a)
        return branch * math.pi + a, branch * math.pi + b
    lo = -60 + 100 * torch.rand(n, generator=g, dtype=DT)
    return lo, lo + frac * 20


@pytest.mark.parametrize("op", OPS)
def test_default_relaxation_sound(op):
    l, u = domain_intervals(op)
    rel = PRIMITIVES[op].relax(l, u, {})
    check_planes(op, l, u, {}, *rel)


@pytest.mark.parametrize("op", OPS)
def test_relax_with_random_slopes_sound(op):
    l, u = domain_intervals(op, seed=1)
    g = torch.Generator().manual_seed(2)
    k_l, k_u = 4 * torch.randn(l.shape, generator=g, dtype=DT), 4 * torch.randn(l.shape, generator=g, dtype=DT)
    rec = PRIMITIVES[op]
    check_planes(op, l, u, {}, *rec.relax_with_slopes(l, u, *rec.project_slopes(l, u, k_l, k_u), {}))


@pytest.mark.parametrize("op", OPS)
def test_interval_contains_samples_and_is_attained(op):
    l, u = domain_intervals(op, seed=3)
    rec = PRIMITIVES[op]
    lo, hi = rec.interval(l, u, {})
    x = dense_points(l, u, m=1000)
    x = torch.minimum(torch.maximum(x, l[:, None]), u[:, None])  # the zero point of dense_points, clipped
    fx = rec.forward(x, {})
    assert bool((fx >= lo[:, None] - _tol(fx)).all()) and bool((fx <= hi[:, None] + _tol(fx)).all())
    # monotone on the domain: the ends are attained exactly at the interval's ends
    assert torch.allclose(torch.minimum(rec.forward(l, {}), rec.forward(u, {})), lo)
    assert torch.allclose(torch.maximum(rec.forward(l, {}), rec.forward(u, {})), hi)


@pytest.mark.parametrize("op", OPS)
def test_degenerate_intervals_exact(op):
    l, _ = domain_intervals(op, seed=4)
    rel = PRIMITIVES[op].relax(l, l.clone(), {})
    f = PRIMITIVES[op].forward(l, {})
    scale = 1e-9 * (1 + f.abs())
    assert bool(((rel.k_l * l + rel.b_l - f).abs() <= scale).all())
    assert bool(((rel.k_u * l + rel.b_u - f).abs() <= scale).all())


@pytest.mark.parametrize("op, lo, hi, match", [
    ("reciprocal", -1.0, 2.0, "contain 0"),
    ("reciprocal", 0.0, 1.0, "contain 0"),
    ("reciprocal", -1.0, 0.0, "contain 0"),
    ("reciprocal", 0.0, 0.0, "contain 0"),
    ("tan", 1.0, 2.0, "pole"),
    ("tan", -2.0, -1.0, "pole"),
    ("tan", 0.0, 7.0, "pole"),
    ("exp", 0.0, 1000.0, "overflows"),
])
def test_outside_domain_raises(op, lo, hi, match):
    l, u = torch.tensor([0.5, lo], dtype=DT), torch.tensor([0.6, hi], dtype=DT)
    rec = PRIMITIVES[op]
    for call in (lambda: rec.interval(l, u, {}), lambda: rec.relax(l, u, {}),
                 lambda: rec.relax_with_slopes(l, u, torch.ones_like(l), torch.ones_like(l), {})):
        with pytest.raises(DomainError, match=match):
            call()


def test_division_by_an_interval_with_zero_raises_in_bounds():
    """Bounding ``x / y`` over a box where ``y`` can vanish is an error, for IBP and CROWN alike."""
    step = ro.System.from_function(lambda x, u: torch.stack([x[:, 0] / x[:, 1], x[:, 1]], 1) + u, state_dim=2,
                                   control_dim=2)
    loop = ro.ClosedLoop(step, ro.policies.MLP(2, [4], 2)).double()
    for method in ("ibp", "crown"):
        with pytest.raises(DomainError, match="contain 0"):
            ro.reach(loop, ro.Box([0.5, -0.1], [0.6, 0.2], dtype=DT), 1, method=method)
        tube = ro.reach(loop, ro.Box([0.5, 0.1], [0.6, 0.2], dtype=DT), 1, method=method)
        assert bool(torch.isfinite(tube[1].lower).all())


class _Ops(torch.nn.Module):
    def forward(self, x):
        a, b = x[:, 0], x[:, 1]
        return torch.stack([a / b, 2.0 / b, a ** 3, b ** -2, a ** 5, torch.exp(a), torch.tan(b), b.reciprocal(),
                            a * b * a * b, torch.sin(a - b), a ** 0 + b], 1)


def test_capture_of_plant_operations_is_exact():
    graph = capture(_Ops(), 2)
    counts = graph.op_counts()
    assert counts["reciprocal"] >= 3 and counts["exp"] == 1 and counts["tan"] == 1
    x = torch.tensor([[0.3, 0.7], [1.2, -0.4], [-2.0, 1.5]], dtype=DT)
    assert torch.allclose(graph.forward(x), _Ops()(x), rtol=1e-12, atol=1e-12)


def test_fractional_powers_refused():
    from reachopt.errors import UnsupportedOperationError

    class Root(torch.nn.Module):
        def forward(self, x):
            return x ** 2.5

    with pytest.raises(UnsupportedOperationError, match="integer exponents"):
        capture(Root(), 2)
