"""Outward rounding of float64 bounds: every float64 box that a sound method returns contains the exact set.

Bounds are computed in round-to-nearest float64 (torch has no directed rounding). Where a float result becomes a
bound, it is moved outward by an explicit a-priori error bound and then one more float step with ``nextafter``.
The error model (Higham, *Accuracy and Stability of Numerical Algorithms*, ch. 2-3):

* one ``+ - * /`` or ``sqrt`` is correctly rounded: ``fl(a o b) = (a o b)(1 + d)``, ``|d| <= u = 2^-53``, plus at
  most ``2^-1075`` absolute where the result underflows; one ``nextafter`` step outward covers that single rounding;
* a dot product of ``n`` terms in any order: ``|fl(a . b) - a . b| <= gamma(n) |a| . |b|`` with
  ``gamma(n) = n u / (1 - n u)``, plus ``n 2^-1075`` for underflow;
* elementary functions (``sin``, ``cos``, ``tanh``, ``exp``, ``sigmoid``, ...) are accurate to within
  [FUNCTION_ULPS][reachopt.primitives.rounding.FUNCTION_ULPS] units in the last place (torch's CPU kernels use
  SLEEF's 1.0-ulp functions and glibc, whose documented errors are at most a few ulp): this is an *assumption* on
  the maths library, the one place where the bounds rely on something not proven here.

Where this is applied (and only in float64; float32 bounds are for training and carry no outward rounding):

* [`widen_interval`][reachopt.primitives.rounding.widen_interval]: the interval of every nonlinear primitive
  (IBP's rule, CROWN's intermediate bounds, the integrator's interval evaluation), widened by
  ``FUNCTION_ULPS`` ulp of its magnitude;
* [`widen_relaxation`][reachopt.primitives.rounding.widen_relaxation]: the offsets of every linear relaxation
  ``k x + b`` (CROWN, alpha-CROWN and the LP/MILP/SDP planes), widened by ``FUNCTION_ULPS u (|k| |x| + |b| + |f|)``
  so that a line whose slope and offset were rounded, or whose offset is an extremum of ``f(x) - k x`` evaluated
  at rounded stationary points (an error of second order in the point), still bounds ``f`` in exact arithmetic;
* the affine rule of IBP ([reachopt.graph.interval_rule][]) and the backward pass of CROWN
  ([reachopt.bounds.rounding_ledger][]), by the dot-product bound above.
"""

from __future__ import annotations

import contextlib
import contextvars
import math
from collections.abc import Iterator

import torch

__all__ = [
    "FUNCTION_ULPS",
    "UNDERFLOW",
    "UNIT_ROUNDOFF",
    "gamma",
    "is_rigorous",
    "outward_rounding",
    "round_down",
    "round_up",
    "widen_interval",
    "widen_relaxation",
]

UNIT_ROUNDOFF = 2.0**-53
"""float64 unit roundoff ``u``."""

UNDERFLOW = 2.0**-1074
"""The smallest positive float64 (a bound on the absolute error of one rounding into the subnormal range)."""

FUNCTION_ULPS = 8.0
"""Relative widening, in units of ``u``, of a primitive's interval and of its relaxations' offsets: a 1-2 ulp
elementary function (``2-4 u``), the subtraction ``f(x) - k x`` and the rounded slope (``2 u``), with room."""


_OUTWARD = contextvars.ContextVar("reachopt_outward_rounding", default=True)


def is_rigorous(t: torch.Tensor) -> bool:
    """Whether bounds in ``t``'s dtype are rounded outward: float64, unless switched off by
    [`outward_rounding(False)`][reachopt.primitives.rounding.outward_rounding]."""
    return t.dtype == torch.float64 and _OUTWARD.get()


@contextlib.contextmanager
def outward_rounding(enabled: bool = True) -> Iterator[None]:
    """Within the block (this thread or task only), float64 bounds are rounded outward or, with ``False``, left
    as round-to-nearest gives them (not rigorous: for measuring the cost of rounding and for comparing the
    arithmetic of two implementations bit for bit)."""
    token = _OUTWARD.set(bool(enabled))
    try:
        yield
    finally:
        _OUTWARD.reset(token)


