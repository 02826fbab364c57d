"""Taylor models: ``x = p(z) + [-r, r]`` with ``z`` in ``[-1, 1]^m``, rigorous in float64.

A [`TaylorModel`][reachopt.taylor.model.TaylorModel] holds a batch of vector-valued models: coefficients ``[B, d,
M]`` over a [`Basis`][reachopt.taylor.basis.Basis] (the ``m`` variables are the normalised coordinates of each
batch row's ``X_0`` cell) and a remainder radius ``[B, d]``. Row ``b`` stands for the set ``{p_b(z) + e : z in [-1,
1]^m, |e| <= r_b}``; all ``d`` outputs share ``z``, which is the dependence on ``X_0`` that boxes lose.

A model may also carry a *symbolic remainder* ``G e`` (``gens`` ``[B, d, q]``, ``e`` in ``[-1, 1]^q`` independent of
``z``): remainders of earlier periods turned into symbols ([absorb][reachopt.taylor.model.TaylorModel.absorb]), as
POLAR's symbolic remainders and the generators of zonotopes. Linear maps carry them exactly, so a remainder that a
contracting closed loop would shrink is not inflated by ``|A| r`` every period (the wrapping effect); products keep
their part linear in ``e`` (the constant terms times ``G``) and bound the rest.

Arithmetic keeps the polynomial to order ``k`` and bounds everything else in the remainder:

* terms of a product above degree ``k``: grouped by degree, ``sum_{a + b > k} |p|_a |q|_b`` with ``|p|_a`` the sum of
  the absolute coefficients of degree ``a`` (each monomial is at most 1 in magnitude on ``[-1, 1]^m``);
* the remainders' cross terms: ``|p| r_q + |q| r_p + r_p r_q``;
* floating point: each result coefficient is a float64 sum of products, off the exact value by at most
  ``gamma(t) sum |terms|`` ([reachopt.primitives.rounding][]); these errors, summed over the monomials, join the
  remainder, and every remainder is rounded up. So the exact set of the operation's result (in real arithmetic,
  from the exact sets of its operands) is contained in the float model's set.

The range of a polynomial over the cell (its [`bounds`][reachopt.taylor.model.TaylorModel.bounds]) is interval
evaluation: the constant, plus ``[min(c, 0), max(c, 0)]`` for monomials with even exponents (``z^a`` in ``[0, 1]``)
and ``[-|c|, |c|]`` for the others, rounded outward.
"""

from __future__ import annotations

import torch

from ..primitives.rounding import gamma, round_down, round_up
from .basis import Basis

__all__ = ["TaylorModel", "sum_up"]

Tensor = torch.Tensor


def sum_up(x: Tensor, terms: int) -> Tensor:
    """An upper bound of the exact value of a float64 sum of ``terms`` non-negative numbers computed as ``x``."""
    return round_up(x * (1.0 + 2.0 * gamma(max(int(terms), 1) + 2)))


