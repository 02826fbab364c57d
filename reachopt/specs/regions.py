"""Goal and obstacle regions (boxes or balls over chosen state coordinates) and their geometry on boxes.

Geometry works on stacked box corners ``lower, upper`` of shape ``[..., n]`` so the same code scores a list of
reachable boxes and sampled trajectories (a point is a box with ``lower == upper``). Margins are signed
distances: positive means the property holds with that much room. In float64 a margin's sign holds in exact
arithmetic: a box region is compared with its own float faces (the sign of a float difference is exact), a ball's
distance is lowered by a bound of its rounding ([reachopt.primitives.rounding][]).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch

from ..errors import InvalidSetError
from ..primitives.rounding import UNDERFLOW, gamma, is_rigorous
from ..sets import Ball, Box

__all__ = ["Goal", "Obstacle", "Region", "stack_boxes"]


def stack_boxes(boxes: Sequence[Box] | tuple[torch.Tensor, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
    """``(lower, upper)`` tensors ``[T + 1, n]`` from a list of boxes (or a pair of tensors, unchanged)."""
    if isinstance(boxes, tuple) and len(boxes) == 2 and isinstance(boxes[0], torch.Tensor):
        return boxes
    boxes = list(boxes)
    if not boxes:
        raise InvalidSetError("need at least one box")
    return torch.stack([b.lower for b in boxes]), torch.stack([b.upper for b in boxes])


class Region:
    """A box or ball region over the state coordinates ``dims``.

    Args:
        shape: a [`Box`][reachopt.sets.Box] with one entry per dim, or a [`Ball`][reachopt.sets.Ball].
        dims: the state coordinates the region constrains (default: the ball's dims, or ``0..k-1``).
    """

    kind = "region"

    def __init__(self, shape: Box | Ball, dims: Sequence[int] | None = None) -> None:
        if isinstance(shape, Ball):
            dims = shape.dims if dims is None else list(dims)
            self.shape: Box | Ball = Ball(shape.center.double(), shape.radius, dims)
        elif isinstance(shape, Box):
            if shape.lower.dim() != 1:
                raise InvalidSetError("a region box must be a single box, not a batch")
            dims = list(range(shape.dim)) if dims is None else list(dims)
            self.shape = shape.detach().to(torch.float64)
        else:
            raise TypeError(f"region shape must be a Box or Ball, got {type(shape).__name__}")
        self.dims = [int(d) for d in dims]
        if len(self.dims) != self._size() or len(set(self.dims)) != len(self.dims) or min(self.dims) < 0:
            raise InvalidSetError(f"region over {self._size()} coordinates needs as many distinct dims, "
                                  f"got dims={self.dims}")

    # ------------------------------------------------------------------ constructors
    @classmethod
    def box(cls, center: Sequence[float], half_width: Sequence[float] | float, dims: Sequence[int] | None = None):
        """Region ``center +- half_width`` (a box)."""
        return cls(Box.from_center(list(center), half_width, dtype=torch.float64), dims)

    @classmethod
    def ball(cls, center: Sequence[float], radius: float, dims: Sequence[int] | None = None):
        """Region ``||x[dims] - center|| <= radius``."""
        return cls(Ball(torch.tensor(list(center), dtype=torch.float64), radius, dims), dims)

    def _size(self) -> int:
        return self.shape.center.numel() if isinstance(self.shape, Ball) else self.shape.dim

    @property
    def is_ball(self) -> bool:
        """Whether the region is a ball."""
        return isinstance(self.shape, Ball)

    @property
    def center(self) -> torch.Tensor:
        """Centre over ``dims`` (float64)."""
        return self.shape.center

    @property
    def half_widths(self) -> torch.Tensor:
        """Half widths ``r_i`` of the region's bounding box (``radius`` in every dim for a ball)."""
        if isinstance(self.shape, Ball):
            return torch.full_like(self.shape.center, self.shape.radius)
        return self.shape.radius

    def bounding_box(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Corners ``(c - r, c + r)`` of the bounding box over ``dims``."""
        return self.center - self.half_widths, self.center + self.half_widths

    # ------------------------------------------------------------------ geometry
    def _sel(self, lower: torch.Tensor, upper: torch.Tensor):
        n = lower.shape[-1]
        if max(self.dims) >= n:
            raise InvalidSetError(f"region dims {self.dims} exceed the state dimension {n}")
        lo, up = lower[..., self.dims], upper[..., self.dims]
        return lo, up, self.center.to(lo), self.half_widths.to(lo)

    def inside_margin(self, lower: torch.Tensor, upper: torch.Tensor) -> torch.Tensor:
        """How far the box ``[lower, upper]`` lies inside the region (``>= 0``: inside), shape ``[...]``."""
        lo, up, c, r = self._sel(lower, upper)
        if self.is_ball:
            far = torch.maximum((lo - c).abs(), (up - c).abs())
            dist = far.norm(dim=-1)
            return self.shape.radius - dist - _norm_error(dist, self.shape.radius, far.shape[-1], lo)
        if is_rigorous(lo):  # against the region's own float faces: the sign of each difference is exact
            return torch.minimum(lo - self.shape.lower.to(lo), self.shape.upper.to(lo) - up).min(-1).values
        return torch.minimum(lo - (c - r), (c + r) - up).min(-1).values

    def clear_margin(self, lower: torch.Tensor, upper: torch.Tensor) -> torch.Tensor:
        """Separation of the box from the region (``> 0``: disjoint), shape ``[...]``."""
        lo, up, c, r = self._sel(lower, upper)
        if self.is_ball:
            nearest = torch.minimum(torch.maximum(c, lo), up)
            dist = (nearest - c).norm(dim=-1)
            return dist - self.shape.radius - _norm_error(dist, self.shape.radius, nearest.shape[-1], lo)
        if is_rigorous(lo):  # against the region's own float faces: the sign of each difference is exact
            return torch.maximum(self.shape.lower.to(lo) - up, lo - self.shape.upper.to(lo)).max(-1).values
        return torch.maximum((c - r) - up, lo - (c + r)).max(-1).values

    def contains_points(self, points: torch.Tensor, tol: float = 0.0) -> torch.Tensor:
        """Which points ``[..., n]`` lie in the (closed) region, enlarged by ``tol``."""
        return self.inside_margin(points, points) >= -tol

    # ------------------------------------------------------------------ serialisation
    def to_dict(self) -> dict[str, Any]:
        """JSON-ready description."""
        if self.is_ball:
            return {"shape": "ball", "center": self.center.tolist(), "radius": self.shape.radius, "dims": self.dims}
        return {"shape": "box", "lower": self.shape.lower.tolist(), "upper": self.shape.upper.tolist(),
                "dims": self.dims}

    @classmethod
    def from_dict(cls, d: dict[str, Any]):
        """Inverse of [`to_dict`][reachopt.specs.regions.Region.to_dict]."""
        if d.get("shape") == "ball":
            return cls.ball(d["center"], d["radius"], d["dims"])
        if d.get("shape") == "box":
            return cls(Box(d["lower"], d["upper"], dtype=torch.float64), d["dims"])
        raise InvalidSetError(f"unknown region shape {d.get('shape')!r} (expected 'box' or 'ball')")

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.shape!r}, dims={self.dims})"


class Goal(Region):
    """A region the reachable set must enter."""

    kind = "goal"


class Obstacle(Region):
    """A region every reachable set must avoid."""

    kind = "obstacle"


def _norm_error(dist: torch.Tensor, radius: float, n: int, like: torch.Tensor) -> torch.Tensor | float:
    """In float64, a bound on the rounding of ``radius - |v|`` (or ``|v| - radius``) with ``v`` a difference of
    floats: ``2 gamma(n + 4) (|v| + radius)``; 0 otherwise (the margins' sign then follows round-to-nearest)."""
    if not is_rigorous(like):
        return 0.0
    return 2 * gamma(n + 4) * (dist + abs(radius)) + UNDERFLOW
