"""The core's bound methods as verifiers: IBP, CROWN and alpha-CROWN (torch, differentiable)."""

from __future__ import annotations

import copy
import time

import torch

from ..bounds.alpha_crown import AlphaCrownOptions, alpha_crown_bounds
from ..bounds.crown import crown_bounds
from ..bounds.ibp import ibp_bounds
from ..errors import ConfigError
from ..reach.interface import AbstractVerifier, Capabilities, StepResult
from ..sets import Box

__all__ = ["CROWN", "IBP", "AlphaCROWN"]


class _TorchBounds(AbstractVerifier):
    """Shared machinery: materialise the graph once per reach, then bound each step.

    With ``compile=True`` the one-step function is compiled with ``torch.compile`` on first use and
    reused for every step and every later reach on the same loop (training); the eager path is the
    default and the reference.
    """

    compile: bool = False
    fast: bool = False

    def _compute(self, graph, lower, upper):  # pragma: no cover - abstract
        raise NotImplementedError

    def _engine(self, loop, dtype, device):
        """The loop's fast CROWN engine for ``dtype``/``device`` (kept with the graph, so kernels persist)."""
        from ..bounds.fast import FastCrown

        if self.compile and getattr(getattr(loop, "loop", loop), "sampled_data", False):
            raise ConfigError("compile=True is not available for continuous-time plants: validated integration "
                              "decides per box (a-priori enclosures, finiteness checks), which compiled kernels "
                              "cannot trace; use compile=False (the fast path then runs eager)")
        engines = loop.graph.cache.setdefault("fast_crown", {})
        key = (dtype, torch.device(device), self.compile)
        if key not in engines:
            engines[key] = FastCrown(loop.graph, dtype, device, compile=self.compile)
        return engines[key]

    def tube_engine(self, loop, dtype, device):
        """The loop's fast engine ([FastCrown][reachopt.bounds.fast.FastCrown]) that bounds a whole tube at once
        (one autograd node for the tube), or ``None`` when this verifier does not run the fast path."""
        return self._engine(loop, dtype, device) if self.fast else None

    def _one_step(self, loop, dtype, device):
        graph = loop.graph
        if self.fast:
            return self._engine(loop, dtype, device).stepper()
        concrete = graph.materialize(dtype, device)
        if not self.compile:
            return lambda lo, up: self._compute(concrete, lo, up)
        from ..bounds.compiled import compiled_step, flat_weights

        fn = compiled_step(graph, type(self)._compute_fn, dtype, device)
        weights = flat_weights(concrete)
        return lambda lo, up: fn(weights, lo, up)

    def stepper(self, loop, dtype, device):
        self.check(loop, None)
        graph = loop.graph
        one_step = self._one_step(loop, dtype, device)

        shape = tuple(graph.output_shape)

        def step(box: Box) -> StepResult:
            start = time.perf_counter()
            lo, up = box.lower, box.upper
            single = lo.dim() == 1
            if single and not self.fast:  # the fast path takes one box [n] as it is
                lo, up = lo.unsqueeze(0), up.unsqueeze(0)
            nl, nu = one_step(lo, up)
            if single and not self.fast:
                nl, nu = nl[0], nu[0]
            if tuple(nl.shape[nl.dim() - 1 :]) != shape:  # flat outputs to the output shape
                lead = nl.shape[:-1]
                nl, nu = nl.reshape(*lead, *shape), nu.reshape(*lead, *shape)
            return StepResult(Box(nl, nu, validate=False), time.perf_counter() - start)

        return step

    def _bounds(self, loop, box):
        return self.stepper(loop, box.dtype, box.device)(box)

    # ----------------------------------------------------------------- unrolled (issue 13)
    def _unrolled_kind(self) -> dict:
        return {"method": self.name}

    def unrolled_stepper(self, loop, dtype, device, unroll: int, intermediate: str = "window"):
        """A stepper bounding each ``R_t`` over the ``unroll``-step graph from ``R_{t-unroll}``.

        The stepper remembers the boxes it returned: passing back the box it returned last extends the
        chain by one step; any other box starts a new chain from it (see
        [UnrolledBounds][reachopt.bounds.unrolled.UnrolledBounds]).
        """
        from ..bounds.unrolled import UnrolledBounds

        self.check(loop, None)
        if getattr(self, "compile", False):
            raise ConfigError("compile=True compiles one-step bounds; unroll > 1 runs eager (drop compile)")
        graph = loop.graph
        chain = UnrolledBounds(graph.materialize(dtype, device), unroll, intermediate=intermediate,
                               **self._unrolled_kind())
        state: dict = {"last": None}

        def step(box: Box) -> StepResult:
            start = time.perf_counter()
            single = box.lower.dim() == 1
            if box is not state["last"]:
                lo, up = (box.lower.unsqueeze(0), box.upper.unsqueeze(0)) if single else (box.lower, box.upper)
                chain.start(lo, up)
            nl, nu = chain.next()
            shape = graph.output_shape
            nl, nu = nl.reshape(nl.shape[0], *shape), nu.reshape(nu.shape[0], *shape)
            if single:
                nl, nu = nl[0], nu[0]
            state["last"] = Box(nl, nu, validate=False)
            return StepResult(state["last"], time.perf_counter() - start)

        return step


