"""The float64 relaxations and intervals of every primitive hold in exact arithmetic (60-digit mpmath).

A relaxation ``k_l x + b_l <= f(x) <= k_u x + b_u`` on ``[l, u]`` computed in float64 and rounded outward
([reachopt.primitives.rounding][]) is checked at the ends, on a grid, and at the true stationary points of
``f(x) - k x`` (found by bisection of ``f'(x) - k`` in mpmath), for default slopes and for random (alpha-CROWN)
slopes; the interval must contain ``f`` at the same points. Intervals range from a few ulp wide to several periods.
"""

from __future__ import annotations

import mpmath as mp
import pytest
import torch

from reachopt.primitives import PRIMITIVES, Relaxation
from reachopt.primitives.rounding import outward_rounding, widen_interval, widen_relaxation

DT = torch.float64
mp.mp.dps = 60

FUNCTIONS = {  # f, f', domain for the random intervals
    "sin": (mp.sin, mp.cos, (-7.0, 7.0)),
    "cos": (mp.cos, lambda x: -mp.sin(x), (-7.0, 7.0)),
    "tanh": (mp.tanh, lambda x: 1 - mp.tanh(x) ** 2, (-6.0, 6.0)),
    "sigmoid": (lambda x: 1 / (1 + mp.exp(-x)), lambda x: mp.exp(-x) / (1 + mp.exp(-x)) ** 2, (-8.0, 8.0)),
    "exp": (mp.exp, mp.exp, (-5.0, 3.0)),
    "tan": (mp.tan, lambda x: 1 / mp.cos(x) ** 2, (-1.4, 1.4)),
    "reciprocal": (lambda x: 1 / x, lambda x: -1 / x**2, (0.05, 4.0)),
    "square": (lambda x: x * x, lambda x: 2 * x, (-3.0, 3.0)),
    "relu": (lambda x: max(x, 0), lambda x: mp.mpf(1 if x > 0 else 0), (-2.0, 2.0)),
    "abs": (abs, lambda x: mp.mpf(1 if x > 0 else -1), (-2.0, 2.0)),
}


