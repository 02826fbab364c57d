"""Reachable sets of a sampled-data loop over batches of cells: iterated or unrolled, with between-sample enclosures.

A *chain* bounds one batch of cells period after period and can drop cells on the way
([`select`][reachopt.reach.sampled_chain.SampledChain.select]), so that a caller checking a property after every
period spends later periods only on the cells still in play. Two kinds, one protocol (``start``, ``next``,
``select``):

* [`OneStepChain`][reachopt.reach.sampled_chain.OneStepChain]: iterated one-step bounds of the loop's enclosure graph
  (the next state and the substep enclosures in one pass), from any stateless stepper.
* [`SampledChain`][reachopt.reach.sampled_chain.SampledChain]: unrolled bounds ([reachopt.bounds.unrolled][]) of the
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
from ..sets import Box

__all__ = ["OneStepChain", "SampledChain", "select_rows"]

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


class OneStepChain:
    """Iterated one-step bounds through a stateless ``stepper`` (see the module docstring).

    ``enclosures``: the stepper bounds a continuous-time loop's enclosure graph, whose output is the next state
    followed by the substep enclosures.
    """

    def __init__(self, stepper, state_dim: int, enclosures: bool) -> None:
        self.stepper, self.n, self.enclosures = stepper, int(state_dim), bool(enclosures)
        self.lower: Tensor | None = None
        self.upper: Tensor | None = None

    def start(self, lower: Tensor, upper: Tensor) -> None:
        """Begin from the batch of boxes ``[B, n]``."""
        self.lower, self.upper = lower, upper

    def next(self) -> tuple[Tensor, Tensor, Tensor | None, Tensor | None]:
        """``(lower, upper)`` of the next sample boxes ``[B, n]`` and of the substep enclosures ``[B, S, n]``
        (``None`` without enclosures)."""
        box = self.stepper(Box(self.lower, self.upper, validate=False)).box
        lo, up, n = box.lower.detach(), box.upper.detach(), self.n
        self.lower, self.upper = lo[:, :n], up[:, :n]
        if not self.enclosures:
            return self.lower, self.upper, None, None
        return self.lower, self.upper, lo[:, n:].unflatten(1, (-1, n)), up[:, n:].unflatten(1, (-1, n))

    def select(self, rows: Tensor) -> OneStepChain:
        """A chain over the batch rows ``rows`` only (this one is left as it is)."""
        out = OneStepChain(self.stepper, self.n, self.enclosures)
        out.start(self.lower[rows], self.upper[rows])
        return out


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

    def start(self, lower: Tensor, upper: Tensor) -> None:
        """Begin from the batch of boxes ``[B, n]``."""
        self.chain.start(lower, upper)

    def next(self) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """``(lower, upper)`` of the next sample boxes ``[B, n]`` and of the substep enclosures ``[B, S, n]``."""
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
        return lo.detach(), up.detach(), sub_lo.detach(), sub_hi.detach()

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
