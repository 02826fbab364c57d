"""The closed-form interval of sine and cosine: exact, sound in exact arithmetic, and the generic engine's.

[`Sin.interval`][reachopt.primitives.trig.Sin.interval] decides in closed form whether a maximum or minimum lies in
``[l, u]``; these tests compare it with the generic range (the stationary points of ``f(x) - 0 x``) bit for bit and
with 60-digit mpmath, on intervals whose ends sit a few ulp from an extremum, narrow and several periods wide.
"""

from __future__ import annotations

import math

import mpmath as mp
import pytest
import torch

from reachopt.primitives.base import Elementwise
from reachopt.primitives.rounding import widen_interval
from reachopt.primitives.trig import Cos, Sin, SinCos

mp.mp.dps = 60


def _intervals(dtype: torch.dtype, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    centers = 30 * torch.randn(3000, generator=g, dtype=dtype)
    widths = 10 ** (-12 + 14 * torch.rand(3000, generator=g, dtype=dtype))
    extrema = (math.pi / 2) * torch.arange(-40, 41, dtype=dtype)  # ends on (the floats nearest) the extrema
    near = torch.cat([torch.nextafter(extrema, extrema - 1), extrema, torch.nextafter(extrema, extrema + 1)])
    lo = torch.cat([centers - widths / 2, near, near - 0.5])
    up = torch.cat([centers + widths / 2, near + 0.5, near])
    return lo, up


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("record", [Sin(), Cos()], ids=["sin", "cos"])
def test_closed_form_equals_the_generic_range(record, dtype):
    lo, up = _intervals(dtype)
    got = record.interval(lo, up, {})
    want = Elementwise.interval(record, lo, up, {})
    assert torch.equal(got[0], want[0]) and torch.equal(got[1], want[1])


def test_grouped_sines_and_cosines_use_each_members_phase():
    lo, up = _intervals(torch.float64, seed=1)
    cos = (torch.arange(lo.shape[0]) % 2).to(lo.dtype)
    params = {"cos": cos, "phase": cos * (math.pi / 2)}
    got = SinCos().interval(lo, up, params)
    for which, record in ((0, Sin()), (1, Cos())):
        rows = cos == which
        want = record.interval(lo[rows], up[rows], {})
        assert torch.equal(got[0][rows], want[0]) and torch.equal(got[1][rows], want[1])


@pytest.mark.parametrize("name", ["sin", "cos"])
def test_widened_range_holds_in_exact_arithmetic(name):
    record, f = (Sin(), mp.sin) if name == "sin" else (Cos(), mp.cos)
    lo, up = _intervals(torch.float64, seed=2)
    keep = torch.arange(0, lo.shape[0], 7)  # a sample of every kind of interval (mpmath is slow)
    lo, up = lo[keep], up[keep]
    r_lo, r_up = widen_interval(*record.interval(lo, up, {}))
    for a, b, rl, ru in zip(lo.tolist(), up.tolist(), r_lo.tolist(), r_up.tolist(), strict=True):
        a, b = mp.mpf(a), mp.mpf(b)
        # the exact range: the ends, and the extrema pi/2 + k pi inside
        shift = mp.pi / 2 if name == "sin" else mp.mpf(0)
        k0, k1 = int(mp.ceil((a - shift) / mp.pi)), int(mp.floor((b - shift) / mp.pi))
        values = [f(a), f(b)] + [f(shift + k * mp.pi) for k in range(k0, min(k1, k0 + 3) + 1)]
        assert mp.mpf(rl) <= min(values) and max(values) <= mp.mpf(ru), (a, b)


def test_unbounded_and_nan_intervals():
    lo = torch.tensor([-math.inf, 0.0, math.nan], dtype=torch.float64)
    up = torch.tensor([0.0, math.inf, 1.0], dtype=torch.float64)
    r_lo, r_up = Sin().interval(lo, up, {})
    assert r_lo[:2].tolist() == [-1.0, -1.0] and r_up[:2].tolist() == [1.0, 1.0]
    assert math.isnan(r_lo[2]) and math.isnan(r_up[2])


def test_gradient_flows_through_the_end_values_only():
    lo = torch.tensor([0.1, 1.0], dtype=torch.float64, requires_grad=True)
    up = torch.tensor([0.3, 2.0], dtype=torch.float64, requires_grad=True)
    r_lo, r_up = Sin().interval(lo, up, {})
    (r_lo.sum() + r_up.sum()).backward()
    # [0.1, 0.3]: lo = sin(0.1), hi = sin(0.3); [1, 2] holds the maximum (a constant 1), and lo = sin(1)
    assert torch.allclose(lo.grad, torch.tensor([math.cos(0.1), math.cos(1.0)], dtype=torch.float64))
    assert torch.allclose(up.grad, torch.tensor([math.cos(0.3), 0.0], dtype=torch.float64))
