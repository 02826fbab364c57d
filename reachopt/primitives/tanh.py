"""Hyperbolic tangent."""

from __future__ import annotations

import torch

from .base import Elementwise

__all__ = ["Tanh"]


class Tanh(Elementwise):
    """Hyperbolic tangent."""

    name = "tanh"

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
