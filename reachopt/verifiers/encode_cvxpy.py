"""The shared cvxpy encoding of a captured one-step graph, for the LP and MILP verifiers.

[`CvxpyModel`][reachopt.verifiers.encode_cvxpy.CvxpyModel] holds one cvxpy variable ``[K, size]`` per graph node (``K``
independent copies, so
one problem can carry several objectives or partition cells) and the constraints of every node. Each
node's constraints come from the encoding its primitive record carries for the backend
(``"cvxpy-lp"`` or ``"cvxpy-milp"``), attached here with [`register_encoding`][reachopt.primitives.register_encoding];
nothing about the
dynamics is written again. Everything that depends on the bounds of the box (node boxes, relaxation
planes, big-M constants) is a cvxpy ``Parameter`` set by
[`CvxpyModel.set_bounds`][reachopt.verifiers.encode_cvxpy.CvxpyModel.set_bounds], so a problem is
compiled once and re-solved for every step and every objective.

Every node also gets its box ``l <= y <= u`` from the bounds passed in (CROWN's intermediate bounds),
so the LP is never looser than those bounds; elementwise primitives get at least the relaxation planes
CROWN uses, so the LP is never looser than CROWN.

**Boxes for safe bounds.** The verifiers' rigorous bounds ([reachopt.verifiers.safe_bounds][]) pay for the
solver's dual residual on a box of every variable, read from the constraints with a single variable (``y >= lo``,
``y <= up``). Node variables get theirs here; an encoding that adds an auxiliary variable must bound it the same
way (as the exact ReLU does for its output), otherwise a side whose dual residual touches it falls back to CROWN.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import torch

from ..bounds.crown import relax_node
from ..graph.graph import ConcreteGraph, ConcreteNode
from ..primitives import PRIMITIVES, Relaxation, register_encoding
from ..primitives.rounding import widen_interval, widen_relaxation

__all__ = ["BACKENDS", "CvxpyModel", "piecewise_linear"]

BACKENDS = ("cvxpy-lp", "cvxpy-milp")
"""Backend names under which this module registers per-primitive encodings."""

PIECEWISE_LINEAR = frozenset({"input", "affine", "relu", "clamp", "abs"})
Bounds = list[tuple[torch.Tensor, torch.Tensor] | None]
Setter = Callable[[Bounds], None]


def piecewise_linear(graph) -> bool:
    """Whether every primitive of ``graph`` (a Graph or ConcreteGraph) is piecewise linear."""
    return all(n.op in PIECEWISE_LINEAR for n in graph.nodes)


class CvxpyModel:
    """cvxpy variables, parameters and constraints for ``copies`` copies of a concrete graph.

    Args:
        graph: the materialised graph (float64).
        backend: ``"cvxpy-lp"`` (every nonlinearity relaxed) or ``"cvxpy-milp"`` (piecewise-linear
            primitives exact with binaries, others relaxed as in the LP).
        copies: number ``K`` of independent copies (rows of every variable).

    Attributes:
        vars: one variable ``[K, size]`` per node.
        constraints: all constraints.
        exact: every node is encoded exactly (only possible for the MILP backend).
    """

    def __init__(self, graph: ConcreteGraph, backend: str, copies: int = 1) -> None:
        import cvxpy as cp

        if backend not in BACKENDS:
            raise ValueError(f"unknown backend {backend!r}; choose one of {BACKENDS}")
        self.graph, self.backend, self.copies = graph, backend, int(copies)
        self.cp = cp
        self.vars = [cp.Variable((self.copies, n.size), name=f"n{n.index}_{n.op}") for n in graph.nodes]
        self.constraints: list[Any] = []
        self.exact = True
        self._setters: list[Setter] = []
        for node in graph.nodes[: graph.output + 1]:
            self._box(node)
            if node.op != "input":
                exact = PRIMITIVES[node.op].encoding(backend)(self, node)
                self.exact = self.exact and bool(exact)

    # ------------------------------------------------------------------ helpers for encodings
    def param(self, size: int, name: str = "") -> Any:
        """A new parameter ``[K, size]``."""
        return self.cp.Parameter((self.copies, size), name=name or None)

    def on_bounds(self, setter: Setter) -> None:
        """Register a function that sets parameters from the node bounds."""
        self._setters.append(setter)

    def _box(self, node: ConcreteNode) -> None:
        lo, up = self.param(node.size), self.param(node.size)
        y = self.vars[node.index]
        self.constraints += [y >= lo, y <= up]

        def setter(bounds: Bounds) -> None:
            lo.value, up.value = _np(bounds[node.index][0]), _np(bounds[node.index][1])

        self.on_bounds(setter)

    def set_bounds(self, bounds: Bounds) -> None:
        """Set every parameter from per-node bounds ``(l, u)``, each ``[K, size]`` (e.g. from CROWN)."""
        for s in self._setters:
            s(bounds)


def _np(t: torch.Tensor) -> np.ndarray:
    return t.detach().to(torch.float64).cpu().numpy()


# ============================================================================ encodings
@register_encoding("affine", "cvxpy-lp")
@register_encoding("affine", "cvxpy-milp")
def _affine(model: CvxpyModel, node: ConcreteNode) -> bool:
    """``y = sum_i x_i W_i^T + b`` (exact)."""
    expr = 0
    for i, w in zip(node.inputs, node.weights, strict=True):
        expr = expr + model.vars[i] @ _np(w).T
    if node.bias is not None:
        expr = expr + np.broadcast_to(_np(node.bias), (model.copies, node.size))
    model.constraints.append(model.vars[node.index] == expr)
    return True


@register_encoding("relu", "cvxpy-lp")
def _relu_lp(model: CvxpyModel, node: ConcreteNode) -> bool:
    """Triangle relaxation: ``z >= 0, z >= v, z <= k_u v + b_u`` (the chord over the pre-activation bounds)."""
    v, z = model.vars[node.inputs[0]], model.vars[node.index]
    k_u, b_u = model.param(node.size), model.param(node.size)
    model.constraints += [z >= 0, z >= v, z <= model.cp.multiply(k_u, v) + b_u]

    def setter(bounds: Bounds) -> None:
        rel = relax_node(model.graph, node.index, bounds)
        k_u.value, b_u.value = _np(rel.k_u), _np(rel.b_u)

    model.on_bounds(setter)
    return False


def _relu_exact(model: CvxpyModel, v: Any, size: int, pre_bounds: Callable[[Bounds], tuple]) -> Any:
    """A new variable ``r = max(v, 0)`` encoded exactly with binaries and big-M from ``pre_bounds``."""
    cp = model.cp
    r = cp.Variable((model.copies, size))
    d = cp.Variable((model.copies, size), boolean=True)
    lo, up = model.param(size), model.param(size)
    model.constraints += [r >= 0, r >= v, r <= v - lo + cp.multiply(lo, d), r <= cp.multiply(up, d),
                          r <= up]  # redundant for the MILP; gives r the box safe dual bounds need (see above)

    def setter(bounds: Bounds) -> None:
        l, u = pre_bounds(bounds)
        lo.value, up.value = _np(torch.clamp(l, max=0.0)), _np(torch.clamp(u, min=0.0))

    model.on_bounds(setter)
    return r


@register_encoding("relu", "cvxpy-milp")
def _relu_milp(model: CvxpyModel, node: ConcreteNode) -> bool:
    """Exact ReLU: ``z = max(v, 0)`` with one binary per neuron (big-M from the pre-activation bounds)."""
    i = node.inputs[0]
    r = _relu_exact(model, model.vars[i], node.size, lambda b: b[i])
    model.constraints.append(model.vars[node.index] == r)
    return True


@register_encoding("abs", "cvxpy-milp")
def _abs_milp(model: CvxpyModel, node: ConcreteNode) -> bool:
    """Exact ``|x| = 2 max(x, 0) - x``."""
    i = node.inputs[0]
    r = _relu_exact(model, model.vars[i], node.size, lambda b: b[i])
    model.constraints.append(model.vars[node.index] == 2 * r - model.vars[i])
    return True


def _effective_limits(node: ConcreteNode, l: torch.Tensor, u: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Finite clamp limits equivalent over ``[l, u]``: a limit outside the interval never binds."""
    lo = torch.maximum(node.params["lo"].expand_as(l), l - 1)
    hi = torch.minimum(node.params["hi"].expand_as(u), u + 1)
    return lo, hi


