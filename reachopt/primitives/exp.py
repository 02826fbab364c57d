"""The exponential, ``exp(x)``."""

from __future__ import annotations

import torch

from ..errors import DomainError
from .base import Elementwise
from .taylor import weighted

__all__ = ["Exp"]


def check_no_overflow(u: torch.Tensor) -> None:
    """Raise [`DomainError`][reachopt.errors.DomainError] where ``exp(u)`` overflows the dtype (or ``u`` is NaN)."""
    bad = ~torch.isfinite(torch.exp(u)) & ~(u == -torch.inf)
    if bool(bad.any()):
        i = tuple(int(v) for v in bad.nonzero()[0])
        raise DomainError(f"exp overflows on an interval with upper bound {float(u[i])} (element {i}): no finite "
                          "bound exists")


class Exp(Elementwise):
    """``exp(x)``: increasing and convex; rules raise [`DomainError`][reachopt.errors.DomainError] on overflow."""

    name = "exp"
    captures = (torch.exp, ".exp")

    def f(self, x, p):
        return torch.exp(x)

    def df(self, x, p):
        return torch.exp(x)

    def stationary(self, k, p):
        # exp(x) = k  ->  x = log k for k > 0; otherwise none (0 is clamped onto an end of the interval)
        pos = k > 0
        x = torch.log(torch.where(pos, k, torch.ones_like(k)))
        return torch.where(pos, x, torch.zeros_like(k)).unsqueeze(-1)

    def offsets(self, l, u, k, p):
        check_no_overflow(u)
        return super().offsets(l, u, k, p)

    def interval(self, l, u, p):
        """``[exp l, exp u]``."""
        check_no_overflow(u)
        return torch.exp(l), torch.exp(u)

    def series(self, node, k, s, aux):
        """``y' = y a'``."""
        a, y = s[node.inputs[0]], s[node.index]
        return torch.exp(a[0]) if k == 0 else weighted(a, y, k)

    def casadi(self, ca, x, p):
        """``exp(x)``."""
        return ca.exp(x)
