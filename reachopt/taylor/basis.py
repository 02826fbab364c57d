"""The monomial basis of Taylor models: monomials ``z^a`` of total degree ``<= k`` in ``m`` variables.

A Taylor model's polynomial is a coefficient vector over this basis (graded order: degree 0, then 1, ...), so every
operation is a tensor operation over the last axis. [`Basis`][reachopt.taylor.basis.Basis] holds, once per
``(m, k)``, what the operations need: the exponents, each monomial's degree and parity (a monomial whose exponents
are all even ranges over ``[0, 1]`` on ``[-1, 1]^m``, any other over ``[-1, 1]``), and the product table: for each
pair of monomials whose degrees add up to at most ``k``, the index of their product. Pairs of higher degree are not
tabulated; a product bounds them by degree groups (see [reachopt.taylor.model][]).
"""

from __future__ import annotations

import functools
import itertools
import math

import torch

__all__ = ["Basis", "basis"]


class Basis:
    """Monomials of degree ``<= order`` in ``variables`` variables (see the module docstring).

    Attributes:
        exponents: ``[M, m]`` integer exponents, graded (degree 0 first, then the ``m`` linear monomials in variable
            order, then degree 2, ...).
        degree: ``[M]`` total degree of each monomial.
        even: ``[M]`` whether all exponents are even (the monomial is ``>= 0``); ``True`` for the constant.
        left, right, product: the product table: ``z^left[p] * z^right[p] = z^product[p]`` for every pair ``p`` of
            total degree ``<= order``.
    """

    def __init__(self, variables: int, order: int) -> None:
        if variables < 0 or order < 1:
            raise ValueError(f"a Taylor model basis needs >= 0 variables and order >= 1, got {variables}, {order}")
        self.variables, self.order = int(variables), int(order)
        rows: list[tuple[int, ...]] = []
        for d in range(order + 1):
            for combo in itertools.combinations_with_replacement(range(variables), d):
                e = [0] * variables
                for v in combo:
                    e[v] += 1
                rows.append(tuple(e))
        index = {e: i for i, e in enumerate(rows)}
        self.exponents = torch.tensor(rows, dtype=torch.long).reshape(len(rows), variables)
        self.degree = self.exponents.sum(1)
        self.even = (self.exponents % 2 == 0).all(1)
        left, right, prod = [], [], []
        for i, a in enumerate(rows):
            da = sum(a)
            for j, b in enumerate(rows):
                if da + sum(b) <= order:
                    left.append(i)
                    right.append(j)
                    prod.append(index[tuple(x + y for x, y in zip(a, b, strict=True))])
        self.left, self.right = torch.tensor(left, dtype=torch.long), torch.tensor(right, dtype=torch.long)
        self.product = torch.tensor(prod, dtype=torch.long)
        #: the largest number of tabulated pairs that land on one monomial (the length of its dot product)
        self.terms_per_product = int(torch.bincount(self.product, minlength=len(rows)).max()) if rows else 1

    @property
    def size(self) -> int:
        """The number of monomials ``M = C(m + k, k)``."""
        return int(self.exponents.shape[0])

    def linear(self, variable: int) -> int:
        """Index of the monomial ``z_variable``."""
        return 1 + int(variable)

    def evaluate(self, z: torch.Tensor) -> torch.Tensor:
        """All monomials at points ``z`` (``[..., m]``): ``[..., M]``."""
        e = self.exponents.to(z.device)
        return torch.prod(z.unsqueeze(-2) ** e.to(z.dtype), -1) if self.variables else torch.ones(
            *z.shape[:-1], 1, dtype=z.dtype, device=z.device)

    def degree_groups(self) -> list[torch.Tensor]:
        """Per degree ``0..k``: the indices of its monomials."""
        return [torch.nonzero(self.degree == d).flatten() for d in range(self.order + 1)]

    def __repr__(self) -> str:
        return f"Basis(variables={self.variables}, order={self.order}, monomials={self.size})"


@functools.lru_cache(maxsize=32)
def basis(variables: int, order: int) -> Basis:
    """The shared [`Basis`][reachopt.taylor.basis.Basis] of ``(variables, order)``."""
    if math.comb(variables + order, order) > 20000:
        raise ValueError(f"a Taylor model of order {order} in {variables} variables has "
                         f"{math.comb(variables + order, order)} monomials; lower the order")
    return Basis(variables, order)