@register_encoding("clamp", "cvxpy-milp")
def _clamp_milp(model: CvxpyModel, node: ConcreteNode) -> bool:
    """Exact ``clamp(x, lo, hi) = x + max(lo - x, 0) - max(x - hi, 0)`` (two binaries per element)."""
    i = node.inputs[0]
    x = model.vars[i]
    lo_p, hi_p = model.param(node.size), model.param(node.size)

    def limits(bounds: Bounds) -> tuple[torch.Tensor, torch.Tensor]:
        return _effective_limits(node, *bounds[i])

    def set_limits(bounds: Bounds) -> None:
        lo, hi = limits(bounds)
        lo_p.value, hi_p.value = _np(lo), _np(hi)

    model.on_bounds(set_limits)

    def below(bounds):
        lo, _ = limits(bounds)
        return lo - bounds[i][1], lo - bounds[i][0]

    def above(bounds):
        _, hi = limits(bounds)
        return bounds[i][0] - hi, bounds[i][1] - hi

    r_lo = _relu_exact(model, lo_p - x, node.size, below)
    r_hi = _relu_exact(model, x - hi_p, node.size, above)
    model.constraints.append(model.vars[node.index] == x + r_lo - r_hi)
    return True


def _clamp_slopes(node: ConcreteNode, l: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    """Slopes of every segment between the breakpoints of clamp on ``[l, u]``: its convex hull's facets."""
    lo, hi = _effective_limits(node, l, u)
    pts = torch.stack([l, torch.clamp(lo, l, u), torch.clamp(hi, l, u), u], -1)
    vals = node.primitive.f(pts, {"lo": lo.unsqueeze(-1), "hi": hi.unsqueeze(-1)})
    slopes = []
    for a in range(4):
        for b in range(a + 1, 4):
            dx = pts[..., b] - pts[..., a]
            ok = dx > 1e-12
            slopes.append(torch.where(ok, (vals[..., b] - vals[..., a]) / torch.where(ok, dx, 1.0), 0.0))
    return torch.stack(slopes, -1)


_N_CANDIDATES = 12  # slopes returned by Elementwise.candidate_slopes


def _planes(node: ConcreteNode, l: torch.Tensor, u: torch.Tensor, rel) -> tuple[torch.Tensor, ...]:
    """Slopes ``[..., S]`` and exact offsets of every plane for an elementwise node (CROWN's first)."""
    prim = node.primitive
    ks = prim.candidate_slopes(l, u, node.params)
    if node.op == "clamp":
        ks = torch.cat([ks, _clamp_slopes(node, l, u)], -1)
    p = {k: v.unsqueeze(-1) for k, v in node.params.items()}
    b_lo, b_up = prim.offsets(l.unsqueeze(-1), u.unsqueeze(-1), ks, p)
    k_l = torch.cat([rel.k_l.unsqueeze(-1), ks], -1)
    k_u = torch.cat([rel.k_u.unsqueeze(-1), ks], -1)
    planes = Relaxation(k_l, torch.cat([rel.b_l.unsqueeze(-1), b_lo], -1), k_u,
                        torch.cat([rel.b_u.unsqueeze(-1), b_up], -1))
    out = widen_interval(*prim.interval(l, u, node.params))  # planes that hold in exact arithmetic (float64)
    return tuple(widen_relaxation(planes, ((l.unsqueeze(-1), u.unsqueeze(-1)),),
                                  (out[0].unsqueeze(-1), out[1].unsqueeze(-1))))


def _elementwise_lp(model: CvxpyModel, node: ConcreteNode) -> bool:
    """Planes ``k x + b_lo <= f(x) <= k x + b_up`` for CROWN's slopes and every candidate slope."""
    i = node.inputs[0]
    x, y = model.vars[i], model.vars[node.index]
    n_planes = 1 + _N_CANDIDATES + (6 if node.op == "clamp" else 0)
    params = [[model.param(node.size) for _ in range(n_planes)] for _ in range(4)]
    for s in range(n_planes):
        kl, bl, ku, bu = (p[s] for p in params)
        model.constraints += [y >= model.cp.multiply(kl, x) + bl, y <= model.cp.multiply(ku, x) + bu]

    def setter(bounds: Bounds) -> None:
        rel = relax_node(model.graph, node.index, bounds)
        values = _planes(node, *bounds[i], rel)
        for group, val in zip(params, values, strict=True):
            for s, par in enumerate(group):
                par.value = _np(val[..., s])

    model.on_bounds(setter)
    return False


for _name in ("tanh", "sigmoid", "sin", "cos", "square", "abs", "clamp", "mul_abs", "reciprocal", "tan", "exp"):
    register_encoding(_name, "cvxpy-lp")(_elementwise_lp)
for _name in ("tanh", "sigmoid", "sin", "cos", "square", "mul_abs", "reciprocal", "tan", "exp"):
    register_encoding(_name, "cvxpy-milp")(_elementwise_lp)


def _interval_node(model: CvxpyModel, node: ConcreteNode) -> bool:
    """Validated-integration nodes (remainders, enclosures) are relaxed by their interval: the node box
    ``l <= y <= u`` every node gets from the bounds passed in is their whole encoding."""
    return False


for _name in ("flow-remainder", "flow-enclosure"):
    for _backend in BACKENDS:
        register_encoding(_name, _backend)(_interval_node)


@register_encoding("mul", "cvxpy-lp")
@register_encoding("mul", "cvxpy-milp")
def _mul(model: CvxpyModel, node: ConcreteNode) -> bool:
    """All four McCormick planes of ``x * y`` over the factors' bounds (CROWN uses two of them)."""
    cp = model.cp
    ix, iy = node.inputs
    x, y, z = model.vars[ix], model.vars[iy], model.vars[node.index]
    planes = [[model.param(node.size) for _ in range(3)] for _ in range(4)]  # (a, c, e) x 4 planes
    for k, (a, c, e) in enumerate(planes):
        rhs = cp.multiply(a, x) + cp.multiply(c, y) + e
        model.constraints.append(z >= rhs if k < 2 else z <= rhs)

    def setter(bounds: Bounds) -> None:
        (lx, ux), (ly, uy) = bounds[ix], bounds[iy]
        one, zero = torch.ones_like(lx), torch.zeros_like(lx)
        factors, prim = ((lx, ux), (ly, uy)), node.primitive
        out = widen_interval(*prim.interval(lx, ux, ly, uy))  # planes that hold in exact arithmetic (float64)
        r1 = widen_relaxation(prim.relax_mixed(lx, ux, ly, uy, one, one), factors, out)
        r0 = widen_relaxation(prim.relax_mixed(lx, ux, ly, uy, zero, zero), factors, out)
        values = [(r1.a_l, r1.c_l, r1.e_l), (r0.a_l, r0.c_l, r0.e_l),
                  (r1.a_u, r1.c_u, r1.e_u), (r0.a_u, r0.c_u, r0.e_u)]
        for group, vals in zip(planes, values, strict=True):
            for par, val in zip(group, vals, strict=True):
                par.value = _np(val)

    model.on_bounds(setter)
    return False
