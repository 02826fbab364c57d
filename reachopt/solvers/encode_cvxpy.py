"""The shared cvxpy encoding of a captured one-step graph, for the LP and MILP verifiers.

[`CvxpyModel`][reachopt.solvers.encode_cvxpy.CvxpyModel] holds one cvxpy variable ``[K, size]`` per graph node (``K``
independent copies, so one problem can carry several objectives or partition cells) and the constraints of every
node. Each node's constraints come from the rule its primitive record declares for the backend (``lp`` for
``"cvxpy-lp"``, ``milp`` for ``"cvxpy-milp"``; ``None``: unsupported), called with the model and the node; the rules
build on the model's helpers ([`planes`][reachopt.solvers.encode_cvxpy.CvxpyModel.planes] for the candidate
planes of an elementwise function, [`relu_exact`][reachopt.solvers.encode_cvxpy.CvxpyModel.relu_exact] for an
exact ``max(v, 0)``), so nothing about the dynamics is written again. Everything that depends on the bounds of the
box (node boxes, relaxation planes, big-M constants) is a cvxpy ``Parameter`` set by
[`CvxpyModel.set_bounds`][reachopt.solvers.encode_cvxpy.CvxpyModel.set_bounds], so a problem is
compiled once and re-solved for every step and every objective.

Every node also gets its box ``l <= y <= u`` from the bounds passed in (CROWN's intermediate bounds),
so the LP is never looser than those bounds; elementwise primitives get at least the relaxation planes
CROWN uses, so the LP is never looser than CROWN.

**Boxes for safe bounds.** The verifiers' rigorous bounds ([reachopt.solvers.safe_bounds][]) pay for the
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
from ..primitives import PRIMITIVES, Relaxation
from ..primitives.rounding import widen_interval, widen_relaxation

__all__ = ["BACKENDS", "CvxpyModel", "piecewise_linear"]

BACKENDS = ("cvxpy-lp", "cvxpy-milp")
"""Backend names of the records' ``lp`` / ``milp`` rules."""

PIECEWISE_LINEAR = frozenset(name for name, rec in PRIMITIVES.items() if rec.piecewise_linear)
"""The primitives (of the package) whose MILP encoding is exact (records with ``piecewise_linear = True``)."""
Bounds = list[tuple[torch.Tensor, torch.Tensor] | None]
Setter = Callable[[Bounds], None]


def piecewise_linear(graph) -> bool:
    """Whether every primitive of ``graph`` (a Graph or ConcreteGraph) is piecewise linear."""
    return all(PRIMITIVES[n.op].piecewise_linear for n in graph.nodes)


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
            exact = PRIMITIVES[node.op].encoding(backend)(self, node)
            self.exact = self.exact and bool(exact)

    # ------------------------------------------------------------------ helpers for encodings
    def param(self, size: int, name: str = "") -> Any:
        """A new parameter ``[K, size]``."""
        return self.cp.Parameter((self.copies, size), name=name or None)

    def on_bounds(self, setter: Setter) -> None:
        """Register a function that sets parameters from the node bounds."""
        self._setters.append(setter)

    def relax(self, node: ConcreteNode, bounds: Bounds) -> tuple:
        """CROWN's default relaxation of ``node`` over the bounds of its inputs."""
        return relax_node(self.graph, node.index, bounds)

    @staticmethod
    def numpy(t: torch.Tensor) -> np.ndarray:
        """A tensor as a float64 NumPy array (a parameter value)."""
        return _np(t)

    def relu_exact(self, v: Any, size: int, pre_bounds: Callable[[Bounds], tuple]) -> Any:
        """A new variable ``r = max(v, 0)`` encoded exactly with binaries and big-M from ``pre_bounds``."""
        cp = self.cp
        r = cp.Variable((self.copies, size))
        d = cp.Variable((self.copies, size), boolean=True)
        lo, up = self.param(size), self.param(size)
        self.constraints += [r >= 0, r >= v, r <= v - lo + cp.multiply(lo, d), r <= cp.multiply(up, d),
                             r <= up]  # redundant for the MILP; gives r the box safe dual bounds need (see above)

        def setter(bounds: Bounds) -> None:
            l, u = pre_bounds(bounds)
            lo.value, up.value = _np(torch.clamp(l, max=0.0)), _np(torch.clamp(u, min=0.0))

        self.on_bounds(setter)
        return r

    def planes(self, node: ConcreteNode) -> bool:
        """Planes ``k x + b_lo <= f(x) <= k x + b_up`` of an elementwise node for CROWN's slopes and every slope of
        its record's ``lp_slopes``, with exact offsets (not exact: returns ``False``)."""
        i = node.inputs[0]
        x, y = self.vars[i], self.vars[node.index]
        one = torch.ones(node.size, dtype=torch.float64)
        n_planes = 1 + node.primitive.lp_slopes(one, one, node.params).shape[-1]
        params = [[self.param(node.size) for _ in range(n_planes)] for _ in range(4)]
        for s in range(n_planes):
            kl, bl, ku, bu = (p[s] for p in params)
            self.constraints += [y >= self.cp.multiply(kl, x) + bl, y <= self.cp.multiply(ku, x) + bu]

        def setter(bounds: Bounds) -> None:
            values = _planes(node, *bounds[i], self.relax(node, bounds))
            for group, val in zip(params, values, strict=True):
                for s, par in enumerate(group):
                    par.value = _np(val[..., s])

        self.on_bounds(setter)
        return False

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


# ============================================================================ planes

def _planes(node: ConcreteNode, l: torch.Tensor, u: torch.Tensor, rel) -> tuple[torch.Tensor, ...]:
    """Slopes ``[..., S]`` and exact offsets of every plane for an elementwise node (CROWN's first)."""
    prim = node.primitive
    ks = prim.lp_slopes(l, u, node.params)
    p = {k: v.unsqueeze(-1) for k, v in node.params.items()}
    b_lo, b_up = prim.offsets(l.unsqueeze(-1), u.unsqueeze(-1), ks, p)
    k_l = torch.cat([rel.k_l.unsqueeze(-1), ks], -1)
    k_u = torch.cat([rel.k_u.unsqueeze(-1), ks], -1)
    planes = Relaxation(k_l, torch.cat([rel.b_l.unsqueeze(-1), b_lo], -1), k_u,
                        torch.cat([rel.b_u.unsqueeze(-1), b_up], -1))
    out = widen_interval(*prim.interval(l, u, node.params))  # planes that hold in exact arithmetic (float64)
    return tuple(widen_relaxation(planes, ((l.unsqueeze(-1), u.unsqueeze(-1)),),
                                  (out[0].unsqueeze(-1), out[1].unsqueeze(-1))))
