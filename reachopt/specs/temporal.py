"""Properties over time of sampled-data loops, checked on reachable boxes and on trajectories.

A [TemporalProperty][reachopt.specs.temporal.TemporalProperty] is a conjunction of
[Clause][reachopt.specs.temporal.Clause]s. Each clause says *what* must hold -- the state lies inside a box
(``inside``), stays out of a box (``avoid``), or satisfies constraints ``g(x) >= 0`` written as text
(``constraint``, nonlinear ones included, see [reachopt.specs.expressions][]) -- and *when*: at the final time,
at all times, or over a window ``[t0, t1]`` of seconds. A clause over a window holds at every time of it
(``continuous``, the default): it is checked on the sample-time boxes ``R_k`` whose time ``k h`` lies in the
window **and** on the between-sample enclosures ``E_k`` (covering ``[k h, (k + 1) h]``) of every period whose
open interior meets the window. With ``continuous = false`` only the sample times count (for discrete-time
plants there is nothing in between).

Margins are signed (positive: satisfied with room): for ``inside`` the smallest distance to a face, for
``avoid`` the largest separation along a coordinate, for ``constraint`` the smallest ``g``. On a box the margin
is a lower bound of the margin of every point in it (interval arithmetic with outward rounding for
constraints; the signs of the face distances are exact in floating point). ``avoid`` and strict constraints
(``>``, ``<``) need a positive margin; ``inside`` and ``>=`` constraints a non-negative one.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from ..errors import ConfigError
from ..names import unknown_name
from .expressions import Constraint, parse_constraint

__all__ = ["Clause", "PropertyCheck", "TemporalProperty"]

KINDS = ("inside", "avoid", "constraint")
_TIME_TOL = 1e-9  # relative to the period: sample times within this of a window's end count as inside it


@dataclass(frozen=True)
class Clause:
    """One condition of a property (see the module docstring).

    Attributes:
        kind: ``"inside"``, ``"avoid"`` or ``"constraint"``.
        dims: coordinates of the box (0-based), for ``inside`` / ``avoid``.
        lower, upper: the box on ``dims``.
        constraints: for ``constraint``, the parsed constraints.
        window: ``None`` for the final time only, else ``(t0, t1)`` in seconds (``t1`` may be ``inf``).
        continuous: check every time of the window (enclosures between samples), not only sample times.
        name: a label for reports.
    """

    kind: str
    dims: tuple[int, ...] = ()
    lower: tuple[float, ...] = ()
    upper: tuple[float, ...] = ()
    constraints: tuple[Constraint, ...] = ()
    window: tuple[float, float] | None = None
    continuous: bool = True
    name: str = ""

    @property
    def strict(self) -> bool:
        """Whether the margin must be positive (``avoid``, strict constraints) rather than non-negative."""
        return self.kind == "avoid" or any(c.strict for c in self.constraints)

    def holds(self, margin) -> np.ndarray:
        """Which margins satisfy the clause (NaN never does)."""
        m = np.asarray(margin, dtype=np.float64)
        return (m > 0) if self.strict else (m >= 0)

    def point_margin(self, x: torch.Tensor) -> torch.Tensor:
        """Signed margins of points ``x [..., n]`` (torch, differentiable), shape ``[...]``."""
        if self.kind == "constraint":
            return torch.stack([c.points(x) for c in self.constraints]).min(0).values
        v = x[..., list(self.dims)]
        lo, up = torch.tensor(self.lower, dtype=x.dtype), torch.tensor(self.upper, dtype=x.dtype)
        if self.kind == "inside":
            return torch.minimum(v - lo, up - v).min(-1).values
        return torch.maximum(lo - v, v - up).max(-1).values

    def box_margin(self, lower, upper) -> np.ndarray:
        """A lower bound of the point margins over each box ``[lower, upper]`` (``[..., n]``), float64."""
        lo_b, up_b = _as_np(lower), _as_np(upper)
        if self.kind == "constraint":
            return np.min(np.stack([c.interval(lo_b, up_b)[0] for c in self.constraints]), axis=0)
        lo, up = np.asarray(self.lower), np.asarray(self.upper)
        bl, bu = lo_b[..., list(self.dims)], up_b[..., list(self.dims)]
        if self.kind == "inside":
            return np.minimum(bl - lo, up - bu).min(-1)
        return np.maximum(lo - bu, bl - up).max(-1)

    # ------------------------------------------------------------------ times
    def sample_steps(self, period: float, steps: int) -> list[int]:
        """The sample indices ``k`` (``0..steps``) whose time ``k h`` lies in the clause's window."""
        if self.window is None:
            return [steps]
        t0, t1 = self.window
        eps = _TIME_TOL * period
        return [k for k in range(steps + 1) if t0 - eps <= k * period <= t1 + eps]

    def periods(self, period: float, steps: int) -> list[int]:
        """The periods ``k`` (``0..steps-1``) whose open interior ``(k h, (k + 1) h)`` meets the window (empty for a
        final-time or sample-only clause)."""
        if self.window is None or not self.continuous:
            return []
        t0, t1 = self.window
        eps = _TIME_TOL * period
        return [k for k in range(steps) if (k + 1) * period > t0 + eps and k * period < t1 - eps]

    def describe(self, names: Sequence[str] | None = None) -> str:
        """One line: what and when."""
        when = "at the final time" if self.window is None else _window_text(self.window, self.continuous)
        if self.kind == "constraint":
            what = " and ".join(c.text for c in self.constraints)
        else:
            label = [(names[d] if names else f"x{d + 1}") for d in self.dims]
            box = ", ".join(f"{n} in [{lo:g}, {up:g}]" for n, lo, up in zip(label, self.lower, self.upper,
                                                                             strict=True))
            what = ("inside " if self.kind == "inside" else "outside ") + box
        return f"{what} {when}"

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready description."""
        if self.window is None:
            at: Any = "final"
        elif self.window == (0.0, float("inf")):
            at = "all"
        else:
            at = [self.window[0], self.window[1] if self.window[1] != float("inf") else None]
        d: dict[str, Any] = {"kind": self.kind, "at": at, "continuous": self.continuous}
        if self.kind == "constraint":
            d["constraints"] = [c.text for c in self.constraints]
        else:
            d["box"] = {f"x{i + 1}": [lo, up] for i, lo, up in zip(self.dims, self.lower, self.upper, strict=True)}
        return d


def _window_text(window: tuple[float, float], continuous: bool) -> str:
    t0, t1 = window
    span = "at all times" if t0 <= 0 and t1 == float("inf") else f"for t in [{t0:g}, {t1:g}]"
    return span + ("" if continuous else " (sample times)")


def _as_np(v) -> np.ndarray:
    if isinstance(v, torch.Tensor):
        return v.detach().to(torch.float64).cpu().numpy()
    return np.asarray(v, dtype=np.float64)


@dataclass
class PropertyCheck:
    """Result of checking a property on reachable sets.

    Attributes:
        satisfied: every clause holds on every box it concerns.
        margin: the smallest clause margin (``-inf`` when a needed enclosure is missing).
        failures: per failing clause, where it fails (``{"clause", "where", "k", "margin"}``).
    """

    satisfied: bool
    margin: float
    failures: list[dict[str, Any]] = field(default_factory=list)


Pieces = Sequence[tuple[Any, Any]]  # per step: (lower [P, n], upper [P, n]); P boxes whose union covers the set


class TemporalProperty:
    """A conjunction of [Clause][reachopt.specs.temporal.Clause]s over a horizon of ``steps`` periods."""

    def __init__(self, clauses: Sequence[Clause]) -> None:
        if not clauses:
            raise ConfigError("a property needs at least one clause")
        self.clauses = tuple(clauses)

    def check(self, boxes: Pieces, enclosures: Pieces | None, period: float,
              between_samples: bool = True) -> PropertyCheck:
        """Check on sample-time sets ``boxes[k]`` (``k = 0..K``) and between-sample sets ``enclosures[k]``
        (``k = 0..K-1``; ``None`` if there are none), each given as the boxes of its pieces.

        ``between_samples=False`` is for discrete-time systems, which have no states between samples: continuous
        clauses are then checked at the sample times only.
        """
        steps = len(boxes) - 1
        worst, failures = float("inf"), []
        for i, clause in enumerate(self.clauses):
            checks = [("sample", k, boxes[k]) for k in clause.sample_steps(period, steps)]
            needed = clause.periods(period, steps) if between_samples else []
            if needed and enclosures is None:
                failures.append({"clause": i, "where": "enclosure", "k": needed[0], "margin": float("-inf"),
                                 "reason": "no between-sample enclosures"})
                worst = float("-inf")
            elif needed:
                checks += [("enclosure", k, enclosures[k]) for k in needed]
            for where, k, (lo, hi) in checks:
                m = np.atleast_1d(clause.box_margin(lo, hi))
                ok = clause.holds(m)
                least = float(np.min(m)) if m.size and not np.isnan(m).any() else float("-inf")
                worst = min(worst, least)
                if not bool(np.all(ok)):
                    failures.append({"clause": i, "where": where, "k": k, "margin": least})
                    break
        return PropertyCheck(not failures, worst, failures)

    def clause_margins(self, samples: torch.Tensor, period: float, dense_times: torch.Tensor | None = None,
                       dense: torch.Tensor | None = None) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """Per clause, ``(times [T], margins [T, N])`` at the times it concerns (differentiable).

        ``samples [K+1, N, n]`` are the states at ``k h``; ``dense [M, N, n]`` are states at the times
        ``dense_times [M]`` strictly between samples (used by continuous clauses).
        """
        steps = samples.shape[0] - 1
        out = []
        for clause in self.clauses:
            ks = clause.sample_steps(period, steps)
            times = [torch.tensor([k * period for k in ks], dtype=samples.dtype)]
            parts = [clause.point_margin(samples[ks])] if ks else []
            if dense is not None and dense.shape[0] and clause.window is not None and clause.continuous:
                t0, t1 = clause.window
                sel = ((dense_times >= t0) & (dense_times <= t1)).nonzero().reshape(-1)
                if sel.numel():
                    parts.append(clause.point_margin(dense[sel]))
                    times.append(dense_times[sel].to(samples.dtype))
            if parts:
                out.append((torch.cat(times), torch.cat(parts)))
            else:
                out.append((torch.zeros(0, dtype=samples.dtype), samples.new_zeros((0, samples.shape[1]))))
        if not any(m.shape[0] for _, m in out):
            raise ConfigError("no clause of the property concerns any time of the horizon")
        return out

    def trajectory_margins(self, samples: torch.Tensor, period: float, dense_times: torch.Tensor | None = None,
                           dense: torch.Tensor | None = None) -> torch.Tensor:
        """Per trajectory, the smallest margin over the clauses and the times they concern, ``[N]``
        (differentiable; arguments as for [clause_margins][reachopt.specs.temporal.TemporalProperty.clause_margins])."""
        parts = [m for _, m in self.clause_margins(samples, period, dense_times, dense) if m.shape[0]]
        return torch.cat(parts).min(0).values

    def worst_point(self, samples: torch.Tensor, period: float, dense_times: torch.Tensor | None = None,
                    dense: torch.Tensor | None = None) -> tuple[float, float, int]:
        """``(margin, time, clause index)`` of the most violated point of one trajectory (``N = 1``)."""
        best = (float("inf"), float("nan"), -1)
        for i, (times, m) in enumerate(self.clause_margins(samples, period, dense_times, dense)):
            if m.shape[0]:
                j = int(torch.argmin(m[:, 0]))
                if float(m[j, 0]) < best[0]:
                    best = (float(m[j, 0]), float(times[j]), i)
        return best

    def describe(self, names: Sequence[str] | None = None) -> str:
        """The clauses, joined by ``and``."""
        return "; and ".join(c.describe(names) for c in self.clauses)

    def to_dict(self) -> list[dict[str, Any]]:
        """A JSON-ready description."""
        return [c.to_dict() for c in self.clauses]

    @classmethod
    def from_config(cls, items: Sequence[dict[str, Any]], n: int, horizon: float) -> TemporalProperty:
        """Build from problem-file tables (``[[property]]``), for states of ``n`` coordinates.

        Raises:
            ConfigError: an unknown kind or key, a malformed box, window or constraint.
        """
        if isinstance(items, dict):
            items = [items]
        if not isinstance(items, list) or not items:
            raise ConfigError("[[property]] must be one or more tables")
        return cls([_clause(item, n, horizon, i) for i, item in enumerate(items)])


_KEYS = {"kind", "box", "constraints", "at", "continuous", "name"}


def _clause(item: dict[str, Any], n: int, horizon: float, index: int) -> Clause:
    where = f"property {index + 1}"
    if not isinstance(item, dict):
        raise ConfigError(f"{where}: expected a table")
    for key in sorted(set(item) - _KEYS):
        raise ConfigError(str(unknown_name(f"key [[property]] {index + 1}", key, _KEYS)))
    kind = item.get("kind")
    if kind not in KINDS:
        raise ConfigError(f"{where}: kind must be one of {list(KINDS)}, got {kind!r}")
    window = _window(item.get("at", "all"), horizon, where)
    continuous = item.get("continuous", True)
    if not isinstance(continuous, bool):
        raise ConfigError(f"{where}: continuous must be true or false")
    name = str(item.get("name", f"{kind}-{index + 1}"))
    if kind == "constraint":
        texts = item.get("constraints")
        if isinstance(texts, str):
            texts = [texts]
        if not texts or not isinstance(texts, list) or "box" in item:
            raise ConfigError(f"{where}: a constraint clause needs constraints = ['lhs >= rhs', ...] and no box")
        cons = tuple(parse_constraint(t, n) for t in texts)
        return Clause(kind, constraints=cons, window=window, continuous=continuous, name=name)
    dims, lower, upper = _box(item.get("box"), n, where)
    if "constraints" in item:
        raise ConfigError(f"{where}: an {kind} clause takes a box, not constraints")
    return Clause(kind, dims, lower, upper, window=window, continuous=continuous, name=name)


def _window(at: Any, horizon: float, where: str) -> tuple[float, float] | None:
    if at == "final":
        return None
    if at == "all":
        return (0.0, float("inf"))
    if (isinstance(at, list) and len(at) == 2 and all(isinstance(t, int | float) and not isinstance(t, bool)
                                                      for t in at) and 0 <= at[0] <= at[1]):
        return (float(at[0]), float(at[1]))
    raise ConfigError(f"{where}: at must be 'final', 'all' or [t0, t1] with 0 <= t0 <= t1 (seconds), got {at!r}")


def _box(box: Any, n: int, where: str) -> tuple[tuple[int, ...], tuple[float, ...], tuple[float, ...]]:
    if not isinstance(box, dict) or not box:
        raise ConfigError(f"{where}: box must be a table such as {{ x1 = [lo, hi], x3 = [lo, hi] }}")
    dims, lower, upper = [], [], []
    for key, bounds in box.items():
        if not (isinstance(key, str) and key.startswith("x") and key[1:].isdigit() and 1 <= int(key[1:]) <= n):
            raise ConfigError(f"{where}: box coordinate {key!r} is not one of x1 .. x{n}")
        ok = (isinstance(bounds, list) and len(bounds) == 2
              and all(isinstance(b, int | float) and not isinstance(b, bool) for b in bounds)
              and float(bounds[0]) <= float(bounds[1]))
        if not ok:
            raise ConfigError(f"{where}: box bounds of {key} must be [lo, hi] numbers with lo <= hi, got {bounds!r}")
        dims.append(int(key[1:]) - 1)
        lower.append(float(bounds[0]))
        upper.append(float(bounds[1]))
    return tuple(dims), tuple(lower), tuple(upper)
