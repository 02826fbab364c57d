"""Interval bound propagation (IBP) over a concrete graph."""

from __future__ import annotations

import torch

from ..graph.graph import ConcreteGraph, ConcreteNode
from ..graph.interval_rule import interval_node

__all__ = ["ibp_bounds", "ibp_node"]

Bounds = tuple[torch.Tensor, torch.Tensor]


def ibp_node(node: ConcreteNode, bounds: list[Bounds | None]) -> Bounds:
    """Interval of one node from the intervals of its inputs (rounded outward in float64; see
    [`interval_node`][reachopt.graph.interval_rule.interval_node])."""
    return interval_node(node, bounds)


def ibp_bounds(graph: ConcreteGraph, lower: torch.Tensor, upper: torch.Tensor) -> Bounds:
    """IBP bounds ``(lower, upper)`` of the graph output over the input box ``[B, n]``."""
    bounds: list[Bounds | None] = [None] * len(graph.nodes)
    bounds[0] = (lower, upper)
    for node in graph.nodes[1 : graph.output + 1]:
        bounds[node.index] = ibp_node(node, bounds)
    return bounds[graph.output]
