"""Sine and cosine, sound over any interval (wider than 2 pi included)."""

from __future__ import annotations

import math

import torch

from .base import Elementwise, Relaxation, _trail, broadcast_shape
from .taylor import as_series, split_sums

__all__ = ["Cos", "Sin", "SinCos"]


def _sin_cos_series(which: str):
    """``sin`` / ``cos`` of one input share one pair of series (``s' = c a'``, ``c' = -s a'``), computed once per
    order with a single product of stacked factors."""

    def rule(self, node, k, s, aux):
        a = s[node.inputs[0]]
        pair = aux["shared"].setdefault(("sincos", node.inputs[0]), {"sin": [], "cos": []})
        sin, cos = pair["sin"], pair["cos"]
        if len(sin) == k:
            if k == 0:
                sin.append(torch.sin(a[0]))
                cos.append(torch.cos(a[0]))
            else:
                js = [j for j in range(1, k + 1) if a[j] is not None]
                terms = [(a[j], cos[k - j], j / k) for j in js if cos[k - j] is not None]
                terms += [(a[j], sin[k - j], -j / k) for j in js if sin[k - j] is not None]
                split_sums(terms, len([j for j in js if cos[k - j] is not None]), sin, cos)
        return pair[which][k]

    return as_series(rule)


class Sin(Elementwise):
    """Sine, sound over any interval (wider than 2 pi included)."""

    name = "sin"
    phase = 0.0  # f(x) = sin(x + phase)
    captures = (torch.sin, ".sin")
    series = _sin_cos_series("sin")

    def f(self, x, p):
        return torch.sin(x + self.phase) if self.phase else torch.sin(x)

    def df(self, x, p):
        return torch.cos(x + self.phase) if self.phase else torch.cos(x)

    def stationary(self, k, p):
        """Unused: ``offsets`` enumerates ``x = +-acos(k) - phase + 2 pi n`` inside the interval."""
        raise RuntimeError("Sin computes its stationary points in offsets()")  # pragma: no cover

    def group_key(self) -> object:
        """Sines and cosines (no parameters) are relaxed together: see [`SinCos`][reachopt.primitives.trig.SinCos]."""
        return "sin-cos"

    def grouped(self, members, sizes):
        if all(type(m) is type(self) for m in members):
            return self, {}
        pieces = [(float(isinstance(m, Cos)), size) for m, size in zip(members, sizes, strict=True)]
        return SinCos(), {"cos": pieces, "phase": [(m.phase, size) for m, size in zip(members, sizes, strict=True)]}

    def _phase(self, p):
        """The phase, broadcastable against the stationary points ``[..., 2]`` of slopes aligned with ``p``."""
        return self.phase

    def offsets(self, l, u, k, p):
        with torch.no_grad():
            kd = k.detach()
            c = torch.acos(kd.clamp(-1.0, 1.0))
            base = torch.stack([c, -c], -1) - self._phase(p)  # stationary points modulo 2 pi
            n0 = torch.ceil((l.detach().unsqueeze(-1) - base) / (2 * math.pi))
            periods = n0.unsqueeze(-1) + torch.arange(3, dtype=kd.dtype, device=kd.device)  # exact below 6 pi
            inner = (base.unsqueeze(-1) + periods * (2 * math.pi)).flatten(-2)
            inner = torch.where((kd.abs() <= 1).unsqueeze(-1), inner, l.detach().unsqueeze(-1))
        inner = torch.minimum(torch.maximum(inner, l.unsqueeze(-1)), u.unsqueeze(-1))
        shape = broadcast_shape(l.shape, u.shape, k.shape)
        allp = torch.cat([l.expand(shape).unsqueeze(-1), u.expand(shape).unsqueeze(-1),
                          inner.expand(*shape, inner.shape[-1])], -1)
        g = self.f(allp, _trail(p, 1)) - k.unsqueeze(-1) * allp
        return g.amin(-1), g.amax(-1)

    def interval(self, l, u, p):
        """Exact range over ``[l, u]`` in closed form: the larger (smaller) end value, or 1 (-1) where a maximum
        ``pi/2 - phase + 2 pi n`` (minimum ``-pi/2 - phase + 2 pi n``) lies in the interval.

        The test runs in turns ``y = (x - pi/2 + phase) / (2 pi)`` and accepts extrema up to ``16 eps (1 + |x|)``
        turns outside the interval, more than the rounding of ``y``: an extremum accepted wrongly only widens the
        range to +-1 (sound), and none inside is rejected.
        """
        ends = torch.stack([l, u])
        values = self.f(ends, p)
        with torch.no_grad():
            phase = p["phase"] if "phase" in p else self.phase
            e = ends.detach()
            # in turns from a maximum (pi/2 - phase): maxima at integers, minima at integers + 1/2
            y = (e - (math.pi / 2 - phase)) * (1 / (2 * math.pi))
            tol = 16 * torch.finfo(e.dtype).eps * (1 + e.abs().amax(0))
            first = torch.ceil(torch.stack([y[0], y[0] + 0.5]) - tol)  # the first maximum / minimum from l on
            inside = first <= torch.stack([y[1], y[1] + 0.5]) + tol
        lo, hi = values.amin(0), values.amax(0)
        return torch.where(inside[1], -1.0, lo), torch.where(inside[0], 1.0, hi)

    def _relax_and_range(self, l, u, p):
        rel, (lo, hi) = super()._relax_and_range(l, u, p)
        # on intervals of 2 pi or more slope 0 is optimal, and its offsets are the exact range (the
        # candidate offsets of other slopes are only exact below 6 pi): use the constant planes there
        wide = (u - l) >= 2 * math.pi
        z = torch.zeros_like(l)
        rel = Relaxation(torch.where(wide, z, rel.k_l), torch.where(wide, lo, rel.b_l),
                         torch.where(wide, z, rel.k_u), torch.where(wide, hi, rel.b_u))
        return rel, (lo, hi)

    def relax_with_slopes(self, l, u, k_l, k_u, p):
        # offsets() is exact for any slope on intervals narrower than 6 pi and for slope 0 on any
        # interval; on intervals of 2 pi or more slope 0 is optimal anyway, so use it there.
        wide = (u - l) >= 2 * math.pi
        k_l = torch.where(wide, torch.zeros_like(k_l), k_l)
        k_u = torch.where(wide, torch.zeros_like(k_u), k_u)
        return super().relax_with_slopes(l, u, k_l, k_u, p)

    def casadi(self, ca, x, p):
        """``sin(x)``."""
        return ca.sin(x)


