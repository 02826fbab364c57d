"""Interval bound propagation (IBP) over a concrete graph."""

from __future__ import annotations

import torch

from ..graph.graph import ConcreteGraph, ConcreteNode

__all__ = ["ibp_bounds", "ibp_node"]

Bounds = tuple[torch.Tensor, torch.Tensor]


def ibp_node(node: ConcreteNode, bounds: list[Bounds | None]) -> Bounds:
    """Interval of one node from the intervals of its inputs."""
    if node.op == "affine":
        out = None
        for i, m in zip(node.inputs, node.interval_weights, strict=True):
            term = torch.cat(bounds[i], -1) @ m  # [lower | upper] of W_i x_i
            out = term if out is None else out + term
        lo, up = out[:, : node.size], out[:, node.size :]
        if node.bias is not None:
            lo, up = lo + node.bias, up + node.bias
        return lo, up
    if node.op == "mul":
        (lx, ux), (ly, uy) = bounds[node.inputs[0]], bounds[node.inputs[1]]
        return node.primitive.interval(lx, ux, ly, uy)
    lo, up = bounds[node.inputs[0]]
    return node.primitive.interval(lo, up, node.params)


def ibp_bounds(graph: ConcreteGraph, lower: torch.Tensor, upper: torch.Tensor) -> Bounds:
    """IBP bounds ``(lower, upper)`` of the graph output over the input box ``[B, n]``."""
    bounds: list[Bounds | None] = [None] * len(graph.nodes)
    bounds[0] = (lower, upper)
    for node in graph.nodes[1 : graph.output + 1]:
        bounds[node.index] = ibp_node(node, bounds)
    return bounds[graph.output]
