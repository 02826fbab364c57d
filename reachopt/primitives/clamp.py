"""``min(max(x, lo), hi)`` with per-element (possibly infinite) limits."""

from __future__ import annotations

import torch

from .base import Elementwise

__all__ = ["Clamp"]


class Clamp(Elementwise):
    """``min(max(x, lo), hi)`` with per-element limits ``p["lo"]``, ``p["hi"]`` (may be infinite)."""

    name = "clamp"

    def f(self, x, p):
        return torch.minimum(torch.maximum(x, p["lo"]), p["hi"])

    def df(self, x, p):
        return ((x >= p["lo"]) & (x <= p["hi"])).to(x.dtype)

    def stationary(self, k, p):
        big = torch.finfo(k.dtype).max  # infinite limits have no kink; any finite stand-in is clamped away
        lo = torch.nan_to_num(p["lo"], neginf=-big, posinf=big).expand_as(k)
        hi = torch.nan_to_num(p["hi"], neginf=-big, posinf=big).expand_as(k)
        return torch.stack([lo, hi], -1)

    def interval(self, l, u, p):
        return self.f(l, p), self.f(u, p)
