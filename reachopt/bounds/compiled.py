"""One-step bound computations compiled once with ``torch.compile`` and reused for every step.

Compiling the unrolled horizon is prohibitively slow (DESIGN.md section 7); compiling the one-step
function and calling it T times is what pays. The weights are inputs of the compiled function, so
parameter updates never trigger a recompilation; the graph structure (ops, clamp limits, primitive
records) is a constant of it. The eager functions stay the reference (tests, float64 certification).
"""

from __future__ import annotations

from collections.abc import Callable

import torch

from ..graph.graph import ConcreteGraph, ConcreteNode, Graph

__all__ = ["compiled_step", "flat_weights"]

StepFn = Callable[[ConcreteGraph, torch.Tensor, torch.Tensor], tuple[torch.Tensor, torch.Tensor]]


def flat_weights(concrete: ConcreteGraph) -> list[torch.Tensor]:
    """All weight and bias tensors of a concrete graph, in node order."""
    out: list[torch.Tensor] = []
    for n in concrete.nodes:
        out.extend(n.weights)
        if n.bias is not None:
            out.append(n.bias)
    return out


def _rebuild(template: ConcreteGraph, weights: list[torch.Tensor]) -> ConcreteGraph:
    it = iter(weights)
    nodes = []
    for n in template.nodes:
        w = tuple(next(it) for _ in n.weights)
        b = next(it) if n.bias is not None else None
        nodes.append(ConcreteNode(n.index, n.op, n.inputs, n.size, w, b, n.params, n.primitive, n.exact_from_input))
    return ConcreteGraph(nodes, template.output, template.needs_bounds, template.dtype, template.device)


def compiled_step(
    graph: Graph, fn: StepFn, dtype: torch.dtype, device: torch.device
) -> Callable[[list[torch.Tensor], torch.Tensor, torch.Tensor], tuple[torch.Tensor, torch.Tensor]]:
    """``step(weights, lower, upper)`` computing ``fn`` on ``graph``, compiled once per graph, dtype and device.

    The first call compiles (about a minute for the paper's unicycle on 2 cores); later calls, and
    later ``reach`` calls on the same loop, reuse the compiled code.
    """
    key = (fn.__module__, fn.__qualname__, dtype, torch.device(device))
    cache = graph.cache.setdefault("compiled", {})
    if key not in cache:
        template = graph.materialize(dtype, device)

        def step(weights, lower, upper):
            return fn(_rebuild(template, weights), lower, upper)

        cache[key] = torch.compile(step, dynamic=False)
    return cache[key]
