"""The captured graph of a sampled-data loop: controller, then validated Taylor substeps of the plant.

For a plant ``x' = rhs(x, u)`` with period ``h`` and ``S`` substeps of ``tau = h / S``, the one-step map is::

    u = pi(x);  z_0 = [x; u]
    z_{j+1} = [P(z_j) + r_j; u]        r_j = flow-remainder(z_j),  j = 0 .. S-1
    x_next = z_S[:n]

with ``P`` the Taylor polynomial of the flow over ``tau`` ([`TaylorFlow`][reachopt.integration.flow.TaylorFlow]),
written in ordinary primitives, and ``r_j`` the remainder node whose bounds are validated intervals. One graph holds
the controller and every substep, so CROWN's linear bounds follow the state through the whole period; only the
remainders enter as intervals. The *enclosure graph* also outputs, per substep, a ``flow-enclosure`` node: a box that
contains the state during that substep.
"""

from __future__ import annotations

import torch
from torch import fx, nn

from ..errors import UnsupportedOperationError
from ..graph.capture import capture
from ..graph.graph import Graph, Node
from ..primitives.flow import flow_enclosure, flow_remainder
from ..systems.base import ODESystem
from .flow import TaylorFlow
from .intervals import PicardSettings

__all__ = ["SampledDataStep", "capture_rhs", "capture_sampled_data", "merge_common_subexpressions", "substeps",
           "taylor_flow"]

fx.wrap("flow_remainder")
fx.wrap("flow_enclosure")


class _RHS(nn.Module):
    """``z = [x; u] -> rhs(x, u)`` as a module of one input (captured in float64)."""

    def __init__(self, system: ODESystem) -> None:
        super().__init__()
        self.system = system
        self.register_buffer("_dtype", torch.zeros(1, dtype=torch.float64))

    def forward(self, z):
        n = self.system.state_dim
        return self.system.rhs(z[:, :n], z[:, n:])


def capture_rhs(system: ODESystem) -> Graph:
    """The plant's right-hand side captured into a graph of primitives (input ``[x; u]``, output ``x'``), with
    repeated subexpressions merged (``cos(theta)`` written five times is one node: the Taylor recurrences, and every
    bound computed over them, then handle it once)."""
    graph = capture(_RHS(system), system.state_dim + system.control_dim)
    if graph.output_shape != (system.state_dim,):
        raise UnsupportedOperationError(f"rhs(x, u) must return [batch, {system.state_dim}], got per-sample shape "
                                        f"{graph.output_shape}")
    return merge_common_subexpressions(graph)


def _key(node: Node, inputs: tuple[int, ...]) -> tuple:
    def data(e):
        return None if e is None else (tuple(e.value.shape), e.value.numpy().tobytes())

    if node.op == "mul":
        inputs = tuple(sorted(inputs))
    return (node.op, inputs, node.size, tuple(data(w) for w in node.weights), data(node.bias),
            tuple(sorted((k, data(v)) for k, v in node.params.items())))


def merge_common_subexpressions(graph: Graph) -> Graph:
    """The same graph with identical nodes (same operation, inputs, constants) merged. Only for graphs whose
    weights are all constants (a plant's right-hand side; otherwise it is returned unchanged)."""
    exprs = [e for n in graph.nodes for e in (*n.weights, n.bias, *n.params.values()) if e is not None]
    if not all(e.is_const for e in exprs):
        return graph
    index: dict[int, int] = {}
    seen: dict[tuple, int] = {}
    nodes: list[Node] = []
    for node in graph.nodes:
        inputs = tuple(index[i] for i in node.inputs)
        key = _key(node, inputs) if node.op != "input" else ("input",)
        if key in seen:
            index[node.index] = seen[key]
            continue
        new = Node(len(nodes), node.op, inputs, node.size, node.weights, node.bias, node.params, node.origin)
        seen[key] = index[node.index] = new.index
        nodes.append(new)
    return Graph(nodes, index[graph.output], graph.input_size, graph.output_shape)


def taylor_flow(system: ODESystem) -> TaylorFlow:
    """The integration oracle of ``system`` with its [`integration`][reachopt.systems.base.ODESystem.integration]
    settings."""
    s = system.integration
    return TaylorFlow(capture_rhs(system), system.state_dim, system.control_dim, system.period / s.substeps, s.order,
                      PicardSettings(s.picard_iterations, s.picard_splits),
                      simulation_steps=max(2, -(-system.simulation_substeps // s.substeps)), degree=s.degree)


class SampledDataStep(nn.Module):
    """``x -> x((k + 1) h)`` (and, with ``enclosures``, the substep enclosures after it) as traceable torch code."""

    def __init__(self, controller: nn.Module, flow: TaylorFlow, substeps: int, enclosures: bool = False) -> None:
        super().__init__()
        self.controller = controller
        self.flow = flow
        self.substeps = int(substeps)
        self.enclosures = bool(enclosures)

    def forward(self, x):
        z = torch.cat([x, self.controller(x)], 1)
        end, _, boxes = substeps(self.flow, z, self.substeps, self.enclosures)
        return torch.cat([end, *boxes], 1) if self.enclosures else end


def substeps(flow: TaylorFlow, z: torch.Tensor, count: int, enclosures: bool = True, starts: bool = False) -> tuple:
    """The validated substeps of a period from ``z = [x; u]`` (``u`` held), as traceable torch code:
    ``(x at the period's end, the state at each substep's start, each substep's flow-enclosure node)`` (the lists
    empty without ``starts`` / ``enclosures``)."""
    n, handle = flow.n, flow.handle
    u = z[:, n:]
    firsts, boxes = [], []
    for _ in range(count):
        if starts:
            firsts.append(z[:, :n])
        if enclosures:
            boxes.append(flow_enclosure(z, handle)[:, :n])
        r = flow_remainder(z, handle)
        z = torch.cat([flow.polynomial(z) + r[:, :n], u], 1)
    return z[:, :n], firsts, boxes


def capture_sampled_data(controller: nn.Module, flow: TaylorFlow, substeps: int, enclosures: bool) -> Graph:
    """Capture the sampled-data step (see the module docstring); the graph keeps ``flow`` alive."""
    graph = capture(SampledDataStep(controller, flow, substeps, enclosures), flow.n)
    graph.cache["flow"] = flow
    return graph
