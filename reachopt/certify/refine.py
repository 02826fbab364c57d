"""Refinement of ``X_0`` for reach-avoid certificates: branch and bound over cells of the initial set.

[refine][reachopt.certify.refine.refine] starts from ``X_0`` as one cell and repeats, until proof,
counterexample or budget:

1. **bound** every new cell's reach tube, the cells of a round in tasks of ``cells_per_task`` batched cells
   ([reach_cells][reachopt.engine.tube.reach_cells]; any verifier and ``unroll``) on an executor (serial by
   default, or Ray: [reachopt.parallel][]; the cells are the same either way);
2. **score**: the spec holds when every cell's boxes clear every obstacle at every step and, at one common
   step ``t*``, every cell's box lies in the goal (the certificate's rule, boxes inflated by the tolerance);
   ``t*`` is the step whose worst cell is best, and a cell's margin is the smaller of its obstacle clearance
   and its goal margin at ``t*``;
3. **falsify**: true trajectories from the failing cells (centre, corners, random points) are simulated; one
   that hits an obstacle or never enters the goal, or sampled trajectories with no common step in the goal,
   is a counterexample and ends the search;
4. **split** each failing cell in half along the dimension the heuristic picks.

Heuristics (``RefineOptions.heuristic``): ``"gradient"`` differentiates each cell's margin with respect to
its bounds (CROWN is differentiable) and splits where the linearised gain of the worse half,
``min(-dm/du_d, dm/dl_d) * w_d / 2``, is largest; ``"widest"`` takes the widest dimension relative to
``X_0`` (nfl_veripy's uniform bisection); ``"lookahead"`` bounds both halves along every dimension and
keeps the split whose worse half is best (exact, ``n`` times the bounding work per round). The cells
returned are a cover of ``X_0`` by construction (halves share their midpoint exactly); certificates record
them and ``reachopt check`` verifies the cover and recomputes every cell.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import torch

from ..engine.tube import reach_cells
from ..errors import ConfigError
from ..parallel import AbstractExecutor, SerialExecutor
from ..reach.cells import bisect
from ..sets import Box
from ..specs import ReachAvoid
from .cells import CELLS_PER_TASK
from .rules import DEFAULT_TOLERANCE, inflate

__all__ = ["HEURISTICS", "CellScorer", "RefineOptions", "RefineResult", "refine", "trajectory_violation"]

HEURISTICS = ("gradient", "widest", "lookahead")
"""Names of the split heuristics."""


@dataclass(frozen=True)
class RefineOptions:
    """Budget and heuristic of a refinement.

    Attributes:
        time_limit: wall-clock budget in seconds (``None``: none); checked before each round.
        max_cells: stop when the cover would exceed this many cells.
        heuristic: one of [HEURISTICS][reachopt.certify.refine.HEURISTICS].
        samples: random trajectories simulated per failing cell and round (plus its centre and corners).
        seed: seed of the falsification samples.
        progress: show a progress bar (proven share of ``X_0``, cells proven / open).
        cells_per_task: cells bounded together in one task of the executor.
    """

    time_limit: float | None = 60.0
    max_cells: int = 20_000
    heuristic: str = "gradient"
    samples: int = 16
    seed: int = 0
    progress: bool = True
    cells_per_task: int = CELLS_PER_TASK


@dataclass
class RefineResult:
    """Outcome of [refine][reachopt.certify.refine.refine].

    Attributes:
        status: ``"verified"``, ``"falsified"`` or ``"unknown"`` (budget spent).
        cells: the cover of ``X_0`` reached (batched box ``[N, n]``).
        margins: each cell's margin at ``goal_step`` (``>= 0``: proven).
        goal_step: the common goal step ``t*`` of the last round (``None`` without a goal).
        counterexample: the violating trajectories (``None`` unless falsified).
        rounds: bounding rounds run; ``seconds``: wall time; ``history``: one record per round.
    """

    status: str
    cells: Box
    margins: torch.Tensor
    goal_step: int | None
    counterexample: dict[str, Any] | None
    rounds: int
    seconds: float
    history: list[dict[str, Any]] = field(default_factory=list)

    def summary(self) -> dict[str, Any]:
        """JSON-ready summary (without the cells)."""
        return {"status": self.status, "cells": int(self.cells.lower.shape[0]),
                "proven": int((self.margins >= 0).sum()), "goal_step": self.goal_step, "rounds": self.rounds,
                "seconds": self.seconds, "history": self.history}


class CellScorer:
    """Bounds cells and scores them against the spec (margins on the tolerance-inflated boxes), in tasks."""

    def __init__(self, loop, spec: ReachAvoid, verifier: Any, verifier_options: dict[str, Any], tol: float,
                 executor: AbstractExecutor | None = None, cells_per_task: int = CELLS_PER_TASK) -> None:
        opts = dict(verifier_options)
        unroll = int(opts.pop("unroll", 1))
        self.shared = (loop, spec, verifier, opts, unroll, tol)
        self.executor, self.cells_per_task = executor or SerialExecutor(), int(cells_per_task)

    def margins(self, cells: Box, grad: bool = False):
        """Per cell: obstacle clearance ``[N]``, goal margin per step ``[T+1, N]`` (``None`` without a goal), and
        with ``grad`` the gradients of each cell's own margin in its lower and upper bounds (else ``None``)."""
        k = self.cells_per_task
        units = [(cells.lower[i:i + k].detach(), cells.upper[i:i + k].detach(), grad)
                 for i in range(0, cells.lower.shape[0], k)]
        parts = [r.value for r in self.executor.map(_score_cells, units, shared=self.shared)]
        clear = torch.cat([p[0] for p in parts])
        goal = None if parts[0][1] is None else torch.cat([p[1] for p in parts], 1)
        grads = (torch.cat([p[2][0] for p in parts]), torch.cat([p[2][1] for p in parts])) if grad else None
        return clear, goal, grads

    @staticmethod
    def combine(clear: torch.Tensor, goal: torch.Tensor | None) -> tuple[int | None, torch.Tensor]:
        """``(t*, per-cell margin)``: clearance must be ``> 0``, the goal margin at ``t*`` ``>= 0``."""
        clear = torch.where(clear > 0, clear, torch.minimum(clear, torch.full_like(clear, -1e-300)))  # 0 fails
        if goal is None:
            return None, clear
        t_star = int(goal.min(1).values.argmax())
        return t_star, torch.minimum(clear, goal[t_star])


