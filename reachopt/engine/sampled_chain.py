"""Reachable sets of a sampled-data loop over batches of cells: iterated or unrolled, with between-sample enclosures.

A chain of [reachopt.engine.chains][] (``start``, ``next``, ``select``): it bounds one batch of cells period after
period and can drop cells on the way ([`select`][reachopt.engine.sampled_chain.SampledChain.select]).
[`SampledChain`][reachopt.engine.sampled_chain.SampledChain] gives unrolled bounds ([reachopt.bounds.unrolled][]) of the
  loop's one-step graph: each sample box ``R_t`` is bounded through up to ``k`` periods from ``R_{t-k}``, which keeps
  the dependence between the coordinates for ``k`` periods (the wrapping effect of re-boxing every period is what
  makes iterated bounds of rotating dynamics grow). The substep enclosures of the period ``t-1 -> t`` come from the
  same computation: each substep's ``flow-remainder`` node reads the bounds of its input ``z_j = [x(t_j); u]`` in the
  window's last copy, and the plant's integration oracle turns that box into the substep's enclosure
  ([`enclosure_bounds`][reachopt.integration.flow.TaylorFlow.enclosure_bounds], memoised with the remainder).

Soundness of the enclosures: the last copy's node bounds contain the node's value on every trajectory reachable
from the cells (the induction of [reachopt.bounds.unrolled][]); the oracle's box contains the flow over the substep
from every point of its input box; so it contains the state on every reachable trajectory during the substep.
"""

from __future__ import annotations

import copy
from typing import Any

import torch

from ..errors import ConfigError
from ..primitives.flow import oracle_of
from .loop import ChainStep

__all__ = ["SampledChain", "select_rows"]

Tensor = torch.Tensor


def select_rows(value: Any, rows: Tensor, batch: int) -> Any:
    """``value`` with the batch rows ``rows`` kept: tensors whose first dimension is ``batch`` are indexed, others
    (broadcast rows of size 1, scalars) kept; tuples (named or not), lists and dicts are walked."""
    if isinstance(value, Tensor):
        return value[rows] if value.dim() and value.shape[0] == batch and batch > 1 else value
    if isinstance(value, tuple):
        items = [select_rows(v, rows, batch) for v in value]
        return type(value)._make(items) if hasattr(value, "_make") else tuple(items)
    if isinstance(value, list):
        return [select_rows(v, rows, batch) for v in value]
    if isinstance(value, dict):
        return {k: select_rows(v, rows, batch) for k, v in value.items()}
    return value


class SampledChain:
    """Unrolled bounds of a sampled-data loop with substep enclosures (see the module docstring).

    Args:
        verifier: a verifier with unrolled bounds (``ibp``, ``crown``, ``alpha-crown``).
        loop: a closed loop with a continuous-time plant.
        dtype, device: of the boxes.
        unroll: ``k >= 1``, the most periods a window holds.
        intermediate: ``"step"`` or ``"window"`` (see [reachopt.bounds.unrolled][]).
    """

    def __init__(self, verifier, loop, dtype: torch.dtype, device: torch.device, unroll: int,
                 intermediate: str = "step") -> None:
        from ..bounds.unrolled import UnrolledBounds

        kind = getattr(verifier, "_unrolled_kind", None)
        if kind is None:
            name = getattr(verifier, "name", type(verifier).__name__)
            raise ConfigError(f"method {name!r} does not support unroll; use ibp, crown or alpha-crown")
        if not getattr(loop, "sampled_data", False):
            raise ConfigError("SampledChain bounds loops with a continuous-time plant")
        verifier.check(loop, None)
        graph = loop.graph.materialize(dtype, device)
        self.n, self.unroll = loop.state_dim, int(unroll)
        self.chain = UnrolledBounds(graph, self.unroll, intermediate=intermediate, **kind())
        self.flows = [(node.inputs[0], oracle_of(node.params)) for node in graph.nodes if node.op == "flow-remainder"]
        if not self.flows:
            raise ConfigError("the loop's graph has no integration substeps")

    enclosures = True

    def start(self, lower: Tensor, upper: Tensor) -> None:
        """Begin from the batch of boxes ``[B, n]`` (or one box ``[n]``)."""
        self.single = lower.dim() == 1
        self.chain.start(lower.unsqueeze(0), upper.unsqueeze(0)) if self.single else self.chain.start(lower, upper)

    def next(self) -> ChainStep:
        """The next sample boxes ``[B, n]`` and the substep enclosures ``[B, S, n]`` (without ``B`` for one box)."""
        lengths = (len(self.chain.boxes), len(self.chain.nodes), len(self.chain.relaxations))
        try:
            with torch.no_grad():
                lo, up = self.chain.next()
                nodes = self.chain.nodes[-1]
                encs = [oracle.enclosure_bounds(*nodes[i]) for i, oracle in self.flows]
        except BaseException:  # leave the chain as it was: a caller may retry with fewer rows
            del self.chain.boxes[lengths[0]:], self.chain.nodes[lengths[1]:], self.chain.relaxations[lengths[2]:]
            raise
        n = self.n
        sub_lo = torch.stack([e[0][:, :n] for e in encs], 1)
        sub_hi = torch.stack([e[1][:, :n] for e in encs], 1)
        self._forget()
        out = [t.detach()[0] if self.single else t.detach() for t in (lo, up, sub_lo, sub_hi)]
        return ChainStep(*out)

    def _forget(self) -> None:
        """Drop the node bounds and relaxations no later window reads (older than ``unroll`` periods)."""
        old = len(self.chain.boxes) - self.unroll - 1
        for t in range(max(0, old - 2), max(0, old)):
            self.chain.nodes[t] = None
            self.chain.relaxations[t] = None

    def select(self, rows: Tensor) -> SampledChain:
        """A chain over the batch rows ``rows`` only, with its history (this one is left as it is)."""
        batch = self.chain.boxes[0][0].shape[0]
        out = copy.copy(self)
        out.chain = copy.copy(self.chain)
        out.chain.boxes = select_rows(self.chain.boxes, rows, batch)
        out.chain.nodes = select_rows(self.chain.nodes, rows, batch)
        out.chain.relaxations = select_rows(self.chain.relaxations, rows, batch)
        return out
