"""Primitive records: one per operation that a captured graph may hold.

Every bound method and every verifier backend reads this one table. A record declares

* ``forward`` -- the exact operation on tensors;
* ``interval`` -- the interval rule (IBP);
* ``relax`` -- a sound linear relaxation over given input bounds, ``k_l x + b_l <= f(x) <= k_u x + b_u``
  for every ``x`` in ``[l, u]`` (CROWN, and the planes the LP backends reuse);
* ``encodings`` -- a per-backend table that backends fill with :func:`register_encoding` from their own
  module, so adding a backend never edits this file.

Smooth or piecewise-smooth scalar functions share one relaxation engine: for a slope ``k`` the tightest
offsets are ``min/max_x f(x) - k x`` over ``[l, u]``, found exactly by evaluating the endpoints and every
stationary point of ``f(x) - k x`` (each record lists those points in closed form). Any slope therefore
gives a sound relaxation, which is what alpha-CROWN optimises; the default slope per side is the
candidate whose line is tightest at the interval midpoint.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any, NamedTuple

import torch

from ..errors import UnsupportedOperationError

__all__ = [
    "PRIMITIVES",
    "Bilinear",
    "Elementwise",
    "Primitive",
    "Relaxation",
    "register_encoding",
]

_TINY = 1e-12


class Relaxation(NamedTuple):
    """Linear bounds ``k_l * x + b_l <= f(x) <= k_u * x + b_u`` elementwise over an input box."""

    k_l: torch.Tensor
    b_l: torch.Tensor
    k_u: torch.Tensor
    b_u: torch.Tensor


class BilinearRelaxation(NamedTuple):
    """Planes ``a_l x + c_l y + e_l <= x*y <= a_u x + c_u y + e_u`` over ``[lx,ux] x [ly,uy]``."""

    a_l: torch.Tensor
    c_l: torch.Tensor
    e_l: torch.Tensor
    a_u: torch.Tensor
    c_u: torch.Tensor
    e_u: torch.Tensor


class Primitive:
    """Base record of a graph operation. Subclasses set ``name`` and ``arity``."""

    name: str = "primitive"
    arity: int = 1

    def __init__(self) -> None:
        self.encodings: dict[str, Callable[..., Any]] = {}

    def __repr__(self) -> str:
        return f"<primitive {self.name}>"

    def encoding(self, backend: str) -> Callable[..., Any]:
        """The function ``backend`` registered for this primitive."""
        try:
            return self.encodings[backend]
        except KeyError:
            raise UnsupportedOperationError(
                f"backend {backend!r} has no encoding for primitive {self.name!r}"
            ) from None


# ============================================================================ elementwise
class Elementwise(Primitive):
    """A scalar function applied elementwise; parameters (e.g. clamp limits) are per element.

    Subclasses implement :meth:`f`, :meth:`df` and :meth:`stationary`; they may override
    :meth:`relax` / :meth:`interval` with closed forms.
    """

    arity = 1
    #: whether every lower plane from relax()/relax_with_slopes() has zero offset (lets CROWN skip it)
    lower_bias_zero = False

    def f(self, x: torch.Tensor, p: dict[str, torch.Tensor]) -> torch.Tensor:
        """The function itself."""
        raise NotImplementedError  # abstract: every concrete record defines it

    def df(self, x: torch.Tensor, p: dict[str, torch.Tensor]) -> torch.Tensor:
        """A derivative (any subgradient at kinks)."""
        raise NotImplementedError  # abstract

    def stationary(self, k: torch.Tensor, p: dict[str, torch.Tensor]) -> torch.Tensor:
        """Points ``[..., m]`` that include every stationary point (and kink) of ``f(x) - k x``.

        Points may lie outside the interval (they are clamped into it) and may repeat.
        """
        raise NotImplementedError  # abstract

    # ------------------------------------------------------------------ exact forward
    def forward(self, x: torch.Tensor, p: dict[str, torch.Tensor]) -> torch.Tensor:
        """Exact value of the operation."""
        return self.f(x, p)

    # ------------------------------------------------------------------ generic engine
    def offsets(
        self, l: torch.Tensor, u: torch.Tensor, k: torch.Tensor, p: dict[str, torch.Tensor]
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``(min, max)`` of ``f(x) - k x`` over ``x in [l, u]``, exact.

        ``l``, ``u`` and the parameters must broadcast against the slopes ``k``. Candidate points
        are computed without autograd: by the envelope theorem the gradient of the extremum flows
        through ``k`` and the interval ends only.
        """
        with torch.no_grad():
            inner = self.stationary(k.detach(), p)
        # clamping with the live ends keeps the gradient of candidates that land on an end exact
        inner = torch.minimum(torch.maximum(inner, l.unsqueeze(-1)), u.unsqueeze(-1))
        shape = torch.broadcast_shapes(l.shape, u.shape, k.shape)
        pts = torch.cat([l.expand(shape).unsqueeze(-1), u.expand(shape).unsqueeze(-1),
                         inner.expand(*shape, inner.shape[-1])], dim=-1)
        g = self.f(pts, _trail(p, 1)) - k.unsqueeze(-1) * pts
        return g.amin(-1), g.amax(-1)

    def interval(
        self, l: torch.Tensor, u: torch.Tensor, p: dict[str, torch.Tensor]
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Exact range ``[min f, max f]`` over ``[l, u]`` (the IBP rule)."""
        return self.offsets(l, u, torch.zeros_like(l), p)

    def candidate_slopes(self, l: torch.Tensor, u: torch.Tensor, p: dict[str, torch.Tensor]) -> torch.Tensor:
        """Slopes tried by the default relaxation, shape ``[..., c]``."""
        w = u - l
        m = (l + u) / 2
        flat = w <= _TINY * (1 + l.abs() + u.abs())
        chord = torch.where(flat, self.df(m, p), (self.f(u, p) - self.f(l, p)) / torch.where(flat, 1.0, w))
        base = torch.stack([chord, self.df(l, p), self.df(u, p), self.df(m, p), torch.zeros_like(l)], -1)
        lo_k, hi_k = base.amin(-1, keepdim=True), base.amax(-1, keepdim=True)
        grid = torch.linspace(0.125, 0.875, 7, dtype=l.dtype, device=l.device)
        return torch.cat([base, lo_k + (hi_k - lo_k) * grid], -1)

    def relax(self, l: torch.Tensor, u: torch.Tensor, p: dict[str, torch.Tensor]) -> Relaxation:
        """Default sound relaxation: per side, the candidate slope tightest at the midpoint."""
        return self._relax_and_range(l, u, p)[0]

    def relax_interval(
        self, l: torch.Tensor, u: torch.Tensor, p: dict[str, torch.Tensor]
    ) -> tuple[Relaxation, tuple[torch.Tensor, torch.Tensor]]:
        """``(relax(l, u, p), interval(l, u, p))`` computed together (CROWN needs both)."""
        return self._relax_and_range(l, u, p)

    def _relax_and_range(self, l, u, p):
        ks = self.candidate_slopes(l, u, p)  # slope 0 is candidate 4: its offsets are the range
        lo_off, up_off = self.offsets(l.unsqueeze(-1), u.unsqueeze(-1), ks, _trail(p, 1))
        m = ((l + u) / 2).unsqueeze(-1)
        iu = (ks * m + up_off).argmin(-1, keepdim=True)
        il = (ks * m + lo_off).argmax(-1, keepdim=True)
        rel = Relaxation(ks.gather(-1, il).squeeze(-1), lo_off.gather(-1, il).squeeze(-1),
                         ks.gather(-1, iu).squeeze(-1), up_off.gather(-1, iu).squeeze(-1))
        return rel, (lo_off[..., 4], up_off[..., 4])

    def relax_with_slopes(
        self, l: torch.Tensor, u: torch.Tensor, k_l: torch.Tensor, k_u: torch.Tensor, p: dict[str, torch.Tensor]
    ) -> Relaxation:
        """Sound relaxation for given slopes (alpha-CROWN's parameters); offsets exact."""
        b_l, _ = self.offsets(l, u, k_l, p)
        _, b_u = self.offsets(l, u, k_u, p)
        return Relaxation(k_l, b_l, k_u, b_u)

    def project_slopes(
        self, l: torch.Tensor, u: torch.Tensor, k_l: torch.Tensor, k_u: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Map free slope parameters into the family used (identity: every slope is sound)."""
        return k_l, k_u


def _trail(p: dict[str, torch.Tensor], trailing: int) -> dict[str, torch.Tensor]:
    """Append ``trailing`` singleton dims to every per-element parameter."""
    if not p or trailing <= 0:
        return p
    return {k: v.reshape(v.shape + (1,) * trailing) for k, v in p.items()}


# ---------------------------------------------------------------------------- records
class ReLU(Elementwise):
    """``max(x, 0)``. Closed-form CROWN relaxation: chord above, adaptive slope 0/1 below."""

    name = "relu"

    def f(self, x, p):
        return torch.relu(x)

    def df(self, x, p):
        return (x > 0).to(x.dtype)

    def stationary(self, k, p):
        return torch.zeros_like(k).unsqueeze(-1)

    def interval(self, l, u, p):
        return torch.relu(l), torch.relu(u)

    lower_bias_zero = True  # every lower plane passes through the origin

    def relax(self, l, u, p):
        lc, uc = l.clamp(max=0), u.clamp(min=0)
        d = uc - lc
        k_u = uc / torch.where(d > 0, d, 1.0)  # chord; 1 when active, 0 when inactive
        b_u = -lc * k_u
        k_l = (l + u > 0).to(l.dtype)  # adaptive lower slope (Zhang et al. 2018)
        return Relaxation(k_l, torch.zeros_like(l), k_u, b_u)

    def relax_interval(self, l, u, p):
        return self.relax(l, u, p), (torch.relu(l), torch.relu(u))

    def relax_with_slopes(self, l, u, k_l, k_u, p):
        base = self.relax(l, u, p)
        unstable = (l < 0) & (u > 0)
        k_l = torch.where(unstable, k_l.clamp(0.0, 1.0), base.k_l)
        return Relaxation(k_l, torch.zeros_like(k_l), base.k_u.expand_as(k_l), base.b_u.expand_as(k_l))

    def project_slopes(self, l, u, k_l, k_u):
        return k_l.clamp(0.0, 1.0), k_u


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


class Sigmoid(Elementwise):
    """Logistic sigmoid."""

    name = "sigmoid"

    def f(self, x, p):
        return torch.sigmoid(x)

    def df(self, x, p):
        s = torch.sigmoid(x)
        return s * (1 - s)

    def stationary(self, k, p):
        # s (1 - s) = k  ->  s = (1 +- sqrt(1 - 4k)) / 2 for 0 < k <= 1/4
        r = torch.sqrt((1 - 4 * k).clamp(0.0, 1.0))
        s_hi = ((1 + r) / 2).clamp(1e-15, 1 - 1e-15)
        x = torch.log(s_hi) - torch.log1p(-s_hi)
        x = torch.where(k > 0, x, torch.zeros_like(x))
        return torch.stack([x, -x], -1)

    def interval(self, l, u, p):
        return torch.sigmoid(l), torch.sigmoid(u)


class Sin(Elementwise):
    """Sine, sound over any interval (wider than 2 pi included)."""

    name = "sin"
    phase = 0.0  # f(x) = sin(x + phase)

    def f(self, x, p):
        return torch.sin(x + self.phase) if self.phase else torch.sin(x)

    def df(self, x, p):
        return torch.cos(x + self.phase) if self.phase else torch.cos(x)

    def stationary(self, k, p):
        """Unused: :meth:`offsets` enumerates ``x = +-acos(k) - phase + 2 pi n`` inside the interval."""
        raise RuntimeError("Sin computes its stationary points in offsets()")  # pragma: no cover

    def offsets(self, l, u, k, p):
        with torch.no_grad():
            kd = k.detach()
            c = torch.acos(kd.clamp(-1.0, 1.0))
            base = torch.stack([c, -c], -1) - self.phase  # stationary points modulo 2 pi
            n0 = torch.ceil((l.detach().unsqueeze(-1) - base) / (2 * math.pi))
            periods = n0.unsqueeze(-1) + torch.arange(3, dtype=kd.dtype, device=kd.device)  # exact below 6 pi
            inner = (base.unsqueeze(-1) + periods * (2 * math.pi)).flatten(-2)
            inner = torch.where((kd.abs() <= 1).unsqueeze(-1), inner, l.detach().unsqueeze(-1))
        inner = torch.minimum(torch.maximum(inner, l.unsqueeze(-1)), u.unsqueeze(-1))
        shape = torch.broadcast_shapes(l.shape, u.shape, k.shape)
        allp = torch.cat([l.expand(shape).unsqueeze(-1), u.expand(shape).unsqueeze(-1),
                          inner.expand(*shape, inner.shape[-1])], -1)
        g = self.f(allp, p) - k.unsqueeze(-1) * allp
        return g.amin(-1), g.amax(-1)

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


class Cos(Sin):
    """Cosine, ``cos(x) = sin(x + pi/2)``."""

    name = "cos"
    phase = math.pi / 2

    def f(self, x, p):
        return torch.cos(x)

    def df(self, x, p):
        return -torch.sin(x)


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


class Abs(Elementwise):
    """``|x|``."""

    name = "abs"

    def f(self, x, p):
        return x.abs()

    def df(self, x, p):
        return torch.sign(x)

    def stationary(self, k, p):
        return torch.zeros_like(k).unsqueeze(-1)

    def interval(self, l, u, p):
        lo = torch.where((l <= 0) & (u >= 0), torch.zeros_like(l), torch.minimum(l.abs(), u.abs()))
        return lo, torch.maximum(l.abs(), u.abs())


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


class Bilinear(Primitive):
    """Elementwise product of two bounded quantities, relaxed by McCormick planes."""

    name = "mul"
    arity = 2

    def forward(self, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        """Exact product."""
        return x * y

    def interval(self, lx, ux, ly, uy):
        """Exact range of ``x*y`` over the box (the four corner products)."""
        c = torch.stack([lx * ly, lx * uy, ux * ly, ux * uy], -1)
        return c.amin(-1), c.amax(-1)

    def relax(self, lx, ux, ly, uy) -> BilinearRelaxation:
        """CROWN's default planes (as in auto_LiRPA): ``ly x + lx y - lx ly <= xy <= uy x + lx y - lx uy``."""
        return BilinearRelaxation(ly, lx, -lx * ly, uy, lx, -lx * uy)

    def relax_interval(self, lx, ux, ly, uy):
        """``(relax(...), interval(...))`` together."""
        return self.relax(lx, ux, ly, uy), self.interval(lx, ux, ly, uy)

    def relax_mixed(self, lx, ux, ly, uy, t_l, t_u) -> BilinearRelaxation:
        """Convex combination (weight ``t`` on the first plane) of the two McCormick planes per side.

        lower planes: ``ly x + lx y - lx ly`` and ``uy x + ux y - ux uy``;
        upper planes: ``uy x + lx y - lx uy`` and ``ly x + ux y - ux ly``.
        """
        a_l = t_l * ly + (1 - t_l) * uy
        c_l = t_l * lx + (1 - t_l) * ux
        e_l = -(t_l * lx * ly + (1 - t_l) * ux * uy)
        a_u = t_u * uy + (1 - t_u) * ly
        c_u = t_u * lx + (1 - t_u) * ux
        e_u = -(t_u * lx * uy + (1 - t_u) * ux * ly)
        return BilinearRelaxation(a_l, c_l, e_l, a_u, c_u, e_u)


class Affine(Primitive):
    """``y = sum_i W_i x_i + b`` over flat vectors; exact under every method."""

    name = "affine"
    arity = -1  # any number of inputs


class Input(Primitive):
    """The graph input (the state)."""

    name = "input"
    arity = 0


PRIMITIVES: dict[str, Primitive] = {
    rec.name: rec
    for rec in (Input(), Affine(), ReLU(), Tanh(), Sigmoid(), Sin(), Cos(), Square(), Abs(), Clamp(),
                Bilinear())
}
"""The registry of primitive records, by name. Adding a primitive is one class plus one entry."""


def register_encoding(primitive: str, backend: str) -> Callable[[Callable[..., Any]], Callable[..., Any]]:
    """Decorator for backend modules: ``@register_encoding("relu", "lp")`` attaches an encoding."""

    def deco(fn: Callable[..., Any]) -> Callable[..., Any]:
        PRIMITIVES[primitive].encodings[backend] = fn
        return fn

    return deco
