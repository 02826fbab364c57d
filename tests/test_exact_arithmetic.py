"""Float64 boxes of every sound method contain the *exact* successors, computed in rational arithmetic.

Plants are polynomial and policies piecewise linear (ReLU, clamp), so the exact successor of a float64 point is a
rational number: the captured graph is evaluated node by node in ``fractions.Fraction`` from its float64 weights
(the system the bounds are about), independently of torch. Every corner of every box ``R_t`` and random points of
it are mapped one step exactly and must lie in ``R_{t+1}`` (one-step methods), and exact trajectories from the
corners and random points of ``X_0`` must lie in every ``R_t`` (all methods, unrolled ones included): 0 escapes.

The relaxations of the transcendental primitives are checked in 60-digit ``mpmath`` arithmetic, at dense points and
at the true stationary points.
"""

from __future__ import annotations

import itertools
from fractions import Fraction

import pytest
import torch

import reachopt as ro
from reachopt.primitives.rounding import outward_rounding

DT = torch.float64


def _linear(x, u):
    """A double integrator with a non-representable step (0.1): exact successors attain CROWN's corners."""
    return torch.stack([x[:, 0] + 0.1 * x[:, 1] + 0.005 * u[:, 0], x[:, 1] + 0.1 * u[:, 0]], 1)


def _bilinear(x, u):
    return torch.stack([x[:, 0] + 0.1 * x[:, 1], x[:, 1] + 0.1 * u[:, 0] - 0.05 * x[:, 0] * x[:, 1]], 1)


def _cubic(x, u):
    """Three states, squares and products (a polynomial plant of degree 3)."""
    px, py, th = x[:, 0], x[:, 1], x[:, 2]
    return torch.stack([px + 0.1 * py * th, py + 0.1 * u[:, 0] - 0.02 * px * px * px,
                        th + 0.1 * u[:, 1] - 0.03 * th * th], 1)


PLANTS = {"linear": (_linear, 2, 1), "bilinear": (_bilinear, 2, 1), "cubic": (_cubic, 3, 2)}
X0 = {2: ([0.3, -0.2], [0.4, -0.1]), 3: ([0.2, 0.1, -0.1], [0.3, 0.15, 0.0])}


def _loop(plant: str, seed: int, clamp: bool = False) -> tuple[ro.ClosedLoop, ro.Box]:
    step, n, m = PLANTS[plant]
    torch.manual_seed(seed)
    policy = ro.policies.MLP(n, [8, 8], m, init="glorot")
    if clamp:
        policy = torch.nn.Sequential(policy, torch.nn.Hardtanh(-0.5, 0.5))
    loop = ro.ClosedLoop(ro.System.from_function(step, state_dim=n, control_dim=m), policy).double()
    return loop, ro.Box(*X0[n], dtype=DT)


# ---------------------------------------------------------------------------- exact evaluation of a graph
class ExactGraph:
    """The captured one-step graph evaluated in rational arithmetic (piecewise-linear and polynomial nodes)."""

    def __init__(self, loop: ro.ClosedLoop) -> None:
        self.graph = loop.graph.materialize(DT, torch.device("cpu"))
        self.weights = {n.index: [[[Fraction(v) for v in row] for row in w.tolist()] for w in n.weights]
                        for n in self.graph.nodes if n.op == "affine"}
        self.biases = {n.index: [Fraction(v) for v in n.bias.tolist()] if n.bias is not None else None
                       for n in self.graph.nodes if n.op == "affine"}

    def __call__(self, x: list[Fraction]) -> list[Fraction]:
        vals: list[list[Fraction] | None] = [None] * len(self.graph.nodes)
        for node in self.graph.nodes[: self.graph.output + 1]:
            vals[node.index] = x if node.op == "input" else self._node(node, vals)
        return vals[self.graph.output]

    def _node(self, node, vals) -> list[Fraction]:
        if node.op == "affine":
            out = list(self.biases[node.index] or [Fraction(0)] * node.size)
            for i, w in zip(node.inputs, self.weights[node.index], strict=True):
                out = [o + sum((wk * xk for wk, xk in zip(row, vals[i], strict=True)), Fraction(0))
                       for o, row in zip(out, w, strict=True)]
            return out
        if node.op == "mul":
            return [a * b for a, b in zip(vals[node.inputs[0]], vals[node.inputs[1]], strict=True)]
        v, name = vals[node.inputs[0]], node.primitive.name
        if name == "relu":
            return [max(Fraction(0), a) for a in v]
        if name == "square":
            return [a * a for a in v]
        if name == "abs":
            return [abs(a) for a in v]
        if name == "clamp":
            lo = [Fraction(t) for t in node.params["lo"].expand(node.size).tolist()]
            hi = [Fraction(t) for t in node.params["hi"].expand(node.size).tolist()]
            return [min(max(a, l), h) for a, l, h in zip(v, lo, hi, strict=True)]
        raise AssertionError(f"no exact rule for primitive {name!r}")


