"""``x ** 2``."""

from __future__ import annotations

import torch

from .base import Elementwise
from .taylor import square_coefficient

__all__ = ["Square"]


class Square(Elementwise):
    """``x ** 2``."""

    name = "square"
    captures = (torch.square, ".square")  # and the lowerings of ``x * x`` and ``x ** 2`` in capture_rules

    def f(self, x, p):
        return x * x

    def df(self, x, p):
        return 2 * x

    def stationary(self, k, p):
        return (k / 2).unsqueeze(-1)

    def interval(self, l, u, p):
        lo = torch.where((l <= 0) & (u >= 0), torch.zeros_like(l), torch.minimum(l * l, u * u))
        return lo, torch.maximum(l * l, u * u)

    def series(self, node, k, s, aux):
        """The Cauchy square."""
        a = s[node.inputs[0]]
        return torch.square(a[0]) if k == 0 else square_coefficient(a, k)

    def casadi(self, ca, x, p):
        """``x * x``."""
        return x * x