class TaylorModel:
    """A batch of Taylor models (see the module docstring).

    Args:
        coeffs: ``[B, d, M]`` float64 coefficients over ``basis``.
        radius: ``[B, d]`` remainder radii (``>= 0``).
        basis: the monomial basis.
        gens: ``[B, d, q]`` the symbolic remainder ``G e`` (``e`` in ``[-1, 1]^q``, independent of ``z``); default
            none (``q = 0``).
    """

    __slots__ = ("basis", "coeffs", "gens", "radius")

    def __init__(self, coeffs: Tensor, radius: Tensor, basis: Basis, gens: Tensor | None = None) -> None:
        if coeffs.dim() != 3 or coeffs.shape[-1] != basis.size or tuple(radius.shape) != tuple(coeffs.shape[:2]):
            raise ValueError(f"Taylor model coefficients [B, d, {basis.size}] and radius [B, d] expected, got "
                             f"{tuple(coeffs.shape)} and {tuple(radius.shape)}")
        self.coeffs, self.radius, self.basis = coeffs, radius, basis
        self.gens = coeffs.new_zeros(*coeffs.shape[:2], 0) if gens is None else gens

    # ----------------------------------------------------------------- construction
    @classmethod
    def from_box(cls, lower: Tensor, upper: Tensor, basis: Basis) -> TaylorModel:
        """``x_i = c_i + s_i z_v`` over boxes ``[B, n]``: one variable per dimension of positive width (in order;
        ``basis.variables`` must be their number); a zero-width dimension is the constant ``c_i``.

        The centre and half-width are float64 roundings; the exact box is contained because the remainder takes the
        rounding (``|lower - (c - s)|`` and ``|upper - (c + s)|``, with their own rounding, rounded up).
        """
        lo, up = lower.to(torch.float64), upper.to(torch.float64)
        b, n = lo.shape
        c, s = (lo + up) / 2, (up - lo) / 2
        wide = (up > lo).any(0)
        if int(wide.sum()) != basis.variables:
            raise ValueError(f"the boxes have {int(wide.sum())} dimensions of positive width; the basis has "
                             f"{basis.variables} variables")
        coeffs = torch.zeros(b, n, basis.size, dtype=torch.float64, device=lo.device)
        coeffs[:, :, 0] = c
        for v, i in enumerate(torch.nonzero(wide).flatten().tolist()):
            coeffs[:, i, basis.linear(v)] = s[:, i]
        miss = torch.maximum((lo - (c - s)).abs(), (up - (c + s)).abs())
        slack = gamma(4) * (c.abs() + s.abs() + lo.abs() + up.abs())
        return cls(coeffs, round_up(miss + slack), basis)

    @classmethod
    def constant(cls, value: Tensor, radius: Tensor, basis: Basis, symbols: int = 0) -> TaylorModel:
        """The models ``value + [-radius, radius]`` (``[B, d]`` each) over ``symbols`` symbolic-remainder columns."""
        coeffs = torch.zeros(*value.shape, basis.size, dtype=torch.float64, device=value.device)
        coeffs[..., 0] = value
        return cls(coeffs, radius.to(torch.float64), basis, coeffs.new_zeros(*value.shape, symbols))

    # ----------------------------------------------------------------- views
    @property
    def batch(self) -> int:
        """The number of models ``B`` (cells)."""
        return int(self.coeffs.shape[0])

    @property
    def dim(self) -> int:
        """The output dimension ``d``."""
        return int(self.coeffs.shape[1])

    @property
    def symbols(self) -> int:
        """The number ``q`` of symbolic-remainder columns."""
        return int(self.gens.shape[-1])

    def _sizes(self) -> int:
        return self.basis.size + self.symbols + 2

    def magnitude(self) -> Tensor:
        """``sum |c_a| + sum |G| + r`` per output ``[B, d]``: a bound of ``|x|`` over the set, rounded up."""
        return sum_up(self.coeffs.abs().sum(-1) + self.gens.abs().sum(-1) + self.radius, self._sizes())

    def bounds(self) -> tuple[Tensor, Tensor]:
        """Rigorous lower and upper bounds ``[B, d]`` of the set (polynomial range, symbols and remainder)."""
        c = self.coeffs
        ev = self.basis.even.to(c.device)[1:]
        rest = c[..., 1:]
        lo_terms = torch.where(ev, rest.clamp(max=0), -rest.abs()).sum(-1)
        up_terms = torch.where(ev, rest.clamp(min=0), rest.abs()).sum(-1)
        spread = self.gens.abs().sum(-1) + self.radius
        err = sum_up(gamma(self._sizes() + 4) * (c.abs().sum(-1) + spread), self._sizes())
        return round_down(c[..., 0] + lo_terms - spread - err), round_up(c[..., 0] + up_terms + spread + err)

    def evaluate(self, z: Tensor, e: Tensor | None = None) -> Tensor:
        """The model at normalised points ``z`` ``[B, S, m]`` (and symbols ``e`` ``[B, S, q]``, default 0), without
        the interval remainder: ``[B, S, d]`` (for drawing the set; not a bound)."""
        out = torch.einsum("bsm,bdm->bsd", self.basis.evaluate(z), self.coeffs)
        return out if e is None or self.symbols == 0 else out + torch.einsum("bsq,bdq->bsd", e, self.gens)

    def select(self, rows: Tensor) -> TaylorModel:
        """The models of batch rows ``rows``."""
        return TaylorModel(self.coeffs[rows], self.radius[rows], self.basis, self.gens[rows])

    def outputs(self, index: Tensor | slice) -> TaylorModel:
        """Some outputs (``index`` over ``d``)."""
        return TaylorModel(self.coeffs[:, index], self.radius[:, index], self.basis, self.gens[:, index])

    @staticmethod
    def cat(models: list[TaylorModel]) -> TaylorModel:
        """The models side by side along the outputs (same batch, basis and symbols)."""
        return TaylorModel(torch.cat([t.coeffs for t in models], 1), torch.cat([t.radius for t in models], 1),
                           models[0].basis, torch.cat([t.gens for t in models], 1))

    def __repr__(self) -> str:
        return f"TaylorModel(batch={self.batch}, dim={self.dim}, symbols={self.symbols}, {self.basis!r})"

    # ----------------------------------------------------------------- linear arithmetic
    def affine(self, weight: Tensor, bias: Tensor | None = None) -> TaylorModel:
        """``W x + b`` per row: ``weight`` ``[e, d]`` (or ``[B, e, d]``), ``bias`` ``[e]`` (or ``[B, e]``)."""
        w = weight.to(torch.float64)
        wa = w.abs()
        eq = "ed,bdm->bem" if w.dim() == 2 else "bed,bdm->bem"
        coeffs, gens = torch.einsum(eq, w, self.coeffs), torch.einsum(eq, w, self.gens)
        mag = (torch.einsum(eq, wa, self.coeffs.abs()).sum(-1) + torch.einsum(eq, wa, self.gens.abs()).sum(-1))
        rad = torch.einsum(eq, wa, self.radius.unsqueeze(-1)).squeeze(-1)
        terms = w.shape[-1] + 1
        if bias is not None:
            b = bias.to(torch.float64)
            coeffs = coeffs.clone()
            coeffs[..., 0] = coeffs[..., 0] + b
            mag = mag + b.abs()
        radius = sum_up(rad + gamma(terms + 1) * mag, terms * self._sizes() + terms)
        return TaylorModel(coeffs, radius, self.basis, gens)

    def shift(self, value: Tensor, radius: Tensor | None = None) -> TaylorModel:
        """``x + value`` (``[B, d]``), plus ``[-radius, radius]`` if given."""
        coeffs = self.coeffs.clone()
        coeffs[..., 0] = coeffs[..., 0] + value
        err = gamma(1) * coeffs[..., 0].abs()
        extra = err if radius is None else err + radius
        return TaylorModel(coeffs, sum_up(self.radius + extra, 3), self.basis, self.gens)

    def scale(self, factor: Tensor) -> TaylorModel:
        """``factor * x`` elementwise (``factor`` ``[B, d]`` or ``[d]``)."""
        f = factor.to(torch.float64).unsqueeze(-1)
        coeffs, gens = self.coeffs * f, self.gens * f
        err = gamma(1) * (coeffs.abs().sum(-1) + gens.abs().sum(-1))
        return TaylorModel(coeffs, sum_up(self.radius * f.squeeze(-1).abs() + err, self._sizes()), self.basis, gens)

    def __add__(self, other: TaylorModel) -> TaylorModel:
        coeffs, gens = self.coeffs + other.coeffs, self.gens + other.gens
        err = gamma(1) * (coeffs.abs().sum(-1) + gens.abs().sum(-1))
        return TaylorModel(coeffs, sum_up(self.radius + other.radius + err, self._sizes()), self.basis, gens)

    def __neg__(self) -> TaylorModel:
        return TaylorModel(-self.coeffs, self.radius, self.basis, -self.gens)

    def __sub__(self, other: TaylorModel) -> TaylorModel:
        return self + (-other)

    # ----------------------------------------------------------------- products and remainders
    def __mul__(self, other: TaylorModel) -> TaylorModel:
        """The elementwise product, truncated to the basis' order (see the module docstring)."""
        bs = self.basis
        p, q = self.coeffs, other.coeffs
        pairs = p[..., bs.left.to(p.device)] * q[..., bs.right.to(p.device)]  # [B, d, P]
        coeffs = torch.zeros_like(p).index_add_(-1, bs.product.to(p.device), pairs)
        groups = bs.degree_groups()
        gp = torch.stack([p[..., g].abs().sum(-1) for g in groups], -1)  # [B, d, k + 1]
        gq = torch.stack([q[..., g].abs().sum(-1) for g in groups], -1)
        k = bs.order
        zero = torch.zeros_like(self.radius)
        high = sum((gp[..., a] * gq[..., b] for a in range(k + 1) for b in range(k + 1) if a + b > k), zero)
        low = sum((gp[..., a] * gq[..., b] for a in range(k + 1) for b in range(k + 1) if a + b <= k), zero)
        # the symbols' part linear in e: constant terms times G; the rest of p G e, q G e and G e G e is bounded
        p0, q0 = p[..., 0:1], q[..., 0:1]
        gens = p0 * other.gens + q0 * self.gens
        sp, sq = self.gens.abs().sum(-1), other.gens.abs().sum(-1)
        vp, vq = gp[..., 1:].sum(-1), gq[..., 1:].sum(-1)  # the non-constant polynomial parts
        sym = vp * sq + vq * sp + sp * sq
        mp, mq = self.magnitude(), other.magnitude()
        cross = mp * other.radius + mq * self.radius
        err = (gamma(bs.terms_per_product + 2) * low
               + gamma(3) * (p0.squeeze(-1).abs() * sq + q0.squeeze(-1).abs() * sp))
        radius = sum_up(high + sym + cross + err, 2 * self._sizes() + (k + 1) ** 2 + 8)
        return TaylorModel(coeffs, radius, self.basis, gens)

    def square(self) -> TaylorModel:
        """``x * x`` elementwise."""
        return self * self

    def sweep(self, threshold: float) -> TaylorModel:
        """Coefficients of non-constant monomials with ``|c| <= threshold`` moved into the remainder."""
        c = self.coeffs
        small = c.abs() <= threshold
        small[..., 0] = False
        moved = torch.where(small, c.abs(), torch.zeros_like(c)).sum(-1)
        return TaylorModel(torch.where(small, torch.zeros_like(c), c), sum_up(self.radius + moved, self._sizes()),
                           self.basis, self.gens)

    def absorb(self, max_symbols: int) -> TaylorModel:
        """The interval remainder turned into new symbols (one column per output), keeping at most
        ``max_symbols`` columns: the columns of smallest norm are bounded into the remainder instead (Girard's
        reduction of zonotopes). The set is unchanged or larger."""
        cols = torch.cat([self.gens, torch.diag_embed(self.radius)], -1)  # [B, d, q + d]
        radius = torch.zeros_like(self.radius)
        if cols.shape[-1] > max_symbols:
            norms = cols.abs().sum(1).sum(0)  # one ranking for the batch: the columns stay aligned across rows
            keep = torch.topk(norms, max_symbols).indices.sort().values
            drop = torch.ones(cols.shape[-1], dtype=torch.bool, device=cols.device)
            drop[keep] = False
            radius = sum_up(cols[..., drop].abs().sum(-1), cols.shape[-1])
            cols = cols[..., keep]
        return TaylorModel(self.coeffs, radius, self.basis, cols)
