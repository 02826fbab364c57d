"""Elementary functions of Taylor models, with validated remainders.

``f(x)`` for a model ``x`` with range ``[l, u]`` is its Taylor expansion about the midpoint ``c``::

    f(c + h) = sum_{i <= k} f^(i)(c) / i! h^i  +  f^(k+1)(xi) / (k+1)! h^(k+1),     xi in [l, u],  |h| <= rho

evaluated by Horner's rule in Taylor-model arithmetic on ``h = x - c`` (whose products truncate and bound the rest,
[reachopt.taylor.model][]). The coefficients ``f^(i)(c) / i!`` are enclosed in intervals; the model uses their
midpoints and the remainder takes ``sum_i rad_i rho^i``, and the Lagrange term ``max |f^(k+1) / (k+1)!| rho^(k+1)``
over ``[l, u]``.

The normalised derivatives ``f^(i) / i!`` over an interval come from each function's entry in
[DERIVATIVES][reachopt.taylor.functions.DERIVATIVES] (one small function per primitive, in rigorous interval
arithmetic: the primitive's own interval rule, widened as every float64 bound is
([reachopt.primitives.rounding][]), then exact integer polynomials of it): ``sin``/``cos`` by their cycle, ``exp``
by itself, ``tanh``, ``sigmoid`` and ``tan`` as polynomials of their own value (``tanh' = 1 - tanh^2``, ...), and
``reciprocal`` by ``(-1)^i x^-(i+1)``. A primitive without an entry is composed through its linear relaxation over
the range ([reachopt.taylor.graph_eval][]), which is sound for every record but of order 1.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch

from ..errors import IntegrationError
from ..primitives import PRIMITIVES
from ..primitives.rounding import round_down, round_up, widen_interval
from .model import TaylorModel, sum_up

__all__ = ["DERIVATIVES", "apply_function", "derivative_intervals"]

Tensor = torch.Tensor
Interval = tuple[Tensor, Tensor]


# ----------------------------------------------------------------------------- rigorous interval helpers
def _mul(a: Interval, b: Interval) -> Interval:
    p = torch.stack([a[0] * b[0], a[0] * b[1], a[1] * b[0], a[1] * b[1]])
    return round_down(p.amin(0)), round_up(p.amax(0))


def _add(a: Interval, b: Interval) -> Interval:
    return round_down(a[0] + b[0]), round_up(a[1] + b[1])


def _scale(a: Interval, c: float) -> Interval:
    lo, hi = (a[0] * c, a[1] * c) if c >= 0 else (a[1] * c, a[0] * c)
    return round_down(lo), round_up(hi)


def _divide(a: Interval, n: float) -> Interval:
    return round_down(a[0] / n), round_up(a[1] / n)


def _polynomial(coeffs: list[int], y: Interval) -> Interval:
    """``sum c_j y^j`` (integer ``c_j``) over ``y`` by Horner's rule in interval arithmetic."""
    acc = (torch.full_like(y[0], float(coeffs[-1])),) * 2
    for c in reversed(coeffs[:-1]):
        acc = _mul(acc, y)
        acc = (round_down(acc[0] + c), round_up(acc[1] + c))
    return acc


def _derivative_polynomials(base: list[int], count: int) -> list[list[int]]:
    """``P_0(y) = y`` and ``P_{i+1} = P_i'(y) * base(y)``: the derivatives of ``f`` with ``f' = base(f)``."""
    polys = [[0, 1]]
    for _ in range(count - 1):
        p = polys[-1]
        dp = [j * p[j] for j in range(1, len(p))] or [0]
        out = [0] * (len(dp) + len(base) - 1)
        for i, a in enumerate(dp):
            for j, b in enumerate(base):
                out[i + j] += a * b
        polys.append(out)
    return polys


def _range(op: str, lo: Tensor, hi: Tensor, params: dict) -> Interval:
    return widen_interval(*PRIMITIVES[op].interval(lo, hi, params))