class IBP(_TorchBounds):
    """Interval bound propagation: fastest, loosest."""

    name = "ibp"
    capabilities = Capabilities(differentiable=True)
    _compute_fn = staticmethod(ibp_bounds)

    def __init__(self, compile: bool = False) -> None:
        self.compile = bool(compile)

    def _compute(self, graph, lower, upper):
        return ibp_bounds(graph, lower, upper)


class CROWN(_TorchBounds):
    """CROWN backward linear bound propagation with CROWN intermediate bounds.

    Args:
        compile: run every step through compiled kernels of the planned CROWN step
            ([`reachopt.bounds.compiled`][reachopt.bounds.compiled]): a one-off compile (or a load from the disk
            cache), then several times faster per step. Needs ``fast``.
        fast: the fast path ([`reachopt.bounds.fast`][reachopt.bounds.fast], the default): the reference's bounds
            and gradients, from planned steps outside autograd, in round-to-nearest. ``fast=False`` is the
            reference [`crown_bounds`][reachopt.bounds.crown.crown_bounds], rounded outward in float64, which
            certification and ``verify`` use ([rigorous][reachopt.verifiers.core.CROWN.rigorous]).
    """

    name = "crown"
    capabilities = Capabilities(differentiable=True)
    _compute_fn = staticmethod(crown_bounds)

    def __init__(self, compile: bool = False, fast: bool | None = None) -> None:
        self.compile = bool(compile)
        self.fast = True if fast is None else bool(fast)
        if self.compile and not self.fast:
            raise ConfigError("compiled CROWN is the fast path: compile=True needs fast=True (or fast=None)")

    def rigorous(self) -> CROWN:
        """A copy on the reference path (``fast=False``), whose bounds are rounded outward in float64."""
        if not self.fast:
            return self
        out = copy.copy(self)
        out.fast = out.compile = False
        return out

    def __repr__(self) -> str:
        return f"CROWN(compile={self.compile}, fast={self.fast})"

    def _compute(self, graph, lower, upper):
        return crown_bounds(graph, lower, upper)


class AlphaCROWN(_TorchBounds):
    """alpha-CROWN: CROWN with relaxation parameters optimised per step (never looser than CROWN)."""

    name = "alpha-crown"
    capabilities = Capabilities(differentiable=True)

    def __init__(self, steps: int = 20, lr: float = 0.1, differentiable: bool = False) -> None:
        self.options = AlphaCrownOptions(steps=steps, lr=lr, differentiable=differentiable)

    def _compute(self, graph, lower, upper):
        return alpha_crown_bounds(graph, lower, upper, self.options)

    def _unrolled_kind(self) -> dict:
        return {"method": self.name, "alpha": self.options}

    def __repr__(self) -> str:
        return f"AlphaCROWN(steps={self.options.steps}, lr={self.options.lr})"


