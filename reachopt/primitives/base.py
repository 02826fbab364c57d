"""The record interface of graph primitives, and the shared relaxation engine of scalar functions.

A record is the one declaration of an operation; every other table is derived from it. It declares

* ``forward`` -- the exact operation on tensors;
* ``interval`` -- the interval rule (IBP);
* ``relax`` -- a sound linear relaxation over given input bounds, ``k_l x + b_l <= f(x) <= k_u x + b_u``
  for every ``x`` in ``[l, u]`` (CROWN, and the planes the LP backends reuse);
* ``captures`` (and ``capture_rules``) -- the torch functions, ``".method"`` names and ``nn.Module`` types that
  graph capture turns into this primitive;
* ``series`` -- its Taylor-mode recurrence for the validated integrator;
* ``casadi`` -- its CasADi expression; ``lp`` / ``milp`` -- its constraints in the cvxpy LP and MILP.

A backend rule set to ``None`` declares the backend unsupported, and the backend raises its usual error naming the
primitive. [`rules`][reachopt.primitives.base.Primitive.rules] lists what a record supports;
[`undeclared`][reachopt.primitives.base.Primitive.undeclared] what it forgot to declare (a record with undeclared
rules is refused by [`register`][reachopt.primitives.register]). Solver modules are never imported here: the CasADi
rule receives the ``casadi`` module, the cvxpy rules the backend's model (its ``cp``, ``param``, ``relax``, ...).
Backends outside the package attach more encodings with [`register_encoding`][reachopt.primitives.register_encoding].

Smooth or piecewise-smooth scalar functions share one relaxation engine: for a slope ``k`` the tightest
offsets are ``min/max_x f(x) - k x`` over ``[l, u]``, found exactly by evaluating the endpoints and every
stationary point of ``f(x) - k x`` (each record lists those points in closed form). Any slope therefore
gives a sound relaxation, which is what alpha-CROWN optimises; the default slope per side is the
candidate whose line is tightest at the interval midpoint.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import torch

from ..errors import UnsupportedOperationError

__all__ = ["RULES", "BilinearRelaxation", "Elementwise", "Primitive", "Relaxation", "broadcast_shape"]

_TINY = 1e-12

RULES: dict[str, str] = {"interval": "interval", "relax": "relax", "series": "series", "casadi": "casadi",
                         "cvxpy-lp": "lp", "cvxpy-milp": "milp"}
"""The rules a record declares, by public name (the keys [`supports`][reachopt.primitives.supports] takes), with
the record attribute holding each; a rule set to ``None`` is declared unsupported."""
_BACKEND_RULES = ("series", "cvxpy-lp", "cvxpy-milp")  # entered into ``encodings`` as declared (casadi: on import)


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
    """Base record of a graph operation. Subclasses set ``name`` and ``arity`` and declare every rule of
    [`RULES`][reachopt.primitives.base.RULES] (a function, or ``None`` for unsupported)."""

    name: str = "primitive"
    arity: int = 1
    #: whether the relaxation and interval of element ``i`` depend on the input bounds of element ``i`` alone (and
    #: its per-element parameters): what [`step_jacobian`][reachopt.bounds.jacobian.step_jacobian] relies on
    elementwise: bool = True
    #: the graph input and affine nodes: every bound method applies its own exact rule (no interval/relax here)
    structural: bool = False
    #: whether the MILP encoding is exact (piecewise linear)
    piecewise_linear: bool = False
    #: ``False``: the series rule is valid only on quantities constant over a control period (functions of the
    #: held control), as for kinks, whose Taylor expansion in time is not valid
    smooth: bool = True
    #: torch functions, ``".method"`` names and ``nn.Module`` types captured as this primitive of their first
    #: argument (no parameters); see [`capture_rules`][reachopt.primitives.base.Primitive.capture_rules]
    captures: tuple[Any, ...] = ()

    def __init__(self) -> None:
        self.encodings: dict[str, Callable[..., Any]] = {}
        for rule in _BACKEND_RULES:
            fn = getattr(self, RULES[rule], None)
            if fn is not None:
                self.encodings[rule] = fn

    def capture_rules(self) -> dict[Any, Callable[..., Any]]:
        """Capture rules that need more than the first argument: ``key -> rule`` with ``rule(builder, args,
        kwargs)`` for functions and ``rule(builder, module, args, kwargs)`` for ``nn.Module`` types (the builder of
        [reachopt.graph.capture][]: ``elementwise``, ``constant``, ``broadcast``, ``out_shape``, ``error``)."""
        return {}

    def undeclared(self) -> list[str]:
        """The rules of [`RULES`][reachopt.primitives.base.RULES] this record neither gives nor sets to ``None``."""
        skip = ("interval", "relax") if self.structural else ()
        return [r for r, attr in RULES.items() if r not in skip and not hasattr(self, attr)]

    def rules(self) -> frozenset[str]:
        """The rules this record supports (``"capture"`` too when a torch operation is captured as it)."""
        out = {r for r, attr in RULES.items() if getattr(self, attr, None) is not None}
        if self.structural:
            out |= {"interval", "relax"}
        if self.captures or self.capture_rules():
            out.add("capture")
        return frozenset(out)

    def __repr__(self) -> str:
        return f"<primitive {self.name}>"

    def linear_over(self, l: torch.Tensor, u: torch.Tensor, p: dict) -> bool:
        """Whether the primitive is one linear piece over ``[l, u]`` for every element (its relaxation is then
        exact there, and tighter input bounds cannot change it). ``False`` unless a record knows better."""
        return False

    def group_key(self) -> object | None:
        """Nodes whose primitives share a key may be relaxed in one call over their inputs concatenated (the
        [`CrownPlan`][reachopt.bounds.plan.CrownPlan] groups independent nodes this way); ``None``: never grouped.

        A key promises that [`grouped`][reachopt.primitives.base.Primitive.grouped] relaxes the concatenation
        elementwise exactly as each member would (the same arithmetic per element).
        """
        return None

    def grouped(self, members: Sequence[Primitive], sizes: Sequence[int]) -> tuple[Primitive, dict[str, Any]]:
        """The primitive relaxing the concatenated inputs of ``members`` (nodes of these sizes, this one first,
        all with this key) and how to build its per-element parameters: ``name -> [(value, size), ...]`` pieces of
        constants, concatenated per dtype by the plan. Default: this primitive itself, no parameters."""
        return self, {}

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

    Subclasses implement [`f`][reachopt.primitives.base.Elementwise.f], [`df`][reachopt.primitives.base.Elementwise.df]
    and [`stationary`][reachopt.primitives.base.Elementwise.stationary]; they may override
    [`relax`][reachopt.primitives.base.Elementwise.relax] / [`interval`][reachopt.primitives.base.Elementwise.interval]
    with closed forms.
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
        shape = broadcast_shape(l.shape, u.shape, k.shape)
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

    def lp_slopes(self, l: torch.Tensor, u: torch.Tensor, p: dict[str, torch.Tensor]) -> torch.Tensor:
        """Slopes ``[..., S]`` of the planes the LP adds besides CROWN's (``S`` fixed per record; default: the
        candidate slopes)."""
        return self.candidate_slopes(l, u, p)

    def lp(self, model: Any, node: Any) -> bool:
        """LP: planes of CROWN's slopes and every [`lp_slopes`][reachopt.primitives.base.Elementwise.lp_slopes]
        slope, with exact offsets (``model.planes``); not exact."""
        return model.planes(node)

    milp = lp  # the MILP relaxes a smooth function as the LP does


def broadcast_shape(*shapes: tuple[int, ...]) -> tuple[int, ...]:
    """The broadcast of ``shapes`` (``torch.broadcast_shapes`` without its per-call cost of tens of microseconds).

    Raises:
        ValueError: two sizes of one dimension differ and neither is 1.
    """
    ndim = max(len(s) for s in shapes)
    out = [1] * ndim
    for s in shapes:
        for i, d in enumerate(s, ndim - len(s)):
            if d != 1:
                if out[i] not in (1, d):
                    raise ValueError(f"shapes {[tuple(x) for x in shapes]} do not broadcast")
                out[i] = d
    return tuple(out)


def _trail(p: dict[str, torch.Tensor], trailing: int) -> dict[str, torch.Tensor]:
    """Append ``trailing`` singleton dims to every per-element parameter."""
    if not p or trailing <= 0:
        return p
    return {k: v.reshape(v.shape + (1,) * trailing) for k, v in p.items()}


# ---------------------------------------------------------------------------- records
