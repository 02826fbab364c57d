"""Chains: how one period of a tube is bounded. The one extension point of the tube loop.

A chain has ``enclosures`` (whether its steps carry between-sample enclosures) and three methods: ``start(lower,
upper)`` begins from boxes ``[B, n]`` (or one box ``[n]``), ``next()`` gives the next period as a
[ChainStep][reachopt.engine.loop.ChainStep], and ``select(rows)`` gives a chain over some batch rows only (the cells
of a partition never interact, so any subset is bounded as it would be alone). [make_chain][reachopt.engine.chains.
make_chain] picks one for a verifier, a loop and ``unroll``:

* [FastTubeChain][reachopt.engine.chains.FastTubeChain]: the fast CROWN path bounds the whole tube at once (one
  autograd node for the tube); the default of ``reach(..., method="crown")`` for discrete-time plants;
* [StepperChain][reachopt.engine.chains.StepperChain]: any verifier's one-step stepper, or its unrolled stepper, and
  for a continuous-time plant the loop's enclosure graph (next state and substep enclosures in one pass);
* [SampledChain][reachopt.engine.sampled_chain.SampledChain]: unrolled windows of a continuous-time plant;
* [TaylorChain][reachopt.engine.taylor_chain.TaylorChain]: Taylor-model sets (``sets="taylor"``), which keep the
  dependence on ``X_0`` from period to period.

A new set representation (symbolic sets) is a new chain: the loop, the monitors and the tubes stay as they are.
"""

from __future__ import annotations

import operator
from typing import Any

import torch

from ..errors import ConfigError
from ..sets import Box
from .loop import ChainStep
from .sampled_chain import SampledChain
from .taylor_chain import TaylorChain

__all__ = ["FastTubeChain", "StepperChain", "make_chain"]

Tensor = torch.Tensor


class StepperChain:
    """A stepper (``Box -> StepResult``) iterated; ``enclosures``: it bounds a continuous-time loop's enclosure
    graph, whose output is the next state followed by the substep enclosures.

    A stateful stepper (unrolled windows) extends its window when it is passed back the box it returned last, so
    ``next`` passes back exactly that box; ``select`` starts a new window from the selected rows (sound, and looser
    only for the first ``unroll`` periods after it).
    """

    def __init__(self, stepper, state_dim: int, enclosures: bool) -> None:
        self.stepper, self.n, self.enclosures = stepper, int(state_dim), bool(enclosures)
        self.box: Box | None = None

    def start(self, lower: Tensor, upper: Tensor) -> None:
        """Begin from the boxes ``[B, n]`` (or one box ``[n]``)."""
        self.box = Box(lower, upper, validate=False)

    def next(self) -> ChainStep:
        """The next period."""
        result = self.stepper(self.box)
        box, n = result.box, self.n
        info = result.info if isinstance(result.info, dict) else {}
        if not self.enclosures:
            self.box = box
            return ChainStep(box.lower, box.upper, status=result.status, info=info)
        lo, up = box.lower, box.upper
        self.box = Box(lo[..., :n], up[..., :n], validate=False)
        return ChainStep(self.box.lower, self.box.upper, lo[..., n:].unflatten(-1, (-1, n)),
                         up[..., n:].unflatten(-1, (-1, n)), result.status, info)

    def select(self, rows: Tensor) -> StepperChain:
        """A chain over the batch rows ``rows`` only (this one is left as it is)."""
        out = StepperChain(self.stepper, self.n, self.enclosures)
        out.start(self.box.lower[rows], self.box.upper[rows])
        return out


