"""The weights of a captured graph as one flat vector: the leaves of its weight expressions.

Affine weights, biases and elementwise parameters of a [`Graph`][reachopt.graph.graph.Graph] are expressions
(products, sums, transposes) over leaves: live module parameters and capture-time constants
([`reachopt.graph.expr`][reachopt.graph.expr]). Compiled kernels take the leaves as one flat input vector and
evaluate the expressions themselves, so an epoch hands them a single ``torch.cat`` of the current parameters
(and its backward is one split), and one kernel serves every value of the constants (a time step, a limit).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from ..graph.expr import Add, Expr, MatMul, Transpose
from ..graph.graph import ConcreteGraph, Graph

__all__ = ["LeafLayout"]

_COMBINATORS = (MatMul, Add, Transpose)


@dataclass
class LeafLayout:
    """Where each leaf of a graph's weight expressions sits in the flat vector, and the expressions' shape.

    Attributes:
        leaves: the leaf expressions, in a fixed traversal order (each once).
        shapes: the shape of each leaf's value.
        signature: the expression structure over leaf positions (a plain nested tuple; part of a kernel key).
    """

    leaves: list[Expr]
    shapes: list[tuple[int, ...]]
    signature: tuple

    @classmethod
    def of(cls, graph: Graph) -> LeafLayout:
        """The layout of ``graph``'s expressions (its leaves are evaluated once, in float64, for their shapes)."""
        leaves: list[Expr] = []
        index: dict[int, int] = {}

        def sig(e: Expr | None):
            if e is None:
                return None
            if isinstance(e, _COMBINATORS):
                return (type(e).__name__, *(sig(c) for c in _children(e)))
            if id(e) not in index:
                index[id(e)] = len(leaves)
                leaves.append(e)
            return ("leaf", index[id(e)])

        signature = tuple((tuple(sig(w) for w in n.weights), sig(n.bias),
                           tuple((k, sig(n.params[k])) for k in sorted(n.params))) for n in graph.nodes)
        with torch.no_grad():
            shapes = [tuple(e.evaluate(torch.float64, torch.device("cpu"), {}).shape) for e in leaves]
        return cls(leaves, shapes, (signature, tuple(shapes)))

    @property
    def numels(self) -> list[int]:
        """Number of elements of each leaf."""
        return [int(torch.Size(s).numel()) for s in self.shapes]

    def vector(self, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
        """Current values of all leaves, flat (differentiable in the live parameters)."""
        device = torch.device(device)
        return torch.cat([e.evaluate(dtype, device, {}).reshape(-1) for e in self.leaves])

    def concrete(self, graph: Graph, theta: torch.Tensor) -> ConcreteGraph:
        """``graph`` materialised with its leaves read from ``theta`` (traceable; the expressions are evaluated)."""
        dtype, device = theta.dtype, theta.device
        cache = {id(e): t.view(s) for e, t, s in zip(self.leaves, theta.split(self.numels), self.shapes,
                                                      strict=True)}
        return graph.materialize(dtype, device, cache)


def _children(e: Expr) -> tuple[Expr, ...]:
    if isinstance(e, Transpose):
        return (e.a,)
    return (e.a, e.b)
