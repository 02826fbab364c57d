"""alpha-CROWN: CROWN with optimised relaxation parameters (Xu et al. 2021).

Every backward pass (each intermediate target and the output) gets its own relaxation parameters per
row: slopes for elementwise primitives (any slope is sound, since offsets are recomputed exactly; ReLU
lower slopes live in [0, 1]) and plane mixtures in [0, 1] for products. They start at CROWN's choice and
are improved by Adam on the total output width. Every iterate is a sound bound, so the elementwise best
over iterates is returned: never looser than CROWN.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from ..graph.graph import ConcreteGraph
from .crown import crown_bounds

__all__ = ["AlphaCrownOptions", "alpha_crown_bounds"]


@dataclass(frozen=True)
class AlphaCrownOptions:
    """Settings of the alpha optimisation.

    Attributes:
        steps: number of Adam iterations.
        lr: Adam learning rate.
        differentiable: return bounds differentiable in the policy parameters (a final pass with the
            optimised, frozen relaxation parameters); otherwise detached best bounds.
    """

    steps: int = 20
    lr: float = 0.1
    differentiable: bool = False


class _AlphaState:
    """Relaxation parameters, created on first use for each (target pass, nonlinear node)."""

    def __init__(self, graph: ConcreteGraph) -> None:
        self.graph = graph
        self.params: dict[tuple[int, int], list[torch.Tensor]] = {}
        self.frozen = False

    def hook(self, target: int, idx: int, default: tuple, bounds: list) -> tuple:
        node = self.graph.nodes[idx]
        rows = 2 * self.graph.nodes[target].size
        key = (target, idx)
        if key not in self.params:
            if self.frozen:
                return default
            if node.op == "mul":
                ref = default[0]
                init = [torch.ones_like(ref), torch.ones_like(ref)]
            else:
                init = [default[0], default[2]]
            self.params[key] = [t.detach().expand(-1, rows, -1).clone().requires_grad_(True)
                                for t in init]
        p = self.params[key]
        if node.op == "mul":
            (lx, ux), (ly, uy) = bounds[node.inputs[0]], bounds[node.inputs[1]]
            lx, ux, ly, uy = (t.unsqueeze(1) for t in (lx, ux, ly, uy))
            return node.primitive.relax_mixed(lx, ux, ly, uy, p[0].clamp(0, 1), p[1].clamp(0, 1))
        lo, up = bounds[node.inputs[0]]
        k_l, k_u = node.primitive.project_slopes(lo.unsqueeze(1), up.unsqueeze(1), p[0], p[1])
        return node.primitive.relax_with_slopes(lo.unsqueeze(1), up.unsqueeze(1), k_l, k_u, node.params)

    def tensors(self) -> list[torch.Tensor]:
        return [t for pair in self.params.values() for t in pair]


def _detached(graph: ConcreteGraph) -> ConcreteGraph:
    nodes = []
    for n in graph.nodes:
        nodes.append(type(n)(n.index, n.op, n.inputs, n.size, tuple(w.detach() for w in n.weights),
                             n.bias.detach() if n.bias is not None else None,
                             {k: v.detach() for k, v in n.params.items()}, n.primitive, n.interval_suffices))
    return ConcreteGraph(nodes, graph.output, graph.needs_bounds, graph.dtype, graph.device)


def alpha_crown_bounds(
    graph: ConcreteGraph,
    lower: torch.Tensor,
    upper: torch.Tensor,
    options: AlphaCrownOptions | None = None,
    known: dict[int, tuple[torch.Tensor, torch.Tensor]] | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """alpha-CROWN bounds of the graph output over ``[lower, upper]`` (shape ``[B, n]``).

    ``known`` node bounds are intersected with the computed ones, as in
    [`crown_bounds`][reachopt.bounds.crown.crown_bounds].
    """
    opts = options or AlphaCrownOptions()
    det = _detached(graph)
    lo_in, up_in = lower.detach(), upper.detach()
    kdet = None if known is None else {i: (lo.detach(), up.detach()) for i, (lo, up) in known.items()}
    with torch.no_grad():
        best_l, best_u = crown_bounds(det, lo_in, up_in, known=kdet)
    state = _AlphaState(det)
    with torch.enable_grad():
        crown_bounds(det, lo_in, up_in, hook=state.hook, known=kdet)  # creates the parameters
        tensors = state.tensors()
        if tensors and opts.steps > 0:
            opt = torch.optim.Adam(tensors, lr=opts.lr)
            for _ in range(opts.steps):
                lo, up = crown_bounds(det, lo_in, up_in, hook=state.hook, known=kdet)
                best_l = torch.maximum(best_l, lo.detach())
                best_u = torch.minimum(best_u, up.detach())
                loss = (up - lo).sum()
                grads = torch.autograd.grad(loss, tensors, allow_unused=True)
                for t, g in zip(tensors, grads, strict=True):
                    t.grad = g
                opt.step()
            lo, up = crown_bounds(det, lo_in, up_in, hook=state.hook, known=kdet)
            best_l = torch.maximum(best_l, lo.detach())
            best_u = torch.minimum(best_u, up.detach())
    if not opts.differentiable:
        return best_l, best_u
    state.graph = graph
    for t in state.tensors():
        t.requires_grad_(False)
    state.frozen = True
    lo, up = crown_bounds(graph, lower, upper, hook=state.hook, known=known)
    return torch.maximum(lo, best_l), torch.minimum(up, best_u)
