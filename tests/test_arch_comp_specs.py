"""Expressions of problem files (points, sound intervals, affine maps) and temporal properties on boxes."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from reachopt.errors import ConfigError
from reachopt.specs.expressions import parse_constraint, parse_expression
from reachopt.specs.temporal import TemporalProperty

EXPRESSIONS = [
    "x1 - x4 - 1.4 * x5 + 10",
    "sqrt(x3**2 + x4**2) - 0.2 - 2 * 0.001027 * sqrt(x1**2 + x2**2)",
    "sin(x1) * cos(x2 - x3) + x4 / (2 + x5**2)",
    "tan(x1 / 4) + exp(x2 / 3) - abs(x3) * tanh(x4)",
    "min(x1, x2, -x3) + max(x4, 0.5) - x5**3 + pi",
]


@settings(max_examples=60, deadline=None)
@given(st.sampled_from(EXPRESSIONS), st.lists(st.floats(-4, 4), min_size=5, max_size=5),
       st.lists(st.sampled_from([0.0, 1e-6, 0.01, 0.5, 3.0]), min_size=5, max_size=5))
def test_interval_evaluation_contains_every_sampled_value(text, centre, radius) -> None:
    expr = parse_expression(text, 5)
    c, r = np.asarray(centre), np.asarray(radius)
    lo, hi = expr.interval(c - r, c + r)
    gen = torch.Generator().manual_seed(1)
    pts = torch.as_tensor(c - r) + torch.rand(2000, 5, generator=gen, dtype=torch.float64) * torch.as_tensor(2 * r)
    pts = torch.cat([pts, torch.as_tensor(np.stack([c - r, c + r, c]))])
    vals = expr.points(pts).numpy()
    finite = np.isfinite(vals)
    assert np.all(vals[finite] >= lo) and np.all(vals[finite] <= hi)


def test_intervals_are_tight_for_a_monotone_expression_and_exact_for_points() -> None:
    expr = parse_expression("x1 - 2 * x2", 2)
    lo, hi = expr.interval([0.0, 0.0], [1.0, 1.0])
    assert -2 - 1e-12 <= lo <= -2 and 1 <= hi <= 1 + 1e-12
    lo, hi = parse_expression("sin(x1)", 1).interval([0.0], [math.pi])
    assert lo <= 0 and 1 <= hi <= 1 and lo > -1e-12


def test_affine_maps_and_their_refusals() -> None:
    a, b = parse_expression("(x3 - 20) / 40", 3).affine()
    np.testing.assert_allclose(a, [0, 0, 0.025])
    assert b == -0.5
    a, b = parse_expression("30", 5).affine()
    assert not a.any() and b == 30
    for text, why in [("x1 * x2", "multiplies"), ("sin(x1)", "calls sin"), ("1 / x1", "divides by a coordinate")]:
        with pytest.raises(ConfigError, match=why):
            parse_expression(text, 2).affine()


@pytest.mark.parametrize("text, why", [
    ("x1 +", "syntax error"), ("foo(x1)", "unsupported call"), ("x9", "unknown name 'x9'"),
    ("x1.real", "unsupported syntax"), ("__import__('os').system('true')", "unsupported"),
    ("x1 ** x2", "exponent"), ("sin", "is a function"), ("'a'", "unsupported constant"), ("[x1]", "unsupported"),
])
def test_bad_expressions_are_rejected_with_the_reason(text: str, why: str) -> None:
    with pytest.raises(ConfigError, match=why):
        parse_expression(text, 3)


def test_constraints_in_either_direction() -> None:
    c = parse_constraint("x1 - x4 >= 10 + 1.4 * x5", 6)
    x = torch.tensor([[100.0, 0, 0, 10, 30, 0]], dtype=torch.float64)
    assert float(c.points(x)[0]) == pytest.approx(100 - 10 - 10 - 42)
    flipped = parse_constraint("10 + 1.4 * x5 <= x1 - x4", 6)
    assert float(flipped.points(x)[0]) == pytest.approx(float(c.points(x)[0]))
    assert parse_constraint("x1 > 0", 1).strict and not c.strict
    with pytest.raises(ConfigError, match="one comparison"):
        parse_constraint("0 <= x1 <= 1", 1)


def _prop(items, n=2, horizon=1.0):
    return TemporalProperty.from_config(items, n, horizon)


def test_windows_select_sample_times_and_periods() -> None:
    p = _prop([{"kind": "inside", "box": {"x1": [0, 1]}, "at": [0.5, 1.0]}])
    c = p.clauses[0]
    assert c.sample_steps(0.05, 20) == list(range(10, 21))
    assert c.periods(0.05, 20) == list(range(10, 20))  # (0.45, 0.5) touches 0.5 only at its closed end
    final = _prop([{"kind": "inside", "box": {"x1": [0, 1]}, "at": "final"}]).clauses[0]
    assert final.sample_steps(0.1, 7) == [7] and final.periods(0.1, 7) == []
    sampled = _prop([{"kind": "avoid", "box": {"x1": [0, 1]}, "at": "all", "continuous": False}]).clauses[0]
    assert sampled.periods(1.0, 10) == [] and sampled.sample_steps(1.0, 10) == list(range(11))


def _boxes(values):
    return [(torch.tensor([[lo]], dtype=torch.float64), torch.tensor([[hi]], dtype=torch.float64)) for lo, hi in values]


def test_always_properties_need_the_enclosures_between_samples() -> None:
    p = _prop([{"kind": "inside", "box": {"x1": [0, 1]}, "at": "all"}], n=1)
    boxes = _boxes([(0.1, 0.2), (0.3, 0.4), (0.5, 0.6)])
    assert not p.check(boxes, None, 0.5).satisfied  # no enclosures: cannot prove "at all times"
    good = _boxes([(0.1, 0.4), (0.3, 0.6)])
    assert p.check(boxes, good, 0.5).satisfied
    bad = _boxes([(0.1, 0.4), (0.3, 1.2)])  # between samples the set leaves [0, 1]
    res = p.check(boxes, bad, 0.5)
    assert not res.satisfied and res.failures[0]["where"] == "enclosure" and res.failures[0]["k"] == 1


def test_avoid_is_strict_and_inside_is_closed() -> None:
    inside = _prop([{"kind": "inside", "box": {"x1": [0, 1]}, "at": "final"}], n=1)
    avoid = _prop([{"kind": "avoid", "box": {"x1": [1, 2]}, "at": "final"}], n=1)
    touching = _boxes([(0.0, 0.0), (0.5, 1.0)])
    assert inside.check(touching, None, 1.0).satisfied
    assert not avoid.check(touching, None, 1.0).satisfied
    assert avoid.check(_boxes([(0.0, 0.0), (0.5, 0.999)]), None, 1.0).satisfied


def test_nonlinear_constraint_on_boxes_is_sound_and_decides() -> None:
    p = _prop([{"kind": "constraint", "at": "final",
                "constraints": ["sqrt(x3**2 + x4**2) <= 0.2 + 2 * 0.001027 * sqrt(x1**2 + x2**2)"]}], n=4)
    ok = [(torch.tensor([[70.0, 70, -0.1, -0.1]]), torch.tensor([[106.0, 106, 0.1, 0.1]]))]
    assert p.check(ok * 2, None, 1.0).satisfied
    fast = [(torch.tensor([[70.0, 70, -0.3, -0.3]]), torch.tensor([[106.0, 106, 0.3, 0.3]]))]
    assert not p.check(ok + fast, None, 1.0).satisfied


def test_trajectory_margins_and_worst_point() -> None:
    p = _prop([{"kind": "inside", "box": {"x1": [0, 1]}, "at": [0.5, 1.0]},
               {"kind": "avoid", "box": {"x2": [2, 3]}, "at": "all"}], n=2)
    samples = torch.tensor([[[0.5, 0.0]], [[0.9, 1.0]], [[1.3, 1.5]]], dtype=torch.float64)  # t = 0, 0.5, 1
    dense = torch.tensor([[[0.7, 2.5]]], dtype=torch.float64)  # t = 0.25: inside the obstacle
    m = p.trajectory_margins(samples, 0.5, torch.tensor([0.25]), dense)
    assert float(m[0]) == pytest.approx(-0.5)
    margin, t, clause = p.worst_point(samples, 0.5, torch.tensor([0.25]), dense)
    assert (margin, t, clause) == (pytest.approx(-0.5), 0.25, 1)


@pytest.mark.parametrize("items, why", [
    ([{"kind": "inside"}], "box must be a table"),
    ([{"kind": "near", "box": {"x1": [0, 1]}}], "kind must be one of"),
    ([{"kind": "inside", "box": {"x3": [0, 1]}}], "not one of x1 .. x2"),
    ([{"kind": "inside", "box": {"x1": [1, 0]}}], "lo <= hi"),
    ([{"kind": "inside", "box": {"x1": [0, 1]}, "at": "sometimes"}], "at must be"),
    ([{"kind": "inside", "box": {"x1": [0, 1]}, "when": "final"}], "unknown key"),
    ([{"kind": "constraint", "constraints": ["x1 >= "]}], "syntax error"),
    ([], "one or more tables"),
])
def test_bad_properties_are_rejected(items, why: str) -> None:
    with pytest.raises(ConfigError, match=why):
        _prop(items)