def refine(loop, initial_set: Box, spec: ReachAvoid, verifier: Any = "crown",
           verifier_options: dict[str, Any] | None = None, tolerance: float = DEFAULT_TOLERANCE,
           options: RefineOptions | None = None, executor: AbstractExecutor | None = None) -> RefineResult:
    """Split ``X_0`` into cells until ``spec`` is proven on every cell, falsified, or the budget is spent.

    ``verifier`` and ``verifier_options`` (``{"unroll": k}`` and the verifier's constructor options) bound
    each cell; everything runs in float64. ``executor`` bounds the cells of each round in tasks (serial by
    default; a [RayExecutor][reachopt.parallel.ray_executor.RayExecutor] gives the same cells and verdict).

    Raises:
        ConfigError: the spec is not reach-avoid, or an unknown heuristic.
    """
    opts = options or RefineOptions()
    if not isinstance(spec, ReachAvoid):
        raise ConfigError("refinement supports reach-avoid specs (invariance certificates search S instead)")
    if opts.heuristic not in HEURISTICS:
        raise ConfigError(f"unknown refinement heuristic {opts.heuristic!r}; choose one of {HEURISTICS}")
    loop = loop.to(torch.float64)
    x0 = initial_set.detach().to(torch.float64)
    params = [p for p in loop.parameters() if p.requires_grad]
    for p in params:  # gradients are taken with respect to the cells only
        p.requires_grad_(False)
    try:
        scorer = CellScorer(loop, spec, verifier, verifier_options or {}, tolerance, executor, opts.cells_per_task)
        search = _Search(loop, x0, spec, scorer, opts)
        return search.run()
    finally:
        for p in params:
            p.requires_grad_(True)


