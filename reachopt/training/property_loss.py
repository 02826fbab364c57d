"""Training losses from a problem file's property: each clause scored on the reachable boxes it concerns.

A [TemporalProperty][reachopt.specs.temporal.TemporalProperty] says what must hold and when; verification checks
each clause on the sample-time boxes ``R_k`` whose time lies in the clause's window and on the between-sample
enclosures ``E_k`` of the periods it meets. [PropertyLoss][reachopt.training.property_loss.PropertyLoss] scores the
same sets, differentiably in the policy's parameters, with one hinge per clause kind, each normalised by the size
of the clause's box so that clauses of different scales weigh alike:

| clause | loss on a box ``[l, u]`` (mean over the times and cells it concerns) |
|---|---|
| ``inside`` ``[a, b]`` | ``sum_i (relu(a_i + d_i - l_i) + relu(u_i - b_i + d_i)) / w_i``: every face pushed inside |
| ``avoid`` ``[a, b]`` | ``relu(m - max_i max(a_i - u_i, l_i - b_i) / w_i)``: separated along one coordinate |
| ``constraint`` ``g >= 0`` | ``relu(-min g)`` over the box's corners and centre (a relaxation, not a bound) |

with ``w = b - a`` (1 where the box is unbounded), ``d = margin * w`` and ``m = margin``: the margin asks for
room, so that the rigorous sets of verification, slightly wider than the training ones, still satisfy it. A
``volume`` term (``sum_i log(1 + (u_i - l_i) / s_i)`` with ``s`` the state's scale, mean over the tube; the
logarithm keeps the gradient of a blown-up set bounded) keeps the sets small.
A tube shorter than the problem's horizon is scored on the times it reaches, with the ``grow`` weight added to the
volume term.

[trajectory_loss][reachopt.training.property_loss.trajectory_loss] scores simulated trajectories the same way
(``relu(margin - g / w)`` per point and clause), which gives a signal over the whole horizon even while the sets of
a poor controller still blow up.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import torch

from ..errors import ConfigError
from ..specs.temporal import Clause, TemporalProperty

__all__ = ["PropertyLoss", "SetsForLoss", "trajectory_loss"]

_CORNER_LIMIT = 8
"""Up to this many coordinates, a constraint clause is scored on every corner of a box; above, on 64 fixed points."""


@dataclass
class SetsForLoss:
    """The sets a loss scores: corners ``[K+1, C, n]`` of ``R_0..R_K`` per cell and, for a continuous-time plant,
    ``[K, C, n]`` of each period's enclosure (``None`` for a discrete-time one)."""

    lower: torch.Tensor
    upper: torch.Tensor
    enc_lower: torch.Tensor | None = None
    enc_upper: torch.Tensor | None = None

    @classmethod
    def from_tube(cls, tube) -> SetsForLoss:
        """The per-cell sets of a [ReachTube][reachopt.reach.tube.ReachTube] (its hulls without a partition)."""
        if tube.cells is not None:
            lo = torch.stack([b.lower for b in tube.cells])
            hi = torch.stack([b.upper for b in tube.cells])
        else:
            lo = torch.stack([b.lower.reshape(1, -1) for b in tube])
            hi = torch.stack([b.upper.reshape(1, -1) for b in tube])
        cells = getattr(tube, "enclosure_cells", None)
        if tube.cells is not None and cells is not None:
            return cls(lo, hi, torch.stack([e.lower for e in cells]), torch.stack([e.upper for e in cells]))
        if tube.enclosures is not None:
            return cls(lo, hi, torch.stack([e.lower.reshape(1, -1) for e in tube.enclosures]),
                       torch.stack([e.upper.reshape(1, -1) for e in tube.enclosures]))
        return cls(lo, hi)


def _width(lower: tuple[float, ...], upper: tuple[float, ...], dtype: torch.dtype) -> torch.Tensor:
    w = torch.tensor(upper, dtype=torch.float64) - torch.tensor(lower, dtype=torch.float64)
    return torch.where(torch.isfinite(w) & (w > 0), w, torch.ones_like(w)).to(dtype)


