"""Loss terms on reachable boxes (the paper's terms) and their weighted sum.

Every term takes stacked corners ``lower, upper`` of shape ``[K, n]`` (one row per step) and
returns a scalar summed over the rows; the [`Objective`][reachopt.training.losses.Objective] chooses the rows
(``R_1..R_T``, or
from ``t_inv`` for the invariance term). All terms are differentiable in the corners.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import torch

from ..specs import Goal, Invariance, Obstacle, ReachAvoid, Region

__all__ = [
    "TERMS",
    "Objective",
    "goal_distance",
    "invariance",
    "invariance_violation",
    "obstacle_entry",
    "obstacle_proximity",
    "overlap",
    "rest",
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


def rest(z_lower: torch.Tensor, z_upper: torch.Tensor, widths: torch.Tensor, margin: float = 0.1) -> torch.Tensor:
    """``sum_t sum_i max(max(ub_i, -lb_i) - (1 - m) w_i, 0) / w_i``: how far the dead-zone input leaves the zone.

    ``z_lower, z_upper`` ``[K, m]`` bound the policy's dead-zone input on the late boxes
    ([`reachopt.rest.deadzone_input_bounds`][reachopt.certify.rest.deadzone_input_bounds]); ``w`` are the dead-zone
    widths and ``m`` a margin as a
    fraction of them. Zero when every such box is provably at rest with that margin. Each output's excess is
    measured in units of its width, so outputs of different scales count alike.
    """
    w = widths.to(z_upper)
    if bool((w <= 0).any()):
        raise ValueError(f"the rest term needs positive dead-zone widths, got {w.tolist()}")
    excess = torch.maximum(_rows(z_upper), -_rows(z_lower)) - (1 - margin) * w
    return (torch.clamp(excess, min=0) / w).sum()


def invariance_violation(cell_lower: torch.Tensor, cell_upper: torch.Tensor, image_lower: torch.Tensor,
                         image_upper: torch.Tensor, s_lower: torch.Tensor, s_upper: torch.Tensor,
                         rest_costs: torch.Tensor | None = None) -> torch.Tensor:
    """How far the cells of a candidate box ``S`` are from passing the invariance check, summed.

    Per cell ``[P, n]`` and coordinate: the image's overshoot of ``S`` (in units of ``S``'s width), or,
    if smaller, ``rest_costs [P, n]`` (the cost of proving that coordinate frozen by a resting
    control; see [`Objective`][reachopt.training.losses.Objective]). Zero when every cell passes with those margins.
    """
    width = (s_upper - s_lower).clamp(min=1e-12)
    over = (torch.clamp(s_lower - image_lower, min=0) + torch.clamp(image_upper - s_upper, min=0)) / width
    if rest_costs is not None:
        over = torch.minimum(over, rest_costs)
    return over.sum()


TERMS = ("goal", "goal_overlap", "obstacle_overlap", "vol", "inv", "vel", "obs_entry", "obs_prox", "rest", "cert")
"""Term names a weights config may use. ``loss = sum_k weight_k * term_k``: a reward has a negative weight."""


@dataclass
class Objective:
    """The weighted sum of loss terms for one spec.

    Attributes:
        weights: term name -> weight (``TERMS``); a goal-overlap reward has a negative weight.
        spec: the spec whose goal and obstacles the terms use.
        vol_dims: coordinates of the volume term (``None``: full state).
        vol_mode: ``"raw"``, ``"normalized"`` or ``"bias"`` (see [`volume`][reachopt.training.losses.volume]).
        reference_volume: vol(X_0) over ``vol_dims`` (for the normalised modes).
        vel_dims: coordinates of the velocity term.
        prox_margin: margin ``m`` of the proximity term.
        t_inv: first step of the invariance and rest terms (default: the spec's ``t_inv``).
        rest_margin: margin of the rest term, as a fraction of each dead-zone width.
        cert_partition: cells per dimension of the candidate box of the cert term (default: 4 along each
            positional dimension, 1 elsewhere).
        cert_pad: the cert term's candidate box is ``R_T`` enlarged by this factor (``f * width / 2`` per
            side, plus ``reachopt.certify.CERT_ABS_PAD``), as in
            [`reachopt.certify.find_invariant_set`][reachopt.certify.invariant.find_invariant_set].
    """

    weights: Mapping[str, float]
    spec: ReachAvoid | Invariance
    vol_dims: Sequence[int] | None = None
    vol_mode: str = "raw"
    reference_volume: float | None = None
    vel_dims: Sequence[int] = ()
    prox_margin: float = 1.0
    t_inv: int | None = None
    rest_margin: float = 0.1
    cert_partition: Sequence[int] | None = None
    cert_pad: float = 0.1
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
        for term in ("inv", "rest"):
            if self.weights.get(term) and self._t_inv() is None:
                raise ValueError(f"the {term} term needs t_inv (from an Invariance spec or the objective)")
        self._checked = True

    def _t_inv(self) -> int | None:
        return self.t_inv if self.t_inv is not None else getattr(self.spec, "t_inv", None)

    def terms(self, lower: torch.Tensor, upper: torch.Tensor, loop: Any = None) -> dict[str, torch.Tensor]:
        """Every weighted term's unweighted value on the tube ``[T+1, n]`` (rows ``1..T``; inv from ``t_inv``).

        The rest term also needs the closed ``loop`` (it bounds the policy's dead-zone input on ``R_t``,
        ``t >= t_inv``).
        """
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
        if "rest" in active:
            out["rest"] = self._rest(lower, upper, loop)
        if "cert" in active:
            out["cert"] = self._cert(lower[-1], upper[-1], loop)
        return out

    def _cert(self, lower: torch.Tensor, upper: torch.Tensor, loop: Any) -> torch.Tensor:
        """The invariance check of
        [`reachopt.certify.check_invariant_boxes`][reachopt.certify.invariant.check_invariant_boxes], relaxed into a
        loss."""
        from ..certify.rest import deadzone_input_bounds, tighten_by_step_signs
        from ..certify.rules import CERT_ABS_PAD
        from ..reach.registry import get_verifier
        from ..sets import Box

        if loop is None:
            raise ValueError("the cert term needs the closed loop: call objective(lower, upper, loop=loop)")
        n = lower.shape[-1]
        pad = self.cert_pad * (upper - lower) / 2 + CERT_ABS_PAD  # a candidate of find_invariant_set
        s_lo, s_up = lower - pad, upper + pad
        parts = self.cert_partition
        if parts is None:
            dims = set(loop.system.positional_dims)
            parts = [4 if i in dims else 1 for i in range(n)]
        cells = Box(s_lo, s_up, validate=False).split(tuple(parts))
        image = get_verifier("crown").stepper(loop, lower.dtype, lower.device)(cells).box
        i_lo, i_up = image.lower, image.upper
        res = deadzone_input_bounds(loop, cells.lower, cells.upper)
        costs = None
        if not isinstance(res, str):
            (z_lo, z_up), widths = res
            i_lo, i_up = tighten_by_step_signs(loop, cells.lower, cells.upper, i_lo, i_up, z_lo, z_up, widths)
            m = (widths - torch.maximum(z_up, -z_lo)) / widths.clamp(min=1e-12)  # [P, m], >= 0: at rest
            need = torch.clamp(self.rest_margin - m, min=0)
            every = need.amax(-1)  # every control at rest: all coordinates frozen
            channels = loop.system.rest_channels()
            cols = []
            for i in range(n):
                col = every
                for j, coords in channels.items():
                    if i in coords:
                        col = torch.minimum(col, need[:, j])
                cols.append(col)
            costs = torch.stack(cols, -1)
        return invariance_violation(cells.lower, cells.upper, i_lo, i_up, s_lo, s_up, costs)

    def _rest(self, lower: torch.Tensor, upper: torch.Tensor, loop: Any) -> torch.Tensor:
        from ..certify.rest import deadzone_input_bounds

        if loop is None:
            raise ValueError("the rest term needs the closed loop: call objective(lower, upper, loop=loop)")
        t = self._t_inv()
        res = deadzone_input_bounds(loop, lower[t:], upper[t:])
        if isinstance(res, str):
            raise ValueError(f"the rest term needs a policy that can rest: {res}")
        (z_lo, z_up), widths = res
        return rest(z_lo, z_up, widths, self.rest_margin)

    def __call__(self, lower: torch.Tensor, upper: torch.Tensor,
                 loop: Any = None) -> tuple[torch.Tensor, dict[str, float]]:
        """``(loss, {term: value})`` with ``loss = sum_k weight_k * term_k`` (``loop``: for the rest term)."""
        terms = self.terms(lower, upper, loop)
        loss = sum((float(self.weights[k]) * v for k, v in terms.items()), lower.sum() * 0)
        return loss, {k: float(v.detach()) for k, v in terms.items()}

    @classmethod
    def from_config(cls, config: Mapping[str, Any], spec: ReachAvoid | Invariance,
                    reference_volume: float | None = None) -> Objective:
        """Build from a dict of the fields above (``weights`` and any options; unknown keys are an error)."""
        known = {"weights", "vol_dims", "vol_mode", "vel_dims", "prox_margin", "t_inv", "rest_margin",
                 "cert_partition", "cert_pad"}
        unknown = sorted(set(config) - known)
        if unknown:
            raise ValueError(f"unknown loss option(s) {unknown}; known: {sorted(known)}")
        obj = cls(dict(config.get("weights", {})), spec, config.get("vol_dims"), config.get("vol_mode", "raw"),
                  reference_volume, tuple(config.get("vel_dims", ())), float(config.get("prox_margin", 1.0)),
                  config.get("t_inv"), float(config.get("rest_margin", 0.1)), config.get("cert_partition"),
                  float(config.get("cert_pad", 0.1)))
        obj._check()
        return obj
