"""Sets used for reachability: axis-aligned boxes and Euclidean balls.

A [`Box`][reachopt.sets.Box] holds ``lower <= x <= upper`` as torch tensors of shape ``[n]`` or, for a batch of
boxes (the cells of a partition), ``[B, n]``. Boxes keep autograd history, so reachable-set bounds
stay differentiable in the policy parameters.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence

import torch

from .errors import InvalidSetError

__all__ = ["Ball", "Box"]

TensorLike = torch.Tensor | Sequence[float] | float


def _as_tensor(value: TensorLike, dtype: torch.dtype | None, device: torch.device | str | None) -> torch.Tensor:
    if isinstance(value, torch.Tensor):
        out = value
        if dtype is not None and out.dtype != dtype:
            out = out.to(dtype)
        if device is not None:
            out = out.to(device)
        return out if out.is_floating_point() else out.to(torch.get_default_dtype())
    return torch.as_tensor(value, dtype=dtype or torch.get_default_dtype(), device=device)


class Box:
    """An axis-aligned box ``{x : lower <= x <= upper}`` (or a batch of them).

    Args:
        lower: lower corner, shape ``[n]`` or ``[B, n]``.
        upper: upper corner, same shape as ``lower``.
        dtype, device: optional conversion of both corners.

    Raises:
        InvalidSetError: shapes differ, a value is NaN or infinite, or ``lower > upper`` in some
            dimension (the message names the dimension).
    """

    __slots__ = ("lower", "upper")

    def __init__(
        self,
        lower: TensorLike,
        upper: TensorLike,
        *,
        dtype: torch.dtype | None = None,
        device: torch.device | str | None = None,
        validate: bool = True,
    ) -> None:
        lo = _as_tensor(lower, dtype, device)
        up = _as_tensor(upper, dtype or lo.dtype, device or lo.device)
        if validate:
            _validate_corners(lo, up)
        self.lower: torch.Tensor = lo
        self.upper: torch.Tensor = up

    # ----------------------------------------------------------------- constructors
    @classmethod
    def from_center(cls, center: TensorLike, radius: TensorLike, **kwargs) -> Box:
        """Box ``center +- radius`` (radius broadcast over dimensions)."""
        c = _as_tensor(center, kwargs.get("dtype"), kwargs.get("device"))
        r = torch.as_tensor(radius, dtype=c.dtype, device=c.device).expand_as(c)
        if bool((r < 0).any()):
            raise InvalidSetError(f"negative radius {r.tolist()}")
        return cls(c - r, c + r, **kwargs)

    @classmethod
    def hull_of(cls, boxes: Sequence[Box]) -> Box:
        """Smallest box containing all ``boxes`` (each may be batched)."""
        lows = torch.cat([b.lower.reshape(-1, b.dim) for b in boxes])
        ups = torch.cat([b.upper.reshape(-1, b.dim) for b in boxes])
        return cls(lows.amin(0), ups.amax(0), validate=False)

    # ----------------------------------------------------------------- basic properties
    @property
    def dim(self) -> int:
        """State dimension ``n``."""
        return self.lower.shape[-1]

    @property
    def batch_shape(self) -> torch.Size:
        """Leading batch shape (``()`` for a single box)."""
        return self.lower.shape[:-1]

    @property
    def dtype(self) -> torch.dtype:
        """Floating dtype of the corners."""
        return self.lower.dtype

    @property
    def device(self) -> torch.device:
        """Device of the corners."""
        return self.lower.device

    @property
    def center(self) -> torch.Tensor:
        """Midpoint ``(lower + upper) / 2``."""
        return (self.lower + self.upper) / 2

    @property
    def width(self) -> torch.Tensor:
        """Edge lengths ``upper - lower``."""
        return self.upper - self.lower

    @property
    def radius(self) -> torch.Tensor:
        """Half widths."""
        return self.width / 2

    def volume(self, dims: Sequence[int] | None = None) -> torch.Tensor:
        """Product of widths, over ``dims`` if given (e.g. positional dimensions)."""
        w = self.width if dims is None else self.width[..., list(dims)]
        return w.prod(-1)

    def __len__(self) -> int:  # boxes behave like a pair only through attributes
        raise TypeError("Box has no length; use .dim or .batch_shape")

    def __getitem__(self, index) -> Box:
        """Select boxes from a batch (``box[i]``) ."""
        if self.lower.dim() == 1:
            raise IndexError("a single box cannot be indexed; use box.lower / box.upper")
        return Box(self.lower[index], self.upper[index], validate=False)

    def __repr__(self) -> str:
        lo = [round(v, 4) for v in self.lower.detach().reshape(-1).tolist()[:8]]
        up = [round(v, 4) for v in self.upper.detach().reshape(-1).tolist()[:8]]
        shape = tuple(self.lower.shape)
        return f"Box(lower={lo}, upper={up}, shape={shape}, dtype={self.dtype})"

    # ----------------------------------------------------------------- conversions
    def to(self, dtype: torch.dtype | None = None, device: torch.device | str | None = None) -> Box:
        """The same box with converted dtype/device (keeps autograd history)."""
        return Box(self.lower.to(dtype=dtype, device=device), self.upper.to(dtype=dtype, device=device),
                   validate=False)

    def detach(self) -> Box:
        """The same box without autograd history."""
        return Box(self.lower.detach(), self.upper.detach(), validate=False)

    def tolist(self) -> list[list[float]]:
        """``[lower, upper]`` as nested Python lists."""
        return [self.lower.detach().tolist(), self.upper.detach().tolist()]

    # ----------------------------------------------------------------- set relations
    def contains(self, other: Box | torch.Tensor, tol: float = 0.0) -> torch.Tensor | bool:
        """Containment test.

        For a tensor of points ``[..., n]`` returns a boolean tensor (one entry per point). For a
        box returns ``True`` if ``other`` lies inside this box, allowing ``tol`` of slack.
        """
        if isinstance(other, Box):
            return bool(((other.lower >= self.lower - tol) & (other.upper <= self.upper + tol)).all())
        pts = torch.as_tensor(other, dtype=self.dtype, device=self.device)
        return ((pts >= self.lower - tol) & (pts <= self.upper + tol)).all(-1)

    def intersects(self, other: Box) -> bool:
        """Whether the two (closed) boxes share a point."""
        return bool(((self.lower <= other.upper) & (other.lower <= self.upper)).all())

    def intersection(self, other: Box) -> Box | None:
        """The intersection box, or ``None`` if the boxes are disjoint."""
        lo = torch.maximum(self.lower, other.lower)
        up = torch.minimum(self.upper, other.upper)
        if bool((lo > up).any()):
            return None
        return Box(lo, up, validate=False)

    def hull(self, other: Box | None = None) -> Box:
        """Box hull of ``self`` and ``other``; with no argument, the hull of a batch of boxes."""
        if other is None:
            if self.lower.dim() == 1:
                return self
            return Box.hull_of([self])
        return Box(torch.minimum(self.lower, other.lower), torch.maximum(self.upper, other.upper),
                   validate=False)

    # ----------------------------------------------------------------- sampling and partitions
    def split(self, cells: int | Sequence[int]) -> Box:
        """Partition into a grid of ``cells`` per dimension; returns a batched box ``[prod(cells), n]``.

        ``cells`` is one int (same count in every dimension) or one int per dimension.
        """
        if self.lower.dim() != 1:
            raise InvalidSetError("split() needs a single box, not a batch")
        counts = [cells] * self.dim if isinstance(cells, int) else list(cells)
        if len(counts) != self.dim or any(int(c) < 1 for c in counts):
            raise InvalidSetError(f"split needs {self.dim} positive cell counts, got {counts}")
        edges = []  # absolute edges; the outer ones are the box's own corners so the cells cover it exactly
        for d, c in enumerate(counts):
            frac = torch.linspace(0, 1, int(c) + 1, dtype=self.dtype, device=self.device)
            e = self.lower[d] + frac * self.width[d]
            edges.append(torch.cat([self.lower[d : d + 1], e[1:-1], self.upper[d : d + 1]]))
        lows, ups = [], []
        for idx in itertools.product(*[range(int(c)) for c in counts]):
            lows.append(torch.stack([edges[d][i] for d, i in enumerate(idx)]))
            ups.append(torch.stack([edges[d][i + 1] for d, i in enumerate(idx)]))
        return Box(torch.stack(lows), torch.stack(ups), validate=False)

    def sample(self, n: int, generator: torch.Generator | None = None) -> torch.Tensor:
        """``n`` points drawn uniformly from the box (from the hull of a batch), shape ``[n, dim]``."""
        box = self.hull() if self.lower.dim() > 1 else self
        u = torch.rand(n, self.dim, generator=generator, dtype=self.dtype,
                       device=generator.device if generator is not None else self.device)
        lo, up = box.lower.detach(), box.upper.detach()
        return torch.minimum(lo + u.to(self.device) * (up - lo), up)  # never past the upper face by rounding

    def corners(self) -> torch.Tensor:
        """All ``2**n`` vertices of a single box, shape ``[2**n, n]``."""
        if self.lower.dim() != 1:
            raise InvalidSetError("corners() needs a single box, not a batch")
        bits = torch.tensor(list(itertools.product([False, True], repeat=self.dim)), device=self.device)
        return torch.where(bits, self.upper.detach(), self.lower.detach())  # exactly the faces, no rounding


def _validate_corners(lo: torch.Tensor, up: torch.Tensor) -> None:
    if lo.shape != up.shape:
        raise InvalidSetError(f"lower has shape {tuple(lo.shape)} but upper has shape {tuple(up.shape)}")
    if lo.dim() == 0 or lo.shape[-1] == 0:
        raise InvalidSetError(f"a box needs at least one dimension, got shape {tuple(lo.shape)}")
    for name, t in (("lower", lo), ("upper", up)):
        bad = ~torch.isfinite(t.detach())
        if bool(bad.any()):
            dims = sorted({int(i) for i in bad.nonzero()[:, -1].tolist()})
            raise InvalidSetError(f"{name} has NaN or infinite values in dimension(s) {dims}")
    inverted = (lo.detach() > up.detach())
    if bool(inverted.any()):
        dims = sorted({int(i) for i in inverted.nonzero()[:, -1].tolist()})
        d = dims[0]
        lo_v = lo.detach().reshape(-1, lo.shape[-1])[:, d].max().item()
        up_v = up.detach().reshape(-1, up.shape[-1])[:, d].min().item()
        raise InvalidSetError(
            f"lower > upper in dimension(s) {dims} (e.g. dimension {d}: lower {lo_v} > upper {up_v})"
        )


class Ball:
    """A Euclidean ball ``||x[dims] - center|| <= radius`` over chosen coordinates.

    Used for obstacles (the quadrotor's spheres). ``dims`` defaults to the first ``len(center)``
    state coordinates.
    """

    def __init__(self, center: TensorLike, radius: float, dims: Sequence[int] | None = None) -> None:
        c = _as_tensor(center, None, None).reshape(-1)
        if not bool(torch.isfinite(c).all()):
            raise InvalidSetError(f"ball center has NaN or infinite values: {c.tolist()}")
        if not (float(radius) >= 0.0) or not torch.isfinite(torch.tensor(float(radius))):
            raise InvalidSetError(f"ball radius must be a finite number >= 0, got {radius}")
        self.center = c
        self.radius = float(radius)
        self.dims = list(range(c.numel())) if dims is None else list(dims)
        if len(self.dims) != c.numel():
            raise InvalidSetError(f"ball has {c.numel()} center coordinates but dims={self.dims}")

    def __repr__(self) -> str:
        return f"Ball(center={self.center.tolist()}, radius={self.radius}, dims={self.dims})"

    def contains(self, points: torch.Tensor, tol: float = 0.0) -> torch.Tensor:
        """Boolean tensor: which points ``[..., n]`` lie in the ball."""
        c = self.center.to(points)
        return (points[..., self.dims] - c).norm(dim=-1) <= self.radius + tol

    def distance_to_box(self, box: Box) -> torch.Tensor:
        """Euclidean distance from the center to the nearest point of ``box`` (in ``dims``)."""
        c = self.center.to(box.lower)
        nearest = torch.minimum(torch.maximum(c, box.lower[..., self.dims]), box.upper[..., self.dims])
        return (nearest - c).norm(dim=-1)

    def intersects(self, box: Box) -> bool:
        """Whether the box meets the (closed) ball."""
        return bool((self.distance_to_box(box) <= self.radius).any())

    def bounding_box(self) -> Box:
        """The box ``center +- radius`` over ``dims``."""
        return Box.from_center(self.center, self.radius)
