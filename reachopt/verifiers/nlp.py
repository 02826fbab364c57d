"""Worst-case search through the true closed loop with CasADi + IPOPT: falsification, never proof.

For each step ``t`` and state coordinate ``i``, [`worst_case`][reachopt.verifiers.nlp.worst_case] minimises and
maximises ``x_t[i]`` over
start states ``x_0`` in ``X_0`` (single shooting: ``x_t`` is the CasADi expression of ``t`` steps of the
captured graph, see [`reachopt.solvers.encode_casadi`][reachopt.solvers.encode_casadi]), from several starts: the
best of a sampled
batch, the centre of ``X_0`` and random points. Every point IPOPT returns is clipped into ``X_0`` and
re-simulated with the torch loop; only those torch states enter the result, so the boxes are *inner*
bounds: states really reached. The same search looks for counterexamples to a specification -- a start
state whose trajectory enters an obstacle (box or ball) or ends outside the goal.

Local optimisation on a nonconvex problem can miss the true extremes: a result is evidence, not proof
(``capabilities.sound`` is ``False``); it is the lower end of the interval a sound verifier must cover.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from ..errors import InvalidSetError, UnsupportedOperationError
from ..reach.interface import Capabilities, StepResult
from ..reach.tube import ReachTube
from ..sets import Ball, Box
from .sampling import AbstractInnerVerifier, InnerSearch, loop_dtype, run_search

__all__ = ["NLP", "Counterexample", "WorstCaseResult", "worst_case"]

LABEL = "falsification by local search: inner bounds and counterexamples, never a proof"

Region = Box | Ball


@dataclass
class Counterexample:
    """A start state whose true (torch re-simulated) trajectory violates the specification.

    Attributes:
        kind: ``"obstacle"`` (the state at ``step`` lies in obstacle ``region``) or ``"goal"`` (the final
            state lies outside the goal).
        region: index of the obstacle (``0`` for the goal).
        step: the step of the violation.
        x0: the start state (inside ``X_0``).
        trajectory: torch states ``x_0 .. x_step``, shape ``[step + 1, n]``.
    """

    kind: str
    region: int
    step: int
    x0: torch.Tensor
    trajectory: torch.Tensor

    @property
    def state(self) -> torch.Tensor:
        """The violating state ``x_step``."""
        return self.trajectory[-1]


@dataclass
class WorstCaseResult:
    """Result of [`worst_case`][reachopt.verifiers.nlp.worst_case].

    Attributes:
        tube: inner boxes ``R_0 = X_0 .. R_T`` (states reached by re-simulated start states).
        argmin, argmax: per step ``t``, ``[n, n]`` start states whose trajectories reach ``lower[i]`` /
            ``upper[i]`` of ``R_t`` (row ``i``).
        counterexamples: violations of the given obstacles / goal found by the search.
        model_error: largest ``|x_t(CasADi) - x_t(torch)|`` over the returned points (consistency of the
            CasADi expression with the torch loop).
        solves, converged: IPOPT solves run and how many reported success.
        label: what the result is (falsification, never proof).
    """

    tube: ReachTube
    argmin: list[torch.Tensor]
    argmax: list[torch.Tensor]
    counterexamples: list[Counterexample] = field(default_factory=list)
    model_error: float = 0.0
    solves: int = 0
    converged: int = 0
    label: str = LABEL

    @property
    def falsified(self) -> bool:
        """Whether a counterexample was found."""
        return bool(self.counterexamples)


def _as_region(region: Any, loop) -> tuple[Region, list[int]]:
    """``(shape, dims)`` of a Box / Ball, or of a [`reachopt.specs.Region`][reachopt.specs.regions.Region] (goal,
    obstacle)."""
    if not isinstance(region, Box | Ball) and hasattr(region, "shape") and hasattr(region, "dims"):
        shape, dims = region.shape, [int(d) for d in region.dims]
        if any(d < 0 or d >= loop.state_dim for d in dims):
            raise InvalidSetError(f"region dimensions {dims} outside the state's {loop.state_dim} dimensions")
        return shape, dims
    return region, _region_dims(region, loop)


def _region_dims(region: Region, loop) -> list[int]:
    n = loop.state_dim
    if isinstance(region, Ball):
        dims = list(region.dims)
    elif isinstance(region, Box):
        if region.lower.dim() != 1:
            raise InvalidSetError("a specification region must be a single box, not a batch")
        if region.dim == n:
            dims = list(range(n))
        else:
            pos = list(loop.system.positional_dims)
            if region.dim > len(pos):
                raise InvalidSetError(f"region box has {region.dim} dimensions; the state has {n} and "
                                      f"{len(pos)} positional dimensions")
            dims = pos[: region.dim]
    else:
        raise TypeError(f"a region must be a reachopt Box or Ball, got {type(region).__name__}")
    if any(d < 0 or d >= n for d in dims):
        raise InvalidSetError(f"region dimensions {dims} outside the state's {n} dimensions")
    return dims


def _inside(region: Region, dims: list[int], states: torch.Tensor) -> torch.Tensor:
    v = states[..., dims].to(torch.float64)
    if isinstance(region, Ball):
        return (v - region.center.to(v)).norm(dim=-1) <= region.radius
    return ((v >= region.lower.detach().to(v)) & (v <= region.upper.detach().to(v))).all(-1)


def _sq_distance(region: Region, dims: list[int], states: torch.Tensor) -> torch.Tensor:
    """Squared distance outside the region (ball: to the centre), for choosing starts."""
    v = states[..., dims].to(torch.float64)
    if isinstance(region, Ball):
        return ((v - region.center.to(v)) ** 2).sum(-1)
    lo, up = region.lower.detach().to(v), region.upper.detach().to(v)
    return ((lo - v).clamp(min=0) ** 2 + (v - up).clamp(min=0) ** 2).sum(-1)


def _ca_sq_distance(region: Region, dims: list[int], x, ca) -> Any:
    v = ca.vertcat(*[x[d] for d in dims])
    if isinstance(region, Ball):
        return ca.sumsqr(v - ca.DM(region.center.detach().to(torch.float64).numpy()))
    lo = ca.DM(region.lower.detach().to(torch.float64).numpy())
    up = ca.DM(region.upper.detach().to(torch.float64).numpy())
    return ca.sumsqr(ca.fmax(lo - v, 0)) + ca.sumsqr(ca.fmax(v - up, 0))


class _WorstCaseSearch(InnerSearch):
    """State of one search from ``X_0``: symbolic states, candidate start states and their torch states."""

    def __init__(self, loop, box: Box, starts: int, seed: int, seed_samples: int, ipopt: dict[str, Any],
                 obstacles: Sequence[Region] = ()) -> None:
        import casadi as ca

        from ..solvers.encode_casadi import casadi_step

        self.ca, self.loop, self.out_dtype = ca, loop, box.dtype
        self.dtype = loop_dtype(loop, torch.float64)
        self.n = loop.state_dim
        self.lo = box.lower.detach().to(torch.float64).cpu().numpy()
        self.hi = box.upper.detach().to(torch.float64).cpu().numpy()
        self.starts, self.rng, self.ipopt = max(int(starts), 1), np.random.default_rng(seed), ipopt
        xs = ca.SX.sym("x", self.n)
        self.step_fn = ca.Function("step", [xs], [casadi_step(loop, xs)])
        self.x0 = ca.SX.sym("x0", self.n)
        self.sym_states = [self.x0]
        self.t = 0
        b64 = box.detach().to(torch.float64, "cpu")
        seeds = [b64.sample(max(int(seed_samples), 0), generator=torch.Generator().manual_seed(seed)),
                 b64.center.reshape(1, -1)]
        if self.n <= 10:
            seeds.append(b64.corners())
        self.candidates = torch.cat(seeds)  # start states, float64
        self.current = self.candidates.to(self.dtype)  # their torch states at step t
        self.solves = self.converged = 0
        self.model_error = 0.0
        self.obstacles = [_as_region(r, loop) for r in obstacles]
        self.counterexamples: list[Counterexample] = []
        self._check_start_obstacles(b64)
        self.argmin: list[torch.Tensor] = [self._corner_starts(b64.lower)]
        self.argmax: list[torch.Tensor] = [self._corner_starts(b64.upper)]

    # ---------------------------------------------------------------- helpers
    def _corner_starts(self, corner: torch.Tensor) -> torch.Tensor:
        return corner.reshape(1, -1).expand(self.n, self.n).clone()

    def _simulate(self, x0: torch.Tensor, steps: int) -> torch.Tensor:
        """Torch states ``[steps + 1, m, n]`` of start states ``x0 [m, n]``."""
        x = x0.to(self.dtype)
        out = [x]
        with torch.no_grad():
            for _ in range(steps):
                x = self.loop(x)
                out.append(x)
        return torch.stack(out)

    def _solver(self, objective, param=None):
        """An IPOPT solver minimising ``objective(x0[, p])`` over ``x0``."""
        problem = {"x": self.x0, "f": objective}
        if param is not None:
            problem["p"] = param
        return self.ca.nlpsol("worst_case", "ipopt", problem, self.ipopt)

    def _solve(self, solver, starts: list[np.ndarray], p: np.ndarray | None = None) -> list[np.ndarray]:
        """Run ``solver`` over ``X_0`` from each start; the solutions clipped into ``X_0``."""
        ca = self.ca
        out = []
        extra = {} if p is None else {"p": ca.DM(p)}
        for s in starts:
            self.solves += 1
            try:
                res = solver(x0=ca.DM(s), lbx=ca.DM(self.lo), ubx=ca.DM(self.hi), **extra)
            except RuntimeError:
                continue  # an evaluation error at this start; the other starts still count
            self.converged += int(bool(solver.stats().get("success", False)))
            x = np.clip(np.asarray(res["x"], dtype=np.float64).reshape(-1), self.lo, self.hi)
            if np.all(np.isfinite(x)):
                out.append(x)
        return out

    def _starts(self, score: torch.Tensor) -> list[np.ndarray]:
        """Best candidate by ``score`` (lower is better), the centre, then random points."""
        best = self.candidates[int(torch.argmin(score))].numpy()
        pts = [best, (self.lo + self.hi) / 2]
        while len(pts) < self.starts:
            pts.append(self.lo + self.rng.random(self.n) * (self.hi - self.lo))
        return pts[: self.starts]

    def _add(self, points: list[np.ndarray], xt_expr) -> None:
        """Re-simulate new start states with torch and add them to the candidates."""
        if not points:
            return
        x0 = torch.as_tensor(np.stack(points), dtype=torch.float64)
        traj = self._simulate(x0, self.t)
        f = self.ca.Function("xt", [self.x0], [xt_expr])
        model = np.stack([np.asarray(f(p), dtype=np.float64).reshape(-1) for p in points])
        err = float(np.abs(model - traj[-1].to(torch.float64).numpy()).max())
        self.model_error = max(self.model_error, err)
        self.candidates = torch.cat([self.candidates, x0])
        self.current = torch.cat([self.current, traj[-1]])

    def _record(self, kind: str, region: int, index: int) -> None:
        x0 = self.candidates[index]
        traj = self._simulate(x0.reshape(1, -1), self.t)[:, 0]
        self.counterexamples.append(Counterexample(kind, region, self.t, x0.clone(), traj))

    def _check_start_obstacles(self, b64: Box) -> None:
        for j, (region, dims) in enumerate(self.obstacles):
            if isinstance(region, Ball):
                c = region.center.to(torch.float64)
                point = b64.center.clone()
                point[dims] = torch.minimum(torch.maximum(c, b64.lower[dims]), b64.upper[dims])
            else:
                point = b64.center.clone()
                point[dims] = (torch.maximum(b64.lower[dims], region.lower.to(torch.float64))
                               + torch.minimum(b64.upper[dims], region.upper.to(torch.float64))) / 2
            if bool(_inside(region, dims, point.reshape(1, -1))[0]):
                self.candidates = torch.cat([self.candidates, point.reshape(1, -1)])
                self.current = self.candidates.to(self.dtype)
                self._record("obstacle", j, self.candidates.shape[0] - 1)

    # ---------------------------------------------------------------- one step
    def advance(self) -> StepResult:
        start = time.perf_counter()
        ca = self.ca
        self.t += 1
        self.sym_states.append(self.step_fn(self.sym_states[-1]))
        with torch.no_grad():
            self.current = self.loop(self.current)
        xt = self.sym_states[-1]
        c = ca.SX.sym("c", self.n)
        solver = self._solver(ca.dot(c, xt), c)
        found: list[np.ndarray] = []
        for i in range(self.n):
            for sign in (1.0, -1.0):  # minimise x_t[i], then maximise it
                direction = np.zeros(self.n)
                direction[i] = sign
                score = sign * self.current[:, i].to(torch.float64)
                found += self._solve(solver, self._starts(score), direction)
        self._add(found, xt)
        self._search_obstacles(xt)
        lo_v, lo_i = self.current.min(0)
        up_v, up_i = self.current.max(0)
        self.argmin.append(self.candidates[lo_i].clone())
        self.argmax.append(self.candidates[up_i].clone())
        box = Box(lo_v.to(self.out_dtype), up_v.to(self.out_dtype), validate=False)
        status = f"falsification: {self.converged}/{self.solves} IPOPT solves converged (inner bound, not a proof)"
        info = {"inner": True, "label": LABEL, "model_error": self.model_error, "solves": self.solves,
                "converged": self.converged, "counterexamples": len(self.counterexamples)}
        return StepResult(box, time.perf_counter() - start, status, False, info)

    def _search_obstacles(self, xt) -> None:
        for j, (region, dims) in enumerate(self.obstacles):
            hit = _inside(region, dims, self.current)
            if not bool(hit.any()):
                dist = _sq_distance(region, dims, self.current)
                found = self._solve(self._solver(_ca_sq_distance(region, dims, xt, self.ca)), self._starts(dist))
                self._add(found, xt)
                hit = _inside(region, dims, self.current)
            if bool(hit.any()):
                self._record("obstacle", j, int(torch.nonzero(hit)[0, 0]))

    def check_goal(self, goal: Region) -> None:
        """Look for a final state outside ``goal`` (coordinate extremes, plus a distance search for balls)."""
        goal, dims = _as_region(goal, self.loop)
        if isinstance(goal, Ball):
            xt = self.sym_states[-1]
            dist = _sq_distance(goal, dims, self.current)
            solver = self._solver(-_ca_sq_distance(goal, dims, xt, self.ca))
            self._add(self._solve(solver, self._starts(-dist)), xt)
        outside = ~_inside(goal, dims, self.current)
        if bool(outside.any()):
            dist = torch.where(outside, _sq_distance(goal, dims, self.current), -1.0)
            self._record("goal", 0, int(torch.argmax(dist)))


def _ipopt_options(max_iter: int, tol: float, extra: dict[str, Any] | None) -> dict[str, Any]:
    opts: dict[str, Any] = {"ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes",
                            "ipopt.max_iter": int(max_iter), "ipopt.tol": float(tol), "error_on_fail": False}
    opts.update(extra or {})
    return opts


def worst_case(
    loop,
    box: Box,
    horizon: int,
    starts: int = 3,
    seed: int = 0,
    obstacles: Sequence[Region] = (),
    goal: Region | None = None,
    seed_samples: int = 256,
    max_iter: int = 60,
    tol: float = 1e-8,
    ipopt_options: dict[str, Any] | None = None,
    spec: Any = None,
) -> WorstCaseResult:
    """Worst-case search over ``x_0 in box`` for ``horizon`` steps of the true closed loop.

    Args:
        loop: the closed loop (its captured graph gives the CasADi expression; torch re-simulates).
        box: the initial set ``X_0`` (a single box).
        horizon: number of steps ``T``.
        starts: IPOPT starts per objective (best sampled point, centre, then random points).
        seed: seed of the sampled and random starts.
        obstacles: boxes / balls / [`reachopt.specs.Obstacle`][reachopt.specs.regions.Obstacle] to look for entries into
            at every step (a
            plain box with fewer dimensions than the state is over the system's positional dimensions).
        goal: region the final state should lie in; a final state outside it is a counterexample.
        spec: a [`reachopt.specs.ReachAvoid`][reachopt.specs.reach_avoid.ReachAvoid] (or anything with ``goal`` and
            ``obstacles``): its regions
            are added to ``obstacles`` and used as ``goal`` when ``goal`` is not given.
        seed_samples: uniform samples of ``X_0`` that seed the starts (they also count as found states).
        max_iter, tol, ipopt_options: IPOPT settings.

    Returns:
        [`WorstCaseResult`][reachopt.verifiers.nlp.WorstCaseResult]: inner boxes per step, the start states reaching
        each extreme, and
        counterexamples. Never a proof: local search may miss the extremes.
    """
    verifier = NLP(starts=starts, seed=seed, seed_samples=seed_samples, max_iter=max_iter, tol=tol,
                   ipopt_options=ipopt_options)
    verifier.check(loop, box)
    if not isinstance(box, Box) or box.lower.dim() != 1:
        raise InvalidSetError("worst_case needs X_0 as a single reachopt Box")
    if box.dim != loop.state_dim:
        raise InvalidSetError(f"X_0 has {box.dim} dimensions but the system state has {loop.state_dim}")
    if int(horizon) < 0:
        raise ValueError(f"horizon must be >= 0, got {horizon}")
    obstacles = list(obstacles)
    if spec is not None:
        obstacles += list(getattr(spec, "obstacles", ()) or ())
        goal = getattr(spec, "goal", None) if goal is None else goal
    search = verifier.search(loop, box, obstacles=obstacles)
    tube = run_search(search, box, horizon, verifier.name)
    if goal is not None:
        search.check_goal(goal)
    return WorstCaseResult(tube, search.argmin, search.argmax, search.counterexamples, search.model_error,
                           search.solves, search.converged)


class NLP(AbstractInnerVerifier):
    """CasADi + IPOPT worst-case search (inner bounds; falsification, never proof).

    Args:
        starts: IPOPT starts per objective.
        seed: seed of the sampled and random starts.
        seed_samples: uniform samples of ``X_0`` that seed the starts.
        max_iter, tol: IPOPT iteration limit and tolerance.
        ipopt_options: extra CasADi ``nlpsol`` options (e.g. ``{"ipopt.hessian_approximation": "limited-memory"}``).
    """

    name = "nlp"
    capabilities = Capabilities(sound=False, solver="ipopt")

    def __init__(self, starts: int = 3, seed: int = 0, seed_samples: int = 256, max_iter: int = 60,
                 tol: float = 1e-8, ipopt_options: dict[str, Any] | None = None) -> None:
        self.starts, self.seed, self.seed_samples = int(starts), int(seed), int(seed_samples)
        self.ipopt = _ipopt_options(max_iter, tol, ipopt_options)

    def accepts(self, loop, box: Box | None) -> str | None:
        """Rejects graphs with a primitive that has no CasADi encoding."""
        from ..primitives import PRIMITIVES
        from ..solvers.encode_casadi import register_casadi_encodings

        register_casadi_encodings()
        missing = sorted({n.op for n in loop.graph.nodes if n.op != "input"
                          and "casadi" not in PRIMITIVES[n.op].encodings})
        if missing:
            return f"no CasADi encoding for primitive(s) {missing}"
        return None

    def search(self, loop, box: Box, obstacles: Sequence[Region] = ()) -> InnerSearch:
        """A new worst-case search from ``box``."""
        try:
            return _WorstCaseSearch(loop, box, self.starts, self.seed, self.seed_samples, self.ipopt, obstacles)
        except ImportError as exc:  # pragma: no cover - casadi is a declared optional dependency
            raise UnsupportedOperationError(f"the nlp verifier needs casadi: {exc}") from exc

    def __repr__(self) -> str:
        return f"NLP(starts={self.starts}, seed={self.seed})"
