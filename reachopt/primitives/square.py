"""``x ** 2``."""

from __future__ import annotations

import torch

from .base import Elementwise

__all__ = ["Square"]


class Square(Elementwise):
    """``x ** 2``."""

    name = "square"

    def f(self, x, p):
        return x * x

    def df(self, x, p):
        return 2 * x

    def stationary(self, k, p):
        return (k / 2).unsqueeze(-1)

    def interval(self, l, u, p):
        lo = torch.where((l <= 0) & (u >= 0), torch.zeros_like(l), torch.minimum(l * l, u * u))
        return lo, torch.maximum(l * l, u * u)