class PropertyLoss:
    """The weighted clause losses of the module docstring.

    Args:
        prop: the property.
        period, steps: the problem's sample period and number of periods.
        continuous: whether enclosures between samples are scored (continuous-time plants).
        margin: the room asked for, as a share of each clause box's width (``avoid``: of the separation).
        volume: weight of the volume term (``0``: off).
        scale: per-coordinate state scale for the volume term (``[n]``; default ones).
        grow: weight added to the volume term when the tube is shorter than the horizon (a curriculum's tube: its
            sets, made smaller, reach further).

    Raises:
        ConfigError: no clause concerns a time after the start (nothing a controller could change).
    """

    def __init__(self, prop: TemporalProperty, period: float, steps: int, continuous: bool, margin: float = 0.05,
                 volume: float = 0.0, scale: torch.Tensor | None = None, grow: float = 0.0) -> None:
        self.prop, self.period, self.steps, self.continuous = prop, float(period), int(steps), bool(continuous)
        self.margin, self.volume, self.scale, self.grow = float(margin), float(volume), scale, float(grow)
        self.where = [self._times(c) for c in prop.clauses]
        if not any(ks or ps for ks, ps in self.where):
            raise ConfigError("the property concerns no time after the start, so no controller can change it: "
                              "training needs a clause at a later sample time or over a window of the horizon")

    def _times(self, clause: Clause) -> tuple[list[int], list[int]]:
        """Sample indices ``k >= 1`` and periods the clause is checked on (``R_0 = X_0`` is not the controller's)."""
        ks = [k for k in clause.sample_steps(self.period, self.steps) if k >= 1]
        ps = clause.periods(self.period, self.steps) if self.continuous else []
        return ks, ps

    def __call__(self, sets: SetsForLoss) -> tuple[torch.Tensor, dict[str, float], float]:
        """``(loss, terms, worst margin)``: the differentiable loss, its terms by clause kind (for the logs) and the
        smallest box margin over the clauses (float64 numbers of the training sets, not a bound)."""
        total = sets.lower.new_zeros(())
        terms: dict[str, float] = {}
        worst = float("inf")
        horizon = sets.lower.shape[0] - 1  # a tube shorter than the problem's (a curriculum) scores what it has
        for clause, (ks, ps) in zip(self.prop.clauses, self.where, strict=True):
            lo, hi = self._pick(sets, [k for k in ks if k <= horizon], [k for k in ps if k < horizon])
            if lo is None:
                continue
            value = _CLAUSE_LOSS[clause.kind](clause, lo, hi, self.margin)
            total = total + value
            terms[clause.kind] = terms.get(clause.kind, 0.0) + float(value.detach())
            m = clause.box_margin(lo.detach().double().numpy(), hi.detach().double().numpy())
            worst = min(worst, float(m.min()))
        weight = self.volume + (self.grow if horizon < self.steps else 0.0)
        if weight:
            scale = self.scale if self.scale is not None else torch.ones(sets.lower.shape[-1])
            vol = torch.log1p((sets.upper[1:] - sets.lower[1:]) / scale.to(sets.lower.dtype)).sum(-1).mean()
            total = total + weight * vol
            terms["volume"] = float(vol.detach())
        return total, terms, worst

    @staticmethod
    def _pick(sets: SetsForLoss, ks: list[int], ps: list[int]):
        parts_lo, parts_hi = [], []
        if ks:
            parts_lo.append(sets.lower[ks].reshape(-1, sets.lower.shape[-1]))
            parts_hi.append(sets.upper[ks].reshape(-1, sets.upper.shape[-1]))
        if ps and sets.enc_lower is not None:
            parts_lo.append(sets.enc_lower[ps].reshape(-1, sets.enc_lower.shape[-1]))
            parts_hi.append(sets.enc_upper[ps].reshape(-1, sets.enc_upper.shape[-1]))
        if not parts_lo:
            return None, None
        return torch.cat(parts_lo), torch.cat(parts_hi)


def _inside(clause: Clause, lo: torch.Tensor, hi: torch.Tensor, margin: float) -> torch.Tensor:
    dims = list(clause.dims)
    a = torch.tensor(clause.lower, dtype=lo.dtype)
    b = torch.tensor(clause.upper, dtype=lo.dtype)
    w = _width(clause.lower, clause.upper, lo.dtype)
    d = margin * w
    below = torch.relu(torch.nan_to_num(a + d, neginf=-1e300) - lo[:, dims])
    above = torch.relu(hi[:, dims] - torch.nan_to_num(b - d, posinf=1e300))
    return ((below + above) / w).sum(-1).mean()


def _avoid(clause: Clause, lo: torch.Tensor, hi: torch.Tensor, margin: float) -> torch.Tensor:
    dims = list(clause.dims)
    a = torch.tensor(clause.lower, dtype=lo.dtype)
    b = torch.tensor(clause.upper, dtype=lo.dtype)
    w = _width(clause.lower, clause.upper, lo.dtype)
    separation = torch.maximum(a - hi[:, dims], lo[:, dims] - b) / w
    return torch.relu(margin - separation.max(-1).values).mean()


def _points(lo: torch.Tensor, hi: torch.Tensor) -> torch.Tensor:
    """Corners and centre of each box (or 64 fixed points in high dimension), ``[P, B, n]``, differentiable."""
    n = lo.shape[-1]
    if n <= _CORNER_LIMIT:
        r = torch.tensor(list(itertools.product((0.0, 1.0), repeat=n)), dtype=lo.dtype)
    else:
        r = torch.rand(64, n, generator=torch.Generator().manual_seed(0), dtype=torch.float64).to(lo.dtype)
    r = torch.cat([r, torch.full((1, n), 0.5, dtype=lo.dtype)])
    return lo[None] + r[:, None, :] * (hi - lo)[None]


def _constraint(clause: Clause, lo: torch.Tensor, hi: torch.Tensor, margin: float) -> torch.Tensor:
    g = clause.point_margin(_points(lo, hi))  # [P, B]
    return torch.relu(-g.min(0).values).mean()


_CLAUSE_LOSS = {"inside": _inside, "avoid": _avoid, "constraint": _constraint}


def _clause_scale(clause: Clause) -> float:
    if clause.kind == "constraint":
        return 1.0
    return float(_width(clause.lower, clause.upper, torch.float64).mean())


def trajectory_loss(prop: TemporalProperty, period: float, samples: torch.Tensor, dense_times: torch.Tensor | None,
                    dense: torch.Tensor | None, margin: float = 0.05) -> tuple[torch.Tensor, float]:
    """``(loss, worst margin)`` of simulated trajectories (``samples [K+1, N, n]``, ``dense [M, N, n]`` at
    ``dense_times``): the mean over points of ``relu(margin - g / w)`` per clause, ``g`` the point's margin and ``w``
    the clause box's mean width (differentiable; not a bound)."""
    total, worst = samples.new_zeros(()), float("inf")
    for clause, (_, m) in zip(prop.clauses, prop.clause_margins(samples, period, dense_times, dense), strict=True):
        if m.shape[0] == 0:
            continue
        w = _clause_scale(clause)
        total = total + torch.relu(margin - m / w).mean()
        worst = min(worst, float(m.detach().min()))
    return total, worst