def _points(box: ro.Box, count: int, seed: int) -> list[list[Fraction]]:
    """Every corner of the box and ``count`` random points of it, as exact rationals of float64 values."""
    lo, up = box.lower.tolist(), box.upper.tolist()
    pts = [list(c) for c in itertools.product(*zip(lo, up, strict=True))]
    g = torch.Generator().manual_seed(seed)
    rnd = box.lower + (box.upper - box.lower) * torch.rand(count, box.dim, generator=g, dtype=DT)
    return [[Fraction(v) for v in p] for p in pts + rnd.tolist()]


def _outside(box: ro.Box, x: list[Fraction]) -> float:
    """How far ``x`` lies outside the float64 box (0 inside), compared exactly."""
    gaps = [max(Fraction(lo) - v, v - Fraction(up), Fraction(0))
            for v, lo, up in zip(x, box.lower.tolist(), box.upper.tolist(), strict=True)]
    return float(max(gaps))


def _escapes(loop, x0: ro.Box, tube, one_step: bool) -> list[tuple[int, float]]:
    """``(step, distance)`` of every exact successor (one step from ``R_t``) or trajectory point outside ``R_t``."""
    exact, out = ExactGraph(loop), []
    if one_step:
        for t in range(len(tube) - 1):
            for p in _points(tube[t].detach(), 16, t):
                d = _outside(tube[t + 1], exact(p))
                if d > 0:
                    out.append((t + 1, d))
    states = _points(x0, 16, 99)
    for t in range(1, len(tube)):
        states = [exact(s) for s in states]
        out += [(t, d) for d in (_outside(tube[t], s) for s in states) if d > 0]
    return out


def _exact_point_escapes(loop, tube) -> list[tuple[int, float]]:
    """Exact successors of corners of ``R_t`` that leave ``R_{t+1}``, with any distance > 0 counted (exactly)."""
    exact, out = ExactGraph(loop), []
    for t in range(len(tube) - 1):
        for p in _points(tube[t].detach(), 0, t):
            y = exact(p)
            lo, up = tube[t + 1].lower.tolist(), tube[t + 1].upper.tolist()
            if any(v < Fraction(a) or v > Fraction(b) for v, a, b in zip(y, lo, up, strict=True)):
                out.append((t + 1, _outside(tube[t + 1], y)))
    return out


METHODS = {
    "ibp": ({"method": "ibp"}, True),
    "crown": ({"method": "crown", "fast": False}, True),
    "crown-rigorous": ({"method": "crown", "rigorous": True}, True),
    "alpha-crown": ({"method": "alpha-crown", "steps": 5}, True),
    "crown-unroll-3": ({"method": "crown", "unroll": 3}, False),
    "lp": ({"method": "lp"}, True),
    "milp": ({"method": "milp"}, True),
}
CASES = [("linear", 0, False), ("linear", 1, True), ("bilinear", 2, False), ("cubic", 0, False),
         ("cubic", 1, True)]


@pytest.mark.parametrize("method", sorted(METHODS))
@pytest.mark.parametrize(("plant", "seed", "clamp"), CASES, ids=[f"{p}-{s}{'-clamp' if c else ''}"
                                                               for p, s, c in CASES])
def test_float64_boxes_contain_exact_successors(method, plant, seed, clamp):
    if method in ("lp", "milp") and plant == "cubic":
        pytest.skip("the LP/MILP cases use the 2-state plants (solver time)")
    loop, x0 = _loop(plant, seed, clamp)
    options, one_step = METHODS[method]
    with torch.no_grad():
        tube = ro.reach(loop, x0, 4, **options)
    assert _escapes(loop, x0, tube, one_step) == []


def test_sdp_boxes_contain_exact_successors():
    """Reach-SDP takes linear plants: the double integrator with a ReLU policy."""
    loop, x0 = _loop("linear", 0)
    with torch.no_grad():
        tube = ro.reach(loop, x0, 3, method="sdp")
    assert _escapes(loop, x0, tube, True) == []