class Cos(Sin):
    """Cosine, ``cos(x) = sin(x + pi/2)``."""

    name = "cos"
    phase = math.pi / 2
    captures = (torch.cos, ".cos")
    series = _sin_cos_series("cos")

    def f(self, x, p):
        return torch.cos(x)

    def df(self, x, p):
        return -torch.sin(x)

    def casadi(self, ca, x, p):
        """``cos(x)``."""
        return ca.cos(x)


class SinCos(Sin):
    """Sines and cosines side by side: per element ``p["cos"]`` (1 or 0) picks ``cos``, else ``sin``.

    What the plan relaxes a group of sine and cosine nodes with: per element the same operations as
    [`Sin`][reachopt.primitives.trig.Sin] or [`Cos`][reachopt.primitives.trig.Cos] (``torch.cos`` itself where
    ``cos``, and the phase ``p["phase"]`` of ``0`` or ``pi / 2`` in the stationary points), so the relaxation is
    the members' own.
    """

    name = "sin-cos"
    captures = ()  # made by the CROWN plan from grouped sin and cos nodes, never captured

    def f(self, x, p):
        return torch.where(p["cos"] > 0.5, torch.cos(x), torch.sin(x))

    def df(self, x, p):
        return torch.where(p["cos"] > 0.5, -torch.sin(x), torch.cos(x))

    def _phase(self, p):
        return p["phase"].unsqueeze(-1)
