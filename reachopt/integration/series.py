"""Taylor coefficients of the solution of ``z' = [rhs(z); 0]`` by Taylor-mode recurrences on the captured rhs.

The right-hand side is captured once into a graph of primitives. Along a solution every node's value ``v(t)`` has
normalised Taylor coefficients ``v_[k] = v^(k)(0) / k!``; each primitive's record declares, as its ``series`` rule,
the recurrence that gives ``v_[k]`` from the coefficients ``0..k`` of its inputs and ``0..k-1`` of its own (the
standard rules of automatic Taylor differentiation, written with [reachopt.primitives.taylor][]: Cauchy products,
``y' = w(y) a'`` for ``sin / cos / tanh / sigmoid / tan / exp``, ``1/a`` from ``y a = 1``). The state's coefficients
follow from ``x_[k+1] = rhs_[k] / (k + 1)``; the held control has only ``u_[0] = u``.

The recurrences are plain torch code on the primitives' own operations, so the same function serves three uses:
evaluated on points (the polynomial part of simulation), traced into a loop's captured graph (where every bound
method bounds it with its dependence on the state), and captured on its own to give interval bounds of the
coefficients over boxes (the Lagrange remainder).

A record with ``series = None`` is not supported in a right-hand side. Records with ``smooth = False`` (``relu``,
``abs``, ``clamp``) are accepted only on quantities that are constant over a period (functions of the held control):
the Taylor expansion of a kink in time is not valid.
"""

from __future__ import annotations

import torch

from ..errors import UnsupportedOperationError
from ..graph.graph import ConcreteGraph
from ..primitives import PRIMITIVES
from ..primitives.taylor import Series

__all__ = ["Series", "constant_nodes", "solution_series"]


# ----------------------------------------------------------------------------- driver
def constant_nodes(rhs: ConcreteGraph, state_dim: int) -> list[bool]:
    """Per node of the rhs graph: whether its value is constant along solutions (depends on the control only).

    Raises:
        UnsupportedOperationError: a non-smooth primitive acts on a quantity that varies in time.
    """
    const: list[bool] = []
    for node in rhs.nodes:
        if PRIMITIVES[node.op].series is None:
            raise UnsupportedOperationError(
                f"{node.op} (rhs node {node.index}) has no Taylor rule: validated integration does not support it "
                "in a right-hand side")
        if node.op == "input":
            const.append(False)
        elif node.op == "affine":
            const.append(all(const[i] or not bool((w[:, :state_dim] if i == 0 else w).ne(0).any())
                             for i, w in zip(node.inputs, node.weights, strict=True)))
        else:
            const.append(all(const[i] for i in node.inputs))
        if not PRIMITIVES[node.op].smooth and not const[-1]:
            kinks = ", ".join(sorted(n for n, rec in PRIMITIVES.items() if not rec.smooth and rec.series is not None))
            raise UnsupportedOperationError(
                f"{node.op} acts on a quantity that changes within a control period (rhs node {node.index}): "
                f"validated Taylor integration needs a smooth right-hand side; non-smooth operations ({kinks}, "
                "min/max) may only act on the held control")
    return const


def solution_series(rhs: ConcreteGraph, const: list[bool], z: torch.Tensor, state_dim: int,
                    order: int) -> Series:
    """State coefficients ``x_[0] .. x_[order]`` of the solution through ``z = [x; u]`` (``[B, n + m]``).

    ``rhs`` is the captured right-hand side (input ``z``, output ``x'``, float64 weights), ``const`` its
    [`constant_nodes`][reachopt.integration.series.constant_nodes]. Works on points and under ``torch.fx`` tracing.
    """
    n = state_dim
    xs: Series = [z[:, :n]]
    series: list[Series] = [[] for _ in rhs.nodes]
    shared: dict = {"z": z, "state": xs, "zero_u": torch.zeros_like(z[:, n:])}  # what the input's rule reads
    aux = [{"params": {k: v.to(torch.float64) for k, v in node.params.items()}, "shared": shared}
           for node in rhs.nodes]
    rules = [PRIMITIVES[node.op].series for node in rhs.nodes]
    for k in range(order):
        for node in rhs.nodes[: rhs.output + 1]:
            c = None if k > 0 and const[node.index] else rules[node.index](node, k, series, aux[node.index])
            series[node.index].append(c)
        f_k = series[rhs.output][k]
        xs.append(None if f_k is None else f_k * (1.0 / (k + 1)))
    return xs
