"""``min(max(x, lo), hi)`` with per-element (possibly infinite) limits."""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from .base import Elementwise

__all__ = ["Clamp", "effective_limits"]


def effective_limits(p: dict[str, torch.Tensor], l: torch.Tensor, u: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """Finite clamp limits equivalent over ``[l, u]``: a limit outside the interval never binds."""
    return torch.maximum(p["lo"].expand_as(l), l - 1), torch.minimum(p["hi"].expand_as(u), u + 1)


def _rule_clamp(b, args, kwargs):
    """``torch.clamp(x, min, max)`` and ``.clamp`` / ``clip``."""
    x = b.broadcast(args[0], b.out_shape())
    lo = args[1] if len(args) > 1 else kwargs.get("min")
    hi = args[2] if len(args) > 2 else kwargs.get("max")
    return b.elementwise("clamp", x, {"lo": b.constant(lo, -math.inf, "clamp limits"),
                                      "hi": b.constant(hi, math.inf, "clamp limits")})


def _rule_hardtanh(b, args, kwargs):
    """``F.hardtanh(x, min_val, max_val)``."""
    lo = args[1] if len(args) > 1 else kwargs.get("min_val", -1.0)
    hi = args[2] if len(args) > 2 else kwargs.get("max_val", 1.0)
    return b.elementwise("clamp", args[0], {"lo": b.constant(lo, -1.0, "clamp limits"),
                                            "hi": b.constant(hi, 1.0, "clamp limits")})


def _rule_minmax(which: str):
    """``torch.maximum`` / ``torch.minimum`` of a state-dependent tensor and a constant."""

    def rule(b, args, kwargs):
        x, c = args[0], args[1] if len(args) > 1 else kwargs.get("other")
        if not b.depends_on_state(x):
            x, c = c, x
        if b.depends_on_state(c):
            raise b.error(f"torch.{which} of two state-dependent tensors is not supported")
        x = b.broadcast(x, b.out_shape())
        lim = b.constant(c, 0.0, "clamp limits")
        params = {"lo": lim, "hi": torch.tensor(math.inf)} if which == "maximum" else \
            {"lo": torch.tensor(-math.inf), "hi": lim}
        return b.elementwise("clamp", x, params)

    return rule


def _module_rule(fixed: tuple[float, float] | None):
    """Rules of ``nn.Hardtanh`` (its own limits, ``fixed=None``) and ``nn.ReLU6`` (``fixed=(0, 6)``)."""

    def rule(b, mod, args, kwargs):
        lo, hi = fixed if fixed is not None else (float(mod.min_val), float(mod.max_val))
        return b.elementwise("clamp", args[0], {"lo": torch.tensor(lo), "hi": torch.tensor(hi)})

    return rule


class Clamp(Elementwise):
    """``min(max(x, lo), hi)`` with per-element limits ``p["lo"]``, ``p["hi"]`` (may be infinite)."""

    name = "clamp"
    piecewise_linear = True
    smooth = False

    def linear_over(self, l, u, p):
        """One piece where the interval lies below ``lo``, above ``hi`` or between them."""
        a, b = p["lo"], p["hi"]
        return bool(((u <= a) | (l >= b) | ((l >= a) & (u <= b))).all())

    def capture_rules(self):
        """``torch.clamp`` / ``clip``, ``hardtanh``, ``torch.maximum`` / ``minimum`` with a constant, and the
        ``nn.Hardtanh`` / ``nn.ReLU6`` modules."""
        rules = {f: _rule_clamp for f in (torch.clamp, torch.clip, ".clamp", ".clip")}
        return {**rules, F.hardtanh: _rule_hardtanh, torch.maximum: _rule_minmax("maximum"),
                torch.minimum: _rule_minmax("minimum"), nn.Hardtanh: _module_rule(None),
                nn.ReLU6: _module_rule((0.0, 6.0))}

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

    def series(self, node, k, s, aux):
        """Zero order only (``smooth = False``): the clamp of a function of the held control."""
        a, p = s[node.inputs[0]][0], aux["params"]
        return torch.maximum(torch.minimum(a, p["hi"].type_as(a)), p["lo"].type_as(a))

    def casadi(self, ca, x, p):
        """``min(max(x_j, lo_j), hi_j)`` per element, skipping infinite limits."""
        size = x.shape[0]
        lo, hi = np.broadcast_to(p["lo"], (size,)), np.broadcast_to(p["hi"], (size,))
        out = []
        for j in range(size):
            v = x[j]
            if np.isfinite(lo[j]):
                v = ca.fmax(v, float(lo[j]))
            if np.isfinite(hi[j]):
                v = ca.fmin(v, float(hi[j]))
            out.append(v)
        return ca.vertcat(*out)

    def lp_slopes(self, l, u, p):
        """The candidate slopes and those of every segment between the breakpoints on ``[l, u]`` (the facets of
        the convex hull)."""
        lo, hi = effective_limits(p, l, u)
        pts = torch.stack([l, torch.clamp(lo, l, u), torch.clamp(hi, l, u), u], -1)
        vals = self.f(pts, {"lo": lo.unsqueeze(-1), "hi": hi.unsqueeze(-1)})
        slopes = []
        for a in range(4):
            for b in range(a + 1, 4):
                dx = pts[..., b] - pts[..., a]
                ok = dx > 1e-12
                slopes.append(torch.where(ok, (vals[..., b] - vals[..., a]) / torch.where(ok, dx, 1.0), 0.0))
        return torch.cat([self.candidate_slopes(l, u, p), torch.stack(slopes, -1)], -1)

    def milp(self, model, node) -> bool:
        """Exact ``clamp(x, lo, hi) = x + max(lo - x, 0) - max(x - hi, 0)`` (two binaries per element)."""
        i = node.inputs[0]
        x = model.vars[i]
        lo_p, hi_p = model.param(node.size), model.param(node.size)

        def set_limits(bounds) -> None:
            lo, hi = effective_limits(node.params, *bounds[i])
            lo_p.value, hi_p.value = model.numpy(lo), model.numpy(hi)

        model.on_bounds(set_limits)

        def below(bounds):
            lo, _ = effective_limits(node.params, *bounds[i])
            return lo - bounds[i][1], lo - bounds[i][0]

        def above(bounds):
            _, hi = effective_limits(node.params, *bounds[i])
            return bounds[i][0] - hi, bounds[i][1] - hi

        r_lo = model.relu_exact(lo_p - x, node.size, below)
        r_hi = model.relu_exact(x - hi_p, node.size, above)
        model.constraints.append(model.vars[node.index] == x + r_lo - r_hi)
        return True