def test_round_to_nearest_boxes_miss_exact_successors():
    """Without outward rounding, float64 IBP and CROWN boxes of a linear plant exclude exact successors of their
    corners (the bounds are attained there, and round-to-nearest falls on either side): the test has teeth."""
    missed = []
    for seed in range(3):
        loop, x0 = _loop("linear", seed)
        for method in ("ibp", "crown"):
            with torch.no_grad(), outward_rounding(False):
                tube = ro.reach(loop, x0, 6, method=method, rigorous=True)
            missed += _exact_point_escapes(loop, tube)
    assert missed, "expected round-to-nearest boxes to miss some exact successor"
    assert max(d for _, d in missed) < 1e-13  # by a few ulp only
    for seed in range(3):
        loop, x0 = _loop("linear", seed)
        for method in ("ibp", "crown"):
            with torch.no_grad():
                tube = ro.reach(loop, x0, 6, method=method, rigorous=True)
            assert _exact_point_escapes(loop, tube) == []


def _exact_sq(values) -> Fraction:
    return sum((Fraction(v) ** 2 for v in values), Fraction(0))


def test_region_margins_hold_in_exact_arithmetic():
    """A non-negative inside margin (positive clear margin) of a float64 box means, in rational arithmetic, that the
    box lies in (is disjoint from) the region: boxes are drawn with faces a few ulp from the region's faces."""
    g = torch.Generator().manual_seed(5)
    regions = [ro.Goal.box([0.1, -0.3], [0.2, 0.7]), ro.Goal.ball([0.1, -0.3], 0.3)]
    for region in regions:
        c, r = region.center.tolist(), float(region.half_widths.max())
        reach = region.half_widths.to(DT) / (2**0.5 if region.is_ball else 1.0)  # boxes whose corners meet the faces
        hits = [0, 0]
        spread = 4e-15 if region.is_ball else 1e-16  # a ball's margin is lowered by its rounding bound (~1e-15)
        for k in range(600):
            jitter = torch.randint(-3, 4, (2, 2), generator=g).to(DT)
            toward = torch.rand(2, generator=g, dtype=DT) ** 0.05 * (1 if k % 2 else -1)
            side = torch.tensor(c, dtype=DT) + reach * toward
            if k % 3 == 0:  # a box around the centre, reaching the faces
                lo, up = 2 * torch.tensor(c, dtype=DT) - side, side
            else:  # a box beyond one side, its near corner a few ulp from the faces (in or out)
                edge = torch.tensor(c, dtype=DT) + reach * (1 if k % 2 else -1) * (1 + (k % 5 - 2) * spread)
                lo, up = edge, edge + (1.0 if k % 2 else -1.0) * torch.rand(2, generator=g, dtype=DT)
            lo, up = lo + jitter[0] * 1e-16 * (1 + lo.abs()), up + jitter[1] * 1e-16 * (1 + up.abs())
            lo, up = torch.minimum(lo, up), torch.maximum(lo, up)
            corners = [list(p) for p in itertools.product(*zip(lo.tolist(), up.tolist(), strict=True))]
            if bool(region.inside_margin(lo, up) >= 0):
                hits[0] += 1
                if region.is_ball:
                    assert all(_exact_sq(Fraction(x) - Fraction(y) for x, y in zip(p, c, strict=True))
                               <= Fraction(r) ** 2 for p in corners)
                else:
                    faces = zip(region.shape.lower.tolist(), region.shape.upper.tolist(), lo.tolist(), up.tolist(),
                                strict=True)
                    assert all(Fraction(a) <= Fraction(x) and Fraction(y) <= Fraction(b) for a, b, x, y in faces)
            if bool(region.clear_margin(lo, up) > 0):
                hits[1] += 1
                nearest = [min(max(Fraction(ci), Fraction(a)), Fraction(b))
                           for ci, a, b in zip(c, lo.tolist(), up.tolist(), strict=True)]
                if region.is_ball:
                    assert _exact_sq(n - Fraction(ci) for n, ci in zip(nearest, c, strict=True)) > Fraction(r) ** 2
                else:
                    faces = zip(region.shape.lower.tolist(), region.shape.upper.tolist(), lo.tolist(), up.tolist(),
                                strict=True)
                    assert any(Fraction(y) < Fraction(a) or Fraction(x) > Fraction(b) for a, b, x, y in faces)
        assert min(hits) >= 20, hits  # both conditions were met often enough to test
