"""The loss terms' formulas on stacked box corners, re-exported by [losses][reachopt.training.losses].

Every function takes stacked corners ``lower, upper`` of shape ``[K, n]`` (one row per step) and returns a scalar
summed over the rows; the [`Objective`][reachopt.training.losses.Objective] chooses the rows (``R_1..R_T``, or from
``t_inv`` for the invariance term). All are differentiable in the corners.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

from ..specs import Region

__all__ = ["goal_distance", "invariance", "invariance_violation", "obstacle_entry", "obstacle_proximity", "overlap",
           "rest", "velocity", "volume"]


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
