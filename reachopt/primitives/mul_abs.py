"""``c * x * |x|``: the product of a scaled quantity with its own absolute value (quadratic drag).

Captured from products ``(c * x) * |x|`` or ``|x| * (c * x)`` (rule ``_rule_mul`` in
[reachopt.graph.capture_rules][]), which a graph of a ``mul`` node over an ``abs`` node would relax by
McCormick planes over the box of ``(c x, |x|)``, and then relax ``|x|`` once more. Both steps lose the
fact that the two factors are one variable. As one function of ``x`` it is relaxed with exact offsets:
for any slope ``k`` the tightest planes are ``min / max of c x |x| - k x`` over ``[l, u]``, found at the
ends and at ``x = +-k / (2 c)`` (the generic engine of
[Elementwise][reachopt.primitives.base.Elementwise]).

Default slopes: those of the two-step relaxation auto_LiRPA's CROWN builds for the same product
(McCormick planes through the factor's lower end, ``|x|`` by its chord above and by ``0`` or ``+-x``
below), per side, with the factor order as written (parameter ``abs_first``). With equal slopes and
offsets that are exact, each plane here lies on or inside that relaxation's plane over the whole
interval, so the backward coefficients of CROWN are the same and every bias is at least as tight: the
bound through this node is never looser than the two-node relaxation (McCormick + abs), and strictly
tighter wherever ``|x|`` is relaxed. alpha-CROWN optimises the slopes freely.
"""

from __future__ import annotations

import torch

from .base import Elementwise, Relaxation, _trail

__all__ = ["MulAbs"]


class MulAbs(Elementwise):
    """``scale * x * |x|`` with per-element ``p["scale"]`` and operand order ``p["abs_first"]`` (0 or 1)."""

    name = "mul_abs"
    smooth = False
    series = None  # the validated integrator does not support it (not even on functions of the held control)

    def casadi(self, ca, x, p):
        """``scale * x * |x|``."""
        return ca.DM(p["scale"]) * x * ca.fabs(x)

    def f(self, x, p):
        return p["scale"] * x * x.abs()

    def df(self, x, p):
        return 2 * p["scale"] * x.abs()

    def stationary(self, k, p):
        c = p["scale"].expand_as(k)
        r = torch.where(c == 0, torch.zeros_like(k), k / torch.where(c == 0, 1.0, 2 * c))
        return torch.stack([r, -r, torch.zeros_like(k)], -1)

    def interval(self, l, u, p):
        a, b = self.f(l, p), self.f(u, p)  # monotone: increasing for scale >= 0, decreasing otherwise
        return torch.minimum(a, b), torch.maximum(a, b)

    def relax(self, l, u, p):
        return self.relax_interval(l, u, p)[0]

    def relax_interval(self, l, u, p):
        k_l, k_u = self.two_step_slopes(l, u, p)
        # both slopes' offsets in one call (the same candidate points per slope as one call each)
        lows, highs = self.offsets(l.unsqueeze(-1), u.unsqueeze(-1), torch.stack([k_l, k_u], -1), _trail(p, 1))
        return Relaxation(k_l, lows[..., 0], k_u, highs[..., 1]), self.interval(l, u, p)

    @staticmethod
    def two_step_slopes(l: torch.Tensor, u: torch.Tensor, p: dict[str, torch.Tensor]) -> tuple[torch.Tensor, ...]:
        """Slopes ``(lower, upper)`` in ``x`` of the McCormick-then-abs relaxation of ``(c x) * |x|``."""
        c = p["scale"]
        s_lo, s_up = torch.minimum(c * l, c * u), torch.maximum(c * l, c * u)  # the factor c x
        crossing = (l < 0) & (u > 0)
        a_lo = torch.where(crossing, torch.zeros_like(l), torch.minimum(l.abs(), u.abs()))  # the factor |x|
        a_up = torch.maximum(l.abs(), u.abs())
        lc, uc = l.clamp(max=0), u.clamp(min=0)
        width = uc - lc
        chord = torch.where(width > 0, (uc.abs() - lc.abs()) / torch.where(width > 0, width, 1.0), torch.sign(l))
        below = torch.where(u <= 0, -torch.ones_like(l), torch.where(l >= 0, torch.ones_like(l), torch.zeros_like(l)))
        first = p["abs_first"].expand_as(l) > 0.5
        x_lo = torch.where(first, a_lo, s_lo)  # the first factor's lower end, shared by both planes
        y_lo, y_up = torch.where(first, s_lo, a_lo), torch.where(first, s_up, a_up)
        # lower plane y_l X + x_l Y - x_l y_l, upper plane y_u X + x_l Y - x_l y_u (X first, Y second)
        coef_s_l, coef_a_l = torch.where(first, x_lo, y_lo), torch.where(first, y_lo, x_lo)
        coef_s_u, coef_a_u = torch.where(first, x_lo, y_up), torch.where(first, y_up, x_lo)
        k_l = coef_s_l * c + coef_a_l * torch.where(coef_a_l >= 0, below, chord)
        k_u = coef_s_u * c + coef_a_u * torch.where(coef_a_u >= 0, chord, below)
        return k_l, k_u