def _intervals(domain: tuple[float, float], seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Intervals of widths from 1e-14 to the whole domain (and a few ulp), inside the domain."""
    g = torch.Generator().manual_seed(seed)
    a, b = domain
    centers = a + (b - a) * torch.rand(40, generator=g, dtype=DT)
    widths = 10 ** (-14 + 15 * torch.rand(40, generator=g, dtype=DT))
    lo = torch.maximum(centers - widths / 2, torch.tensor(a, dtype=DT))
    up = torch.minimum(torch.maximum(centers + widths / 2, torch.nextafter(lo, torch.tensor(b, dtype=DT))),
                       torch.tensor(b, dtype=DT))
    return lo, up


def _stationary(df, k, lo, up) -> list:
    """Points of ``[lo, up]`` where ``f' - k`` changes sign, refined by bisection in mpmath."""
    grid = [lo + (up - lo) * mp.mpf(i) / 256 for i in range(257)]
    vals = [df(x) - k for x in grid]
    out = []
    for x0, x1, v0, v1 in zip(grid, grid[1:], vals, vals[1:], strict=False):
        if v0 == 0 or (v0 < 0) == (v1 < 0):
            continue
        for _ in range(200):
            mid = (x0 + x1) / 2
            if (df(mid) - k < 0) == (v0 < 0):
                x0 = mid
            else:
                x1 = mid
        out.append((x0 + x1) / 2)
    return out


def _violation(f, df, rel, iv, i: int) -> mp.mpf:
    """The largest amount by which the relaxation or interval of element ``i`` fails at the test points."""
    lo, up = mp.mpf(rel.l[i]), mp.mpf(rel.u[i])
    kl, bl, ku, bu = (mp.mpf(t[i]) for t in (rel.k_l, rel.b_l, rel.k_u, rel.b_u))
    ilo, iup = mp.mpf(iv[0][i]), mp.mpf(iv[1][i])
    pts = [lo + (up - lo) * mp.mpf(j) / 64 for j in range(65)] + _stationary(df, kl, lo, up)
    pts += _stationary(df, ku, lo, up) + _stationary(df, 0, lo, up)
    worst = mp.mpf(0)
    for x in pts:
        fx = f(x)
        worst = max(worst, kl * x + bl - fx, fx - (ku * x + bu), ilo - fx, fx - iup)
    return worst


class _Rel:
    def __init__(self, l, u, rel: Relaxation):
        self.l, self.u = l.tolist(), u.tolist()
        self.k_l, self.b_l, self.k_u, self.b_u = (t.tolist() for t in rel)


def _relaxation(name: str, lo, up, slopes: bool, seed: int):
    prim = PRIMITIVES[name]
    rel, iv = prim.relax_interval(lo, up, {})
    if slopes:  # alpha-CROWN's relaxations: any slopes, offsets from the primitive
        g = torch.Generator().manual_seed(seed)
        k_l, k_u = (rel.k_l + torch.randn(lo.shape, generator=g, dtype=DT) * 0.3,
                    rel.k_u + torch.randn(lo.shape, generator=g, dtype=DT) * 0.3)
        rel = prim.relax_with_slopes(lo, up, *prim.project_slopes(lo, up, k_l, k_u), {})
    iv = widen_interval(*iv)
    return _Rel(lo, up, widen_relaxation(rel, ((lo, up),), iv)), [t.tolist() for t in iv]


@pytest.mark.parametrize("slopes", [False, True], ids=["default", "alpha"])
@pytest.mark.parametrize("name", sorted(FUNCTIONS))
def test_relaxations_hold_in_exact_arithmetic(name, slopes):
    f, df, domain = FUNCTIONS[name]
    lo, up = _intervals(domain, seed=len(name))
    rel, iv = _relaxation(name, lo, up, slopes, seed=3)
    worst = max(_violation(f, df, rel, iv, i) for i in range(lo.numel()))
    assert worst <= 0, f"{name}: a plane or the interval misses f by {mp.nstr(worst, 5)}"


def test_bilinear_planes_hold_in_exact_arithmetic():
    """McCormick planes (default and mixed, as the MILP uses them) with rounded offsets, at the box's corners (a
    bilinear function's extremes over a box of planes' gaps are at corners)."""
    g = torch.Generator().manual_seed(0)
    lx, ly = torch.randn(50, generator=g, dtype=DT) * 3, torch.randn(50, generator=g, dtype=DT) * 3
    ux, uy = lx + torch.rand(50, generator=g, dtype=DT) * 2, ly + torch.rand(50, generator=g, dtype=DT) * 2
    prim = PRIMITIVES["mul"]
    t = torch.rand(50, generator=g, dtype=DT)
    iv = widen_interval(*prim.interval(lx, ux, ly, uy))
    for rel in (prim.relax(lx, ux, ly, uy), prim.relax_mixed(lx, ux, ly, uy, t, 1 - t)):
        rel = widen_relaxation(rel, ((lx, ux), (ly, uy)), iv)
        vals = [r.tolist() for r in (*rel, lx, ux, ly, uy, *iv)]
        for al, cl, el, au, cu, eu, a, b, c, d, ilo, iup in zip(*vals, strict=True):
            for x in (mp.mpf(a), mp.mpf(b)):
                for y in (mp.mpf(c), mp.mpf(d)):
                    assert al * x + cl * y + el <= x * y <= au * x + cu * y + eu
                    assert ilo <= x * y <= iup


def test_outward_rounding_can_be_switched_off_for_comparisons():
    lo = torch.tensor([0.1], dtype=DT)
    with outward_rounding(False):
        assert widen_interval(lo, lo)[0] == lo
    assert widen_interval(lo, lo)[0] < lo
    assert widen_interval(lo.float(), lo.float())[0] == lo.float()  # float32 (training) is not rounded
