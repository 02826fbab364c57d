"""Hyperbolic tangent."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from .base import Elementwise
from .taylor import Series, derivative_rule, square_coefficient, unit

__all__ = ["Tanh"]


def _tanh_w(y: Series, i: int):
    """Coefficient ``i`` of ``tanh' = 1 - tanh^2``."""
    return unit(i, -1.0, square_coefficient(y, i), y[0])


class Tanh(Elementwise):
    """Hyperbolic tangent."""

    name = "tanh"
    captures = (torch.tanh, F.tanh, ".tanh", nn.Tanh)
    series = derivative_rule(torch.tanh, _tanh_w)

    def f(self, x, p):
        return torch.tanh(x)

    def df(self, x, p):
        return 1 - torch.tanh(x) ** 2

    def stationary(self, k, p):
        # 1 - tanh(x)^2 = k  ->  x = +-atanh(sqrt(1 - k)) for 0 < k <= 1
        s = torch.sqrt((1 - k).clamp(0.0, 1.0 - 1e-15))
        x = torch.atanh(s)
        x = torch.where(k > 0, x, torch.zeros_like(x))
        return torch.stack([x, -x], -1)

    def interval(self, l, u, p):
        return torch.tanh(l), torch.tanh(u)

    def casadi(self, ca, x, p):
        """``tanh(x)``."""
        return ca.tanh(x)