class FastTubeChain:
    """The fast CROWN path's whole tube ([FastCrown.tube][reachopt.bounds.fast.FastCrown.tube]), computed at the
    first ``next`` for the periods left and then handed out period by period."""

    enclosures = False

    def __init__(self, engine, horizon: int, output_shape: tuple[int, ...]) -> None:
        self.engine, self.horizon, self.shape = engine, int(horizon), tuple(output_shape)
        self.lower = self.upper = None
        self.tube: tuple[Tensor, Tensor] | None = None
        self.times: list[float] = []
        self.done = self.first = 0

    def start(self, lower: Tensor, upper: Tensor) -> None:
        """Begin from the boxes ``[B, n]`` (or one box ``[n]``)."""
        self.lower, self.upper, self.tube, self.times, self.done = lower, upper, None, [], 0

    def next(self) -> ChainStep:
        """The next period (the first call bounds the whole tube)."""
        if self.tube is None:
            lows, ups = self.engine.tube(self.lower, self.upper, self.horizon - self.done, self.times)
            if tuple(lows.shape[-1:]) != self.shape:  # flat outputs to the output shape
                lows, ups = lows.reshape(*lows.shape[:-1], *self.shape), ups.reshape(*ups.shape[:-1], *self.shape)
            self.tube, self.first = (lows, ups), self.done
        self.done += 1
        t = self.done - self.first
        return ChainStep(self.tube[0][t], self.tube[1][t], seconds=self.times[t - 1] if len(self.times) >= t else None)

    def select(self, rows: Tensor) -> FastTubeChain:
        """A chain over the batch rows ``rows`` only (the computed tube is sliced, not recomputed)."""
        out = FastTubeChain(self.engine, self.horizon, self.shape)
        if self.tube is None:
            out.start(self.lower[rows], self.upper[rows])
        else:
            out.tube, out.first, out.times = (self.tube[0][:, rows], self.tube[1][:, rows]), self.first, self.times
        out.done = self.done
        return out


def unroll_steps(unroll: Any) -> int:
    """``unroll`` as an integer ``>= 1``.

    Raises:
        ConfigError: it is not one.
    """
    try:
        steps = operator.index(unroll)
    except TypeError:
        steps = 0
    if isinstance(unroll, bool) or steps < 1:
        raise ConfigError(f"unroll must be an integer >= 1, got {unroll!r}")
    return steps


def make_chain(verifier: Any, loop, box: Box, unroll: Any = 1, intermediate: str = "window",
               horizon: int | None = None, sets: str = "box", order: int = 2, symbols: int | None = None):
    """The chain that bounds ``loop`` with ``verifier`` from boxes like ``box`` (see the module docstring).

    ``unroll > 1`` bounds each sample box over up to ``unroll`` periods (``intermediate``: ``"window"`` or
    ``"step"``, see [reachopt.bounds.unrolled][]), for discrete-time and continuous-time plants alike. ``horizon``
    (when known) lets the fast path bound the whole tube at once. ``sets="taylor"`` gives the
    [TaylorChain][reachopt.engine.taylor_chain.TaylorChain] of polynomial ``order`` and at most ``symbols``
    symbolic-remainder columns (it bounds the controller with CROWN's linear bounds, rigorous in float64).

    Raises:
        ConfigError: a bad ``unroll``, ``sets`` or ``order``, a verifier that cannot unroll, or Taylor-model sets
            asked of another method than CROWN or with ``unroll > 1``.
    """
    steps = unroll_steps(unroll)
    if sets not in ("box", "taylor"):
        raise ConfigError(f"sets must be 'box' or 'taylor', got {sets!r}")
    if sets == "taylor":
        name = getattr(verifier, "name", type(verifier).__name__)
        if name != "crown":
            raise ConfigError(f"sets='taylor' composes the controller through CROWN's linear bounds; use "
                              f"method='crown', not {name!r}")
        if steps != 1:
            raise ConfigError("sets='taylor' keeps the dependence on X_0 across periods itself; use unroll=1")
        return TaylorChain(loop, order, symbols)
    sampled = bool(getattr(loop, "sampled_data", False))
    n = loop.state_dim
    if steps == 1:
        fast = getattr(verifier, "tube_engine", None)
        engine = fast(loop, box.dtype, box.device) if fast is not None and horizon is not None and not sampled else None
        if engine is not None:
            verifier.check(loop, None)
            return FastTubeChain(engine, horizon, tuple(loop.graph.output_shape))
        splits = sampled and bool(getattr(getattr(verifier, "capabilities", None), "sound", True))
        return StepperChain(verifier.stepper(loop.enclosure_view() if splits else loop, box.dtype, box.device), n,
                            splits)
    if getattr(verifier, "unrolled_stepper", None) is None:
        name = getattr(verifier, "name", type(verifier).__name__)
        raise ConfigError(f"method {name!r} does not support unroll; use ibp, crown or alpha-crown")
    if sampled:
        return SampledChain(verifier, loop, box.dtype, box.device, steps, intermediate)
    return StepperChain(verifier.unrolled_stepper(loop, box.dtype, box.device, steps, intermediate), n, False)