class _Search:
    """The state of one branch and bound: cells, their scores, the falsifier and the budget."""

    def __init__(self, loop, x0: Box, spec: ReachAvoid, scorer: CellScorer, opts: RefineOptions) -> None:
        self.loop, self.x0, self.spec, self.scorer, self.opts = loop, x0, spec, scorer, opts
        self.scale = torch.where(x0.width > 0, x0.width, torch.ones_like(x0.width))
        self.gen = torch.Generator().manual_seed(opts.seed)
        self.excluders: dict[int, torch.Tensor] = {}  # step -> a sampled trajectory outside the goal then
        self.start = time.perf_counter()
        self.cells = Box(x0.lower[None], x0.upper[None], validate=False)
        self.grads: tuple[torch.Tensor, torch.Tensor] | None = None
        self.clear, self.goal = self._score(self.cells)

    def _score(self, cells: Box) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Bound ``cells``; with the gradient heuristic also keep the margins' gradients in their bounds."""
        if self.opts.heuristic != "gradient":
            clear, goal, _ = self.scorer.margins(cells)
            return clear, goal
        clear, goal, grads = self.scorer.margins(cells, grad=True)
        if self.grads is None:
            self.grads = grads
        else:
            self.grads = (torch.cat([self.grads[0], grads[0]]), torch.cat([self.grads[1], grads[1]]))
        return clear, goal

    def run(self) -> RefineResult:
        """Rounds of score, falsify and split until a verdict or the budget."""
        from tqdm import tqdm

        history: list[dict[str, Any]] = []
        bar = tqdm(total=100.0, disable=not self.opts.progress, desc="refine X_0", unit="%", dynamic_ncols=True,
                   bar_format="{l_bar}{bar}| {n:.1f}% proven [{elapsed}{postfix}]")
        try:
            while True:
                t_star, margin = self.scorer.combine(self.clear, self.goal)
                failing = margin < 0
                record = self._record(len(history), failing)
                history.append(record)
                bar.n = record["proven_share"] * 100
                bar.set_postfix({"proven": record["proven"], "open": record["open"]}, refresh=True)
                status, cex = self._verdict(failing)
                if status is not None:
                    return RefineResult(status, self.cells, margin, t_star, cex, len(history),
                                        time.perf_counter() - self.start, history)
                self._split(failing, t_star)
        finally:
            bar.close()

    def _record(self, round_: int, failing: torch.Tensor) -> dict[str, Any]:
        vol = torch.where(self.x0.width > 0, self.cells.width, torch.ones_like(self.cells.width)).prod(-1)
        share = float((vol[~failing].sum() / vol.sum()).detach())
        return {"round": round_, "cells": int(failing.numel()), "proven": int((~failing).sum()),
                "open": int(failing.sum()), "proven_share": share, "seconds": time.perf_counter() - self.start}

    def _verdict(self, failing: torch.Tensor) -> tuple[str | None, dict[str, Any] | None]:
        if not bool(failing.any()):
            return "verified", None
        cex = self._falsify(failing)
        if cex is not None:
            return "falsified", cex
        over_time = self.opts.time_limit is not None and time.perf_counter() - self.start >= self.opts.time_limit
        if over_time or self.cells.lower.shape[0] + int(failing.sum()) > self.opts.max_cells:
            return "unknown", None
        return None, None

    # ------------------------------------------------------------------ falsification
    def _falsify(self, failing: torch.Tensor) -> dict[str, Any] | None:
        """Simulate trajectories from the failing cells; a violation is a counterexample."""
        lo, up = self.cells.lower[failing], self.cells.upper[failing]
        u = torch.rand(lo.shape[0], self.opts.samples, lo.shape[1], generator=self.gen, dtype=lo.dtype)
        pts = [((lo + up) / 2)[:, None], (lo[:, None] + u * (up - lo)[:, None])]
        if lo.shape[1] <= 6:
            bits = torch.tensor([[(k >> d) & 1 for d in range(lo.shape[1])] for k in range(2 ** lo.shape[1])],
                                dtype=torch.bool)
            pts.append(torch.where(bits[None], up[:, None], lo[:, None]))
        x = torch.cat(pts, 1).reshape(-1, lo.shape[1])
        states = [x]
        with torch.no_grad():
            for _ in range(self.spec.horizon):
                states.append(self.loop(states[-1]))
        return trajectory_violation(self.spec, torch.stack(states), self.excluders)

    # ------------------------------------------------------------------ splitting
    def _split(self, failing: torch.Tensor, t_star: int | None) -> None:
        """Bisect every failing cell along the heuristic's dimension; bound the halves in one batch."""
        if self.opts.heuristic == "lookahead":
            children, keep, scores = self._lookahead(failing, t_star)
        else:
            dims = self._gradient_dims(failing) if self.opts.heuristic == "gradient" else self._widest(failing)
            children, keep = bisect(self.cells, failing, dims)
            if self.grads is not None:
                self.grads = (self.grads[0][keep], self.grads[1][keep])
            scores = self._score(children)
        self.cells = Box(torch.cat([self.cells.lower[keep], children.lower]),
                         torch.cat([self.cells.upper[keep], children.upper]), validate=False)
        self.clear = torch.cat([self.clear[keep], scores[0]])
        self.goal = None if self.goal is None else torch.cat([self.goal[:, keep], scores[1]], 1)

    def _widest(self, failing: torch.Tensor) -> torch.Tensor:
        rel = self.cells.width[failing] / self.scale
        return torch.where(self.x0.width > 0, rel, torch.full_like(rel, -1.0)).argmax(-1)

    def _gradient_dims(self, failing: torch.Tensor) -> torch.Tensor:
        """Per failing cell, the dimension whose halving gains most on the worse half (linearised)."""
        g_lo, g_up = self.grads[0][failing], self.grads[1][failing]
        half = self.cells.width[failing] / 2
        gain = torch.minimum(-g_up, g_lo) * half
        gain = torch.where(self.x0.width > 0, gain, torch.full_like(gain, -torch.inf))
        flat = gain.max(-1).values <= 0  # no first-order gain anywhere: fall back to the widest dimension
        return torch.where(flat, self._widest(failing), gain.argmax(-1))

    def _lookahead(self, failing: torch.Tensor, t_star: int | None):
        """Bound both halves along every dimension; keep, per cell, the split whose worse half is best."""
        n, k = self.x0.dim, int(failing.sum())
        dims = torch.arange(n).repeat_interleave(k)
        which = failing.repeat(n)
        stacked = Box(self.cells.lower.repeat(n, 1), self.cells.upper.repeat(n, 1), validate=False)
        children, _ = bisect(stacked, which, dims)
        clear, goal, _ = self.scorer.margins(children)
        _, margin = self.scorer.combine(clear, goal)
        worse = torch.minimum(margin[: n * k], margin[n * k:]).reshape(n, k)
        worse = torch.where((self.x0.width > 0)[:, None], worse, torch.full_like(worse, -torch.inf))
        best = worse.argmax(0)
        rows = best * k + torch.arange(k)
        pick = torch.cat([rows, rows + n * k])
        kept = Box(children.lower[pick], children.upper[pick], validate=False)
        scores = (clear[pick], None if goal is None else goal[:, pick])
        return kept, (~failing).nonzero().flatten(), scores


