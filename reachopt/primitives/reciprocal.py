"""``1 / x`` (division by a bounded quantity), defined only on intervals that exclude 0."""

from __future__ import annotations

import torch

from ..errors import DomainError
from .base import Elementwise
from .taylor import cauchy

__all__ = ["Reciprocal"]


def check_excludes_zero(l: torch.Tensor, u: torch.Tensor) -> None:
    """Raise [`DomainError`][reachopt.errors.DomainError] where ``[l, u]`` contains 0 (or a bound is NaN)."""
    bad = ((l <= 0) & (u >= 0)) | torch.isnan(l) | torch.isnan(u)
    if bool(bad.any()):
        i = tuple(int(v) for v in bad.nonzero()[0])
        raise DomainError(
            f"division by a quantity whose bounds [{float(l[i])}, {float(u[i])}] contain 0 (reciprocal, element "
            f"{i}): 1/x has no finite bound there. Tighten the divisor's bounds (a smaller set, a partition of X_0, "
            "more integration substeps) or rewrite the expression so that the divisor's interval excludes 0")


class Reciprocal(Elementwise):
    """``1 / x`` on intervals that exclude 0: decreasing on each side of 0, convex for ``x > 0``, concave for ``x < 0``.

    Every rule ([`interval`][reachopt.primitives.reciprocal.Reciprocal.interval], relaxations, offsets) raises
    [`DomainError`][reachopt.errors.DomainError] on an interval that contains 0 instead of returning a box that
    could not be sound.
    """

    name = "reciprocal"
    captures = (torch.reciprocal, ".reciprocal")  # and the lowering of ``x / y`` in reachopt.graph.capture_rules

    def f(self, x, p):
        return torch.reciprocal(x)

    def df(self, x, p):
        return -torch.reciprocal(x * x)

    def stationary(self, k, p):
        # -1 / x^2 = k  ->  x = +-1 / sqrt(-k) for k < 0; otherwise none (0 is clamped onto an end of the interval)
        neg = k < 0
        r = torch.rsqrt(torch.where(neg, -k, torch.ones_like(k)))
        r = torch.where(neg, r, torch.zeros_like(k))
        return torch.stack([r, -r], -1)

    def offsets(self, l, u, k, p):
        check_excludes_zero(l, u)
        return super().offsets(l, u, k, p)

    def interval(self, l, u, p):
        """``[1/u, 1/l]``: ``1/x`` decreases on either side of 0."""
        check_excludes_zero(l, u)
        return torch.reciprocal(u), torch.reciprocal(l)

    def series(self, node, k, s, aux):
        """From ``y a = 1``: ``y_[k] = -y_[0] sum_{j >= 1} a_[j] y_[k-j]``."""
        a, y = s[node.inputs[0]], s[node.index]
        if k == 0:
            return torch.reciprocal(a[0])
        total = cauchy([(a[j], y[k - j], 1.0) for j in range(1, k + 1) if a[j] is not None and y[k - j] is not None])
        return None if total is None else -(y[0] * total)

    def casadi(self, ca, x, p):
        """``1 / x``."""
        return 1 / x
