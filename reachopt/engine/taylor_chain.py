"""[TaylorChain][reachopt.engine.taylor_chain.TaylorChain]: the tube loop's chain of Taylor-model sets.

Each cell of ``X_0`` (a batch row) starts as the model ``x = c + s z`` over its normalised coordinates ``z`` in
``[-1, 1]^m`` (``m`` the dimensions of positive width); each period maps the models through the closed loop
([TaylorLoopStep][reachopt.taylor.loop_step.TaylorLoopStep]) and then turns the interval remainder into symbols
(at most ``symbols`` columns, [absorb][reachopt.taylor.model.TaylorModel.absorb]). The loop, monitors and tubes see
the models' bounding boxes (rigorous, float64); ``models`` keeps the models themselves, period by period, for the
tube ([TaylorSet][reachopt.engine.taylor_chain.TaylorSet]).
"""

from __future__ import annotations

import torch

from ..errors import ConfigError
from ..sets import Box
from ..taylor.basis import basis
from ..taylor.loop_step import TaylorLoopStep
from ..taylor.model import TaylorModel
from .loop import ChainStep

__all__ = ["TaylorChain", "TaylorSet"]

Tensor = torch.Tensor


class TaylorSet(Box):
    """The Taylor-model set of one sample time: ``x = polynomial(z) + symbols @ e + [-remainder, remainder]``.

    ``z`` in ``[-1, 1]^m`` are the coordinates of each ``X_0`` cell scaled to ``[-1, 1]`` (``x0 = center + radius *
    z`` over the dimensions of positive width, ``dims``), ``e`` in ``[-1, 1]^q`` the symbols of earlier remainders;
    a batched set (one model per cell) has a leading batch dimension in every tensor. As a
    [Box][reachopt.sets.Box] it is its rigorous bounding box (the hull over the cells), so a tube of these sets
    works wherever a tube of boxes does.
    """

    __slots__ = ("dims", "model", "single")

    def __init__(self, model: TaylorModel, dims: Tensor, single: bool) -> None:
        self.model, self.dims, self.single = model, dims, bool(single)
        lo, hi = model.bounds()
        super().__init__(lo.amin(0), hi.amax(0), validate=False)

    @property
    def polynomial(self) -> tuple[Tensor, Tensor]:
        """``(coefficients [B, n, M], exponents [M, m])``: the polynomial over the basis' monomials."""
        return self.model.coeffs, self.model.basis.exponents

    @property
    def remainder(self) -> Tensor:
        """The interval remainder's radius ``[B, n]``."""
        return self.model.radius

    @property
    def symbols(self) -> Tensor:
        """The symbolic remainder's columns ``[B, n, q]``."""
        return self.model.gens

    def bounding_box(self) -> Box:
        """A rigorous box of the set: ``[n]`` for a tube of one ``X_0`` box, else ``[B, n]`` (one per cell)."""
        lo, hi = self.model.bounds()
        return Box(lo[0], hi[0], validate=False) if self.single else Box(lo, hi, validate=False)

    def sample_boundary(self, count: int, generator: torch.Generator | None = None) -> Tensor:
        """``count`` points of the set's polynomial part from the faces of the cell and the symbols' cube (``[count,
        n]``, or ``[B, count, n]`` per cell): for drawing the set's shape. The interval remainder is not drawn, and
        these are not bounds."""
        m, q, b = self.model.basis.variables, self.model.symbols, self.model.batch
        total = m + q
        pts = torch.rand(b, count, total, generator=generator, dtype=torch.float64) * 2 - 1
        if total:
            face = torch.randint(0, total, (b, count), generator=generator)
            side = torch.randint(0, 2, (b, count), generator=generator).to(torch.float64) * 2 - 1
            pts.scatter_(-1, face.unsqueeze(-1), side.unsqueeze(-1))
        out = self.model.evaluate(pts[..., :m], pts[..., m:]).detach()
        return out[0] if self.single else out

    def __repr__(self) -> str:
        return f"TaylorSet({self.model!r}, box={Box(self.lower.detach(), self.upper.detach(), validate=False)!r})"


class TaylorChain:
    """Taylor-model sets of ``loop`` of polynomial order ``order`` (see the module docstring).

    Raises:
        ConfigError: a bad order or symbol count.
    """

    def __init__(self, loop, order: int = 2, symbols: int | None = None) -> None:
        if isinstance(order, bool) or not isinstance(order, int) or order < 1:
            raise ConfigError(f"order must be an integer >= 1, got {order!r}")
        self.loop, self.order = loop, order
        self.symbols = 2 * loop.state_dim if symbols is None else int(symbols)
        if self.symbols < 0:
            raise ConfigError(f"symbols must be >= 0, got {symbols!r}")
        self.step_map = TaylorLoopStep(loop)
        self.enclosures = self.step_map.sampled
        self.model: TaylorModel | None = None
        self.models: list[TaylorModel] = []
        self.cells: Box | None = None
        self.dims: Tensor | None = None
        self.single = False

    def start(self, lower: Tensor, upper: Tensor) -> None:
        """Begin from the boxes ``[B, n]`` (or one box ``[n]``)."""
        self.single = lower.dim() == 1
        lo, up = (lower[None], upper[None]) if self.single else (lower, upper)
        lo, up = lo.detach().to(torch.float64), up.detach().to(torch.float64)
        self.dims = torch.nonzero((up > lo).any(0)).flatten()
        self.cells = Box(lo, up, validate=False)
        self.model = TaylorModel.from_box(lo, up, basis(int(self.dims.numel()), self.order))
        self.models = [self.model]

    def next(self) -> ChainStep:
        """The next period."""
        nxt, enclosures = self.step_map.step(self.model)
        self.model = nxt.absorb(self.symbols)
        self.models.append(self.model)
        lo, up = nxt.bounds()
        sub = (None, None) if enclosures is None else enclosures
        if self.single:
            lo, up = lo[0], up[0]
            sub = tuple(None if s is None else s[0] for s in sub)
        return ChainStep(lo, up, sub[0], sub[1])

    def select(self, rows: Tensor) -> TaylorChain:
        """A chain over the batch rows ``rows`` only (their models are kept, not recomputed)."""
        out = TaylorChain.__new__(TaylorChain)
        out.__dict__.update(self.__dict__)
        out.model = self.model.select(rows)
        out.models = [m.select(rows) for m in self.models]
        out.cells = self.cells[rows]
        return out

    def sets(self) -> list[TaylorSet]:
        """The Taylor-model set of every sample time so far."""
        return [TaylorSet(m, self.dims, self.single) for m in self.models]