def gamma(n: int) -> float:
    """``gamma(n) = n u / (1 - n u)``: the relative error bound of an ``n``-term float64 dot product."""
    nu = n * UNIT_ROUNDOFF
    if nu >= 0.5:
        raise ValueError(f"gamma({n}) undefined: the computation is too large for this rounding bound")
    return nu / (1.0 - nu)


_INF: dict[tuple[torch.dtype, torch.device, float], torch.Tensor] = {}


def _infinity(x: torch.Tensor, sign: float) -> torch.Tensor:
    key = (x.dtype, x.device, sign)
    if key not in _INF:
        with torch.inference_mode(False):  # a normal tensor even when first asked for in inference mode
            _INF[key] = torch.tensor(sign * math.inf, dtype=x.dtype, device=x.device)
    return _INF[key]


def round_down(x: torch.Tensor) -> torch.Tensor:
    """The next float below ``x`` (covers one round-to-nearest operation that produced ``x``)."""
    return torch.nextafter(x, _infinity(x, -1.0))


def round_up(x: torch.Tensor) -> torch.Tensor:
    """The next float above ``x``."""
    return torch.nextafter(x, _infinity(x, 1.0))


def widen_interval(lo: torch.Tensor, up: torch.Tensor, ulps: float = FUNCTION_ULPS) -> tuple[torch.Tensor, ...]:
    """An interval ``[lo, up]`` computed with elementary functions, widened to contain the exact range."""
    if not is_rigorous(lo):
        return lo, up
    # fl(lo - (rel + 4u)|lo|) rounds by at most 2.1u|lo|, so it is below lo - rel|lo| - 1.9u|lo|; the float step
    # below it covers the 2^-1074 of an underflowing function value
    rel = (ulps + 4) * UNIT_ROUNDOFF
    return round_down(torch.add(lo, lo.abs(), alpha=-rel)), round_up(torch.add(up, up.abs(), alpha=rel))


def widen_relaxation(rel, inputs: tuple[tuple[torch.Tensor, torch.Tensor], ...], interval) -> tuple:
    """A relaxation's offsets moved outward so that its planes hold in exact arithmetic.

    ``rel`` is a ``Relaxation`` ``(k_l, b_l, k_u, b_u)`` (one input) or a ``BilinearRelaxation``
    ``(a_l, c_l, e_l, a_u, c_u, e_u)`` (two inputs); ``inputs`` the ``(lower, upper)`` of each input and ``interval``
    the output's range (any shapes that broadcast). Both offsets move by
    ``FUNCTION_ULPS u (sum_i max(|slope_l,i|, |slope_u,i|) max|input_i| + max(|offsets|) + max|f|) + 4 * 2^-1074``,
    then one float step.
    """
    if not is_rigorous(rel[0]):
        return rel
    k = len(inputs)  # slopes per side, then the offset
    lower, upper = rel[: k + 1], rel[k + 1 :]
    if k == 1 and len({t.shape for t in (*rel, *inputs[0], *interval)}) == 1:  # the common case, in fewer ops
        stacked = torch.stack([rel[0], rel[2], rel[1], rel[3], *inputs[0], *interval])  # pairs: k, b, x, f
        mag = stacked.abs().view(4, 2, *rel[0].shape).amax(1)
        size = torch.addcmul(mag[3] + mag[1], mag[0], mag[2])  # max|f| + max|b| + max|k| max|x|
    else:
        size = torch.maximum(interval[0].abs(), interval[1].abs()) + torch.maximum(lower[k].abs(), upper[k].abs())
        for i, (lo, up) in enumerate(inputs):
            size = size + torch.maximum(lower[i].abs(), upper[i].abs()) * torch.maximum(lo.abs(), up.abs())
    err = size * (FUNCTION_ULPS * UNIT_ROUNDOFF) + 4 * UNDERFLOW
    return type(rel)(*lower[:k], round_down(lower[k] - err), *upper[:k], round_up(upper[k] + err))
