"""``milp-unrolled``: one MILP over the whole T-step loop: the exact reachable box per step (the reference).

Design: the reachable set after ``t`` steps is a whole-horizon quantity, so it cannot come from
one-step bounds of the previous box. The verifier unrolls ``t`` copies of the captured graph
(state of copy ``s + 1`` = output of copy ``s``) and solves ``2n`` MILPs on the last state, for
``t = 1 .. T``. Big-M constants of copy ``s`` come from CROWN over the exact box ``E_s`` already
found (sound, and tight). The [`MILPUnrolled`][reachopt.verifiers.milp_unrolled.MILPUnrolled] verifier makes this
available from
``reach(..., method="milp-unrolled")``: its stepper remembers the chain, so when ``reach`` passes back
the box the stepper itself returned, it extends the unrolled problem by one step instead of bounding
the image of that box; a box it did not produce starts a new chain, and then the first step equals
``milp``'s one-step bound. Only piecewise-linear loops (ReLU, clamp, abs, affine) are accepted, where
the result is exact up to the stated tolerance. Every bound is proved as in [`milp`][reachopt.verifiers.milp] (a
safe branch and bound over the unrolled MILP, aimed at HiGHS's dual bound), so the boxes are rigorous.
"""

from __future__ import annotations

import time
from typing import Any, ClassVar

import torch

from ..reach.interface import Capabilities, StepResult
from ..sets import Box
from ..solvers.encode_cvxpy import PIECEWISE_LINEAR
from .lp import crown_node_bounds
from .milp import MILP, MilpOutcome, finish_step

__all__ = ["MILPUnrolled"]


class _Chain:
    """Unrolled copies of the graph from one initial box (one cell)."""

    def __init__(self, graph, lower: torch.Tensor, upper: torch.Tensor) -> None:
        self.graph = graph
        self.models: list[Any] = []
        self.links: list[Any] = []
        self.box = (lower.reshape(1, -1), upper.reshape(1, -1))  # the exact box of the latest state

    def extend(self, verifier: MILP) -> tuple[list[MilpOutcome], tuple]:
        """Add one step; return the rigorous outcome of each of the ``2m`` objectives and CROWN's box of the step."""
        import cvxpy as cp

        from ..solvers.encode_cvxpy import CvxpyModel

        crown_out, nodes = crown_node_bounds(self.graph, *self.box)
        model = CvxpyModel(self.graph, "cvxpy-milp", copies=1)
        model.set_bounds(nodes)
        if self.models:
            self.links.append(model.vars[0] == self.models[-1].vars[self.graph.output])
        self.models.append(model)
        constraints = [c for mdl in self.models for c in mdl.constraints] + self.links
        m = self.graph.nodes[self.graph.output].size
        c = cp.Parameter((1, m))
        problem = cp.Problem(cp.Minimize(cp.sum(cp.multiply(c, model.vars[self.graph.output]))), constraints)
        eye = torch.eye(m, dtype=torch.float64)
        outcomes = []
        for row in torch.cat([eye, -eye]):
            c.value = row.reshape(1, -1).numpy()
            outcomes.append(verifier.minimise(problem))
        return outcomes, crown_out


class MILPUnrolled(MILP):
    """Exact reachable boxes of piecewise-linear loops by MILPs over the unrolled horizon.

    Takes the options of [`MILP`][reachopt.verifiers.milp.MILP]. Use through ``reach(...,
    method="milp-unrolled")``.
    """

    name: ClassVar[str] = "milp-unrolled"
    capabilities: ClassVar[Capabilities] = Capabilities(
        exact_for_piecewise_linear=True, primitives=PIECEWISE_LINEAR - {"input", "affine"}, solver="highs")

    def accepts(self, loop, box):
        reason = super().accepts(loop, box)
        if reason is not None:
            return reason + " (the unrolled MILP is exact only for piecewise-linear loops)"
        return None

    def stepper(self, loop, dtype, device):
        self.check(loop, None)
        graph = loop.graph.materialize(torch.float64)
        shape = loop.graph.output_shape
        state: dict[str, Any] = {"chains": None, "last": None}

        def step(box: Box) -> StepResult:
            start = time.perf_counter()
            if box is not state["last"] or state["chains"] is None:
                lo, up = box.lower.detach().double(), box.upper.detach().double()
                lo, up = lo.reshape(-1, lo.shape[-1]), up.reshape(-1, up.shape[-1])
                state["chains"] = [_Chain(graph, lo[b], up[b]) for b in range(lo.shape[0])]
            outcomes, crowns = [], []
            for chain in state["chains"]:
                outs, crown_out = chain.extend(self)
                outcomes.append(outs)
                crowns.append(crown_out)
            crown_out = (torch.cat([c[0] for c in crowns]), torch.cat([c[1] for c in crowns]))
            result = finish_step(outcomes, crown_out, box, shape, 0.0, True, self)
            out = result.box
            for b, chain in enumerate(state["chains"]):
                lo_b = out.lower.detach().double().reshape(-1, out.dim)[b:b + 1]
                up_b = out.upper.detach().double().reshape(-1, out.dim)[b:b + 1]
                chain.box = (lo_b, up_b)
            state["last"] = out
            result.time = time.perf_counter() - start
            return result

        return step