def _score_cells(shared: tuple, unit: tuple) -> tuple:
    """One task: ``(clearance [K], goal margins [T+1, K] or None, gradients or None)`` of a batch of cells.

    With ``grad``, each cell's own margin (its clearance, or the smaller of it and its best goal margin) is
    differentiated in the cell's bounds, for the gradient heuristic. Runs on a worker.
    """
    loop, spec, verifier, options, unroll, tol = shared
    lo, up, grad = unit
    if grad:
        lo, up = lo.clone().requires_grad_(True), up.clone().requires_grad_(True)
    with torch.set_grad_enabled(grad):
        boxes = reach_cells(loop, Box(lo, up, validate=False), spec.horizon, verifier, unroll, rigorous=True,
                            **options)
        b_lo, b_up = inflate(torch.stack([b.lower for b in boxes]), torch.stack([b.upper for b in boxes]), tol)
        clear = torch.full(b_lo.shape[:2], torch.inf, dtype=b_lo.dtype)
        for o in spec.obstacles:
            clear = torch.minimum(clear, o.clear_margin(b_lo, b_up))
        clear = clear.min(0).values
        goal = spec.goal.inside_margin(b_lo, b_up) if spec.goal is not None else None
    grads = None
    if grad:
        own = clear if goal is None else torch.minimum(clear, goal.max(0).values)
        g_lo, g_up = torch.autograd.grad(own.sum(), (lo, up), allow_unused=True)
        grads = tuple(torch.zeros_like(lo) if g is None else g for g in (g_lo, g_up))
    return clear.detach(), None if goal is None else goal.detach(), grads


def trajectory_violation(spec: ReachAvoid, states: torch.Tensor,
                         excluders: dict[int, torch.Tensor]) -> dict[str, Any] | None:
    """A counterexample among sampled trajectories ``[T+1, N, n]``.

    ``excluders`` keeps, per step, one sampled trajectory (of any round) outside the goal at that step; when
    every step has one, no common goal step exists for the samples, which falsifies the spec.
    """
    for j, o in enumerate(spec.obstacles):
        hit = o.contains_points(states)
        if bool(hit.any()):
            t, i = (int(v) for v in hit.nonzero()[0])
            return _witness([states[:, i]], f"trajectory enters obstacle {j} at step {t}")
    if spec.goal is None:
        return None
    inside = spec.goal.contains_points(states)
    never = ~inside.any(0)
    if bool(never.any()):
        return _witness([states[:, int(never.nonzero()[0])]], "trajectory never enters the goal")
    for t in range(inside.shape[0]):
        if t not in excluders and not bool(inside[t].all()):
            excluders[t] = states[:, int((~inside[t]).nonzero()[0])]
    if len(excluders) < inside.shape[0]:
        return None
    unique: list[torch.Tensor] = []
    for traj in excluders.values():
        if not any(torch.equal(traj, u) for u in unique):
            unique.append(traj)
    return _witness(unique, "no step at which all sampled trajectories are in the goal")


def _witness(trajectories: list[torch.Tensor], reason: str) -> dict[str, Any]:
    """The counterexample record: why, the initial states and the simulated trajectories."""
    return {"reason": reason, "initial_states": [t[0].tolist() for t in trajectories],
            "trajectories": [t.tolist() for t in trajectories]}
