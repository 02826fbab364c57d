"""Loss terms on reachable boxes (the paper's terms) and their weighted sum.

Every term takes stacked corners ``lower, upper`` of shape ``[K, n]`` (one row per step) and
returns a scalar summed over the rows; the :class:`Objective` chooses the rows (``R_1..R_T``, or
from ``t_inv`` for the invariance term). All terms are differentiable in the corners.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import torch

from .specs import Goal, Invariance, Obstacle, ReachAvoid, Region

__all__ = [
    "TERMS",
    "Objective",
    "goal_distance",
    "invariance",
    "obstacle_entry",
    "obstacle_proximity",
    "overlap",
    "velocity",
    "volume",
]


def _rows(x: torch.Tensor) -> torch.Tensor:
    return x.reshape(-1, x.shape[-1])


def overlap(lower: torch.Tensor, upper: torch.Tensor, region: Region) -> torch.Tensor:
    """``sum_t prod_i max(min(ub_i, c_i + r_i) - max(lb_i, c_i - r_i), 0)`` over the region's dims.

    A ball region uses its bounding box ``c +- r`` (as the paper's formula does).
    """
    lo, up = _rows(lower)[:, region.dims], _rows(upper)[:, region.dims]
    r_lo, r_up = (t.to(lo) for t in region.bounding_box())
    side = torch.clamp(torch.minimum(up, r_up) - torch.maximum(lo, r_lo), min=0)
    return side.prod(-1).sum()


def goal_distance(lower: torch.Tensor, upper: torch.Tensor, center: torch.Tensor, dims: Sequence[int]) -> torch.Tensor:
    """``sum_t || (ub + lb) / 2 - x_g ||_2`` over ``dims``."""
    mid = (_rows(lower)[:, list(dims)] + _rows(upper)[:, list(dims)]) / 2
    return (mid - center.to(mid)).norm(dim=-1).sum()


def volume(lower: torch.Tensor, upper: torch.Tensor, dims: Sequence[int] | None = None,
           reference: float | None = None, mode: str = "raw") -> torch.Tensor:
    """Box volume ``sum_t prod_i (ub_i - lb_i)`` over ``dims`` (all if ``None``).

    ``mode``: ``"raw"``; ``"normalized"`` divides by ``reference`` (vol(X_0)); ``"bias"`` uses
    ``|vol - reference| / reference`` (the authors' quadrotor notebook).
    """
    w = _rows(upper) - _rows(lower)
    if dims is not None:
        w = w[:, list(dims)]
    vol = w.prod(-1)
    if mode == "raw":
        return vol.sum()
    if reference is None or not reference > 0:
        raise ValueError(f"volume mode {mode!r} needs a positive reference volume, got {reference}")
    if mode == "normalized":
        return (vol / reference).sum()
    if mode == "bias":
        return ((vol - reference).abs() / reference).sum()
    raise ValueError(f"unknown volume mode {mode!r}; choose 'raw', 'normalized' or 'bias'")


def invariance(lower: torch.Tensor, upper: torch.Tensor) -> torch.Tensor:
    """``sum_t ||ub_{t+1} - ub_t||_2 + ||lb_{t+1} - lb_t||_2`` over consecutive rows."""
    lo, up = _rows(lower), _rows(upper)
    if lo.shape[0] < 2:
        return lo.sum() * 0
    return (up[1:] - up[:-1]).norm(dim=-1).sum() + (lo[1:] - lo[:-1]).norm(dim=-1).sum()


def velocity(lower: torch.Tensor, upper: torch.Tensor, dims: Sequence[int]) -> torch.Tensor:
    """``sum_t sum_v |ub_v| + |lb_v|`` over the velocity coordinates ``dims``."""
    d = list(dims)
    return _rows(upper)[:, d].abs().sum() + _rows(lower)[:, d].abs().sum()


def _nearest_distance(lower, upper, center, dims):
    lo, up = _rows(lower)[:, list(dims)], _rows(upper)[:, list(dims)]
    c = center.to(lo)
    nearest = torch.minimum(torch.maximum(c, lo), up)
    return (nearest - c).norm(dim=-1)


def obstacle_entry(lower: torch.Tensor, upper: torch.Tensor, center: torch.Tensor, radius: float,
                   dims: Sequence[int]) -> torch.Tensor:
    """``sum_t max(r - ||n_t - o||, 0)^2`` with ``n_t = clamp(o, lb, ub)`` the box point nearest the centre."""
    return torch.clamp(radius - _nearest_distance(lower, upper, center, dims), min=0).pow(2).sum()


def obstacle_proximity(lower: torch.Tensor, upper: torch.Tensor, center: torch.Tensor, radius: float,
                       dims: Sequence[int], margin: float = 1.0) -> torch.Tensor:
    """``sum_t max(r + m - ||n_t - o||, 0)^2`` (a soft margin ``m`` around the obstacle)."""
    return torch.clamp(radius + margin - _nearest_distance(lower, upper, center, dims), min=0).pow(2).sum()


TERMS = ("goal", "goal_overlap", "obstacle_overlap", "vol", "inv", "vel", "obs_entry", "obs_prox")
"""Term names a weights config may use. ``loss = sum_k weight_k * term_k``: a reward has a negative weight."""


@dataclass
class Objective:
    """The weighted sum of loss terms for one spec.

    Attributes:
        weights: term name -> weight (``TERMS``); a goal-overlap reward has a negative weight.
        spec: the spec whose goal and obstacles the terms use.
        vol_dims: coordinates of the volume term (``None``: full state).
        vol_mode: ``"raw"``, ``"normalized"`` or ``"bias"`` (see :func:`volume`).
        reference_volume: vol(X_0) over ``vol_dims`` (for the normalised modes).
        vel_dims: coordinates of the velocity term.
        prox_margin: margin ``m`` of the proximity term.
        t_inv: first step of the invariance term (default: the spec's ``t_inv``).
    """

    weights: Mapping[str, float]
    spec: ReachAvoid | Invariance
    vol_dims: Sequence[int] | None = None
    vol_mode: str = "raw"
    reference_volume: float | None = None
    vel_dims: Sequence[int] = ()
    prox_margin: float = 1.0
    t_inv: int | None = None
    _checked: bool = field(default=False, repr=False)

    def _check(self) -> None:
        unknown = sorted(set(self.weights) - set(TERMS))
        if unknown:
            raise ValueError(f"unknown loss term(s) {unknown}; known terms: {list(TERMS)}")
        goal_terms = {"goal", "goal_overlap"} & {k for k, w in self.weights.items() if w}
        if goal_terms and self.spec.goal is None:
            raise ValueError(f"loss terms {sorted(goal_terms)} need a goal but the spec has none")
        if {"obs_entry", "obs_prox"} & {k for k, w in self.weights.items() if w}:
            boxes = [o for o in self.spec.obstacles if not o.is_ball]
            if boxes:
                raise ValueError("obs_entry / obs_prox are defined for ball obstacles (nearest point to the ball "
                                 f"centre); these obstacles are boxes: {boxes}")
        if self.weights.get("vel") and not self.vel_dims:
            raise ValueError("the vel term needs vel_dims (the velocity coordinates)")
        if self.weights.get("inv") and self._t_inv() is None:
            raise ValueError("the inv term needs t_inv (from an Invariance spec or the objective)")
        self._checked = True

    def _t_inv(self) -> int | None:
        return self.t_inv if self.t_inv is not None else getattr(self.spec, "t_inv", None)

    def terms(self, lower: torch.Tensor, upper: torch.Tensor) -> dict[str, torch.Tensor]:
        """Every weighted term's unweighted value on the tube ``[T+1, n]`` (rows ``1..T``; inv from ``t_inv``)."""
        if not self._checked:
            self._check()
        lo, up = lower[1:], upper[1:]
        active = {k for k, w in self.weights.items() if w}
        out: dict[str, torch.Tensor] = {}
        goal: Goal | None = self.spec.goal
        obstacles: list[Obstacle] = self.spec.obstacles
        zero = lo.sum() * 0
        if "goal" in active:
            out["goal"] = goal_distance(lo, up, goal.center, goal.dims)
        if "goal_overlap" in active:
            out["goal_overlap"] = overlap(lo, up, goal)
        if "obstacle_overlap" in active:
            out["obstacle_overlap"] = sum((overlap(lo, up, o) for o in obstacles), zero)
        if "vol" in active:
            out["vol"] = volume(lo, up, self.vol_dims, self.reference_volume, self.vol_mode)
        if "inv" in active:
            t = self._t_inv()
            out["inv"] = invariance(lower[t:], upper[t:])
        if "vel" in active:
            out["vel"] = velocity(lo, up, self.vel_dims)
        if "obs_entry" in active:
            out["obs_entry"] = sum((obstacle_entry(lo, up, o.center, o.shape.radius, o.dims) for o in obstacles), zero)
        if "obs_prox" in active:
            out["obs_prox"] = sum((obstacle_proximity(lo, up, o.center, o.shape.radius, o.dims, self.prox_margin)
                                   for o in obstacles), zero)
        return out

    def __call__(self, lower: torch.Tensor, upper: torch.Tensor) -> tuple[torch.Tensor, dict[str, float]]:
        """``(loss, {term: value})`` with ``loss = sum_k weight_k * term_k``."""
        terms = self.terms(lower, upper)
        loss = sum((float(self.weights[k]) * v for k, v in terms.items()), lower.sum() * 0)
        return loss, {k: float(v.detach()) for k, v in terms.items()}

    @classmethod
    def from_config(cls, config: Mapping[str, Any], spec: ReachAvoid | Invariance,
                    reference_volume: float | None = None) -> Objective:
        """Build from ``{"weights": {...}, "vol_dims": ..., "vol_mode": ..., "vel_dims": ..., "prox_margin": ...}``."""
        known = {"weights", "vol_dims", "vol_mode", "vel_dims", "prox_margin", "t_inv"}
        unknown = sorted(set(config) - known)
        if unknown:
            raise ValueError(f"unknown loss option(s) {unknown}; known: {sorted(known)}")
        obj = cls(dict(config.get("weights", {})), spec, config.get("vol_dims"), config.get("vol_mode", "raw"),
                  reference_volume, tuple(config.get("vel_dims", ())), float(config.get("prox_margin", 1.0)),
                  config.get("t_inv"))
        obj._check()
        return obj