# ----------------------------------------------------------------------------- per-function derivatives
def _trig(order: tuple[int, ...]) -> Callable[..., list[Interval]]:
    """``sin`` / ``cos``: their derivatives cycle through ``(sin, cos, -sin, -cos)`` in the given order."""

    def rule(lo: Tensor, hi: Tensor, count: int, params: dict) -> list[Interval]:
        s, c = _range("sin", lo, hi, {}), _range("cos", lo, hi, {})
        cycle = [s, c, (-s[1], -s[0]), (-c[1], -c[0])]
        return [_divide(cycle[order[i % 4]], math.factorial(i)) for i in range(count)]

    return rule


def _exp(lo: Tensor, hi: Tensor, count: int, params: dict) -> list[Interval]:
    e = _range("exp", lo, hi, params)
    return [_divide(e, math.factorial(i)) for i in range(count)]


def _own_value(op: str, base: list[int]) -> Callable[..., list[Interval]]:
    """Functions whose derivative is a polynomial ``base`` of their own value."""

    def rule(lo: Tensor, hi: Tensor, count: int, params: dict) -> list[Interval]:
        y = _range(op, lo, hi, params)
        polys = _derivative_polynomials(base, count)
        return [y] + [_divide(_polynomial(p, y), math.factorial(i)) for i, p in enumerate(polys[1:], start=1)]

    return rule


def _reciprocal(lo: Tensor, hi: Tensor, count: int, params: dict) -> list[Interval]:
    if bool(((lo <= 0) & (hi >= 0)).any()):
        raise IntegrationError("a Taylor model's range contains 0 where its reciprocal is taken")
    r = _range("reciprocal", lo, hi, params)
    out, power = [], r
    for i in range(count):
        out.append(power if i % 2 == 0 else (-power[1], -power[0]))
        power = _mul(power, r)
    return out


DERIVATIVES: dict[str, Callable[..., list[Interval]]] = {
    "sin": _trig((0, 1, 2, 3)),
    "cos": _trig((1, 2, 3, 0)),
    "exp": _exp,
    "tanh": _own_value("tanh", [1, 0, -1]),
    "sigmoid": _own_value("sigmoid", [0, 1, -1]),
    "tan": _own_value("tan", [1, 0, 1]),
    "reciprocal": _reciprocal,
}
"""``op -> rule(lo, hi, count, params)``: intervals of ``f^(i) / i!`` over ``[lo, hi]`` for ``i < count``."""


def derivative_intervals(op: str, lo: Tensor, hi: Tensor, count: int, params: dict | None = None) -> list[Interval]:
    """Rigorous enclosures of ``f^(i)(x) / i!`` for ``x`` in ``[lo, hi]``, ``i = 0 .. count - 1``."""
    return DERIVATIVES[op](lo, hi, count, params or {})


def apply_function(op: str, x: TaylorModel, params: dict | None = None) -> TaylorModel:
    """``f(x)`` elementwise for a primitive ``op`` of [DERIVATIVES][reachopt.taylor.functions.DERIVATIVES]."""
    k = x.basis.order
    lo, hi = x.bounds()
    if not (bool(torch.isfinite(lo).all()) and bool(torch.isfinite(hi).all())):
        raise IntegrationError(f"a Taylor model's range is not finite where {op} is taken")
    p = params or {}
    c = (lo + hi) / 2
    rho = torch.maximum(round_up(hi - c), round_up(c - lo))
    at_c = derivative_intervals(op, c, c, k + 1, p)
    lag = derivative_intervals(op, lo, hi, k + 2, p)[k + 1]
    mids = [(a + b) / 2 for a, b in at_c]
    rads = [torch.maximum(round_up(b - m), round_up(m - a)) for (a, b), m in zip(at_c, mids, strict=True)]
    h = x.shift(-c)
    acc = h.scale(mids[k]).shift(mids[k - 1])
    for i in range(k - 2, -1, -1):
        acc = (acc * h).shift(mids[i])
    extra = torch.maximum(lag[0].abs(), lag[1].abs()) * rho ** (k + 1)
    for i, r in enumerate(rads):
        extra = extra + r * rho**i
    extra = sum_up(extra, 3 * (k + 2))
    if not bool(torch.isfinite(extra).all()):
        raise IntegrationError(f"the remainder of {op} on a Taylor model is not finite")
    return TaylorModel(acc.coeffs, sum_up(acc.radius + extra, 2), x.basis, acc.gens)
