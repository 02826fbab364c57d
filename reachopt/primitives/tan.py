"""Tangent, defined on intervals inside one branch ``(n pi - pi/2, n pi + pi/2)``."""

from __future__ import annotations

import math

import torch

from ..errors import DomainError
from .base import Elementwise, broadcast_shape
from .taylor import Series, derivative_rule, square_coefficient, unit

__all__ = ["Tan"]

POLE_MARGIN = 1e-7
"""Intervals closer than this to a pole of ``tan`` are refused (the value there exceeds ``1e7``)."""


def branch(l: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    """The branch index ``n`` of ``[l, u]`` (``n pi - pi/2 < l <= u < n pi + pi/2``); raises
    [`DomainError`][reachopt.errors.DomainError] when the interval reaches or crosses a pole."""
    n = torch.floor((l + math.pi / 2) / math.pi)
    lo_pole, hi_pole = n * math.pi - math.pi / 2, n * math.pi + math.pi / 2
    bad = (l < lo_pole + POLE_MARGIN) | (u > hi_pole - POLE_MARGIN) | torch.isnan(l) | torch.isnan(u)
    if bool(bad.any()):
        i = tuple(int(v) for v in bad.nonzero()[0])
        raise DomainError(
            f"tan over [{float(l[i])}, {float(u[i])}] (element {i}) reaches or crosses a pole at pi/2 + n pi: "
            "tan has no finite bound there. Tighten the angle's bounds (a smaller set, more substeps)")
    return n


def _tan_w(y: Series, i: int):
    """Coefficient ``i`` of ``tan' = 1 + tan^2``."""
    return unit(i, 1.0, square_coefficient(y, i), y[0])


class Tan(Elementwise):
    """``tan(x)`` on an interval inside one branch: increasing, concave left of ``n pi``, convex right of it.

    Every rule raises [`DomainError`][reachopt.errors.DomainError] on an interval that reaches a pole.
    """

    name = "tan"
    captures = (torch.tan, ".tan")
    series = derivative_rule(torch.tan, _tan_w)

    def f(self, x, p):
        return torch.tan(x)

    def df(self, x, p):
        t = torch.tan(x)
        return 1 + t * t

    def stationary(self, k, p):
        """Unused: ``offsets`` places ``n pi +- acos(1/sqrt(k))`` in the interval's branch."""
        raise RuntimeError("Tan computes its stationary points in offsets()")  # pragma: no cover

    def offsets(self, l, u, k, p):
        """``(min, max)`` of ``tan(x) - k x`` over ``[l, u]``: the ends and ``n pi +- acos(1/sqrt(k))``."""
        n = branch(l, u)
        with torch.no_grad():
            kd = k.detach()
            a = torch.acos(torch.rsqrt(kd.clamp(min=1.0)))  # sec^2 x = k  ->  x = n pi +- a, for k >= 1
            centre = n * math.pi + torch.zeros_like(a)
            inner = torch.stack([centre + a, centre - a], -1)
        inner = torch.minimum(torch.maximum(inner, l.unsqueeze(-1)), u.unsqueeze(-1))
        shape = broadcast_shape(l.shape, u.shape, k.shape)
        pts = torch.cat([l.expand(shape).unsqueeze(-1), u.expand(shape).unsqueeze(-1),
                         inner.expand(*shape, 2)], -1)
        g = self.f(pts, p) - k.unsqueeze(-1) * pts
        return g.amin(-1), g.amax(-1)

    def interval(self, l, u, p):
        """``[tan l, tan u]`` (increasing within a branch)."""
        branch(l, u)
        return torch.tan(l), torch.tan(u)

    def casadi(self, ca, x, p):
        """``tan(x)``."""
        return ca.tan(x)
