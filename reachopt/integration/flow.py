"""[`TaylorFlow`][reachopt.integration.flow.TaylorFlow]: validated Taylor integration of one substep of a plant.

Method (the interval Taylor series method of Moore, Lohner and Nedialkov's VNODE, as JuliaReach's TMJets and Flow*
also use it): over a substep of length ``tau`` from ``x(t) = x`` under a held control ``u``,

    x(t + tau) = sum_{i < K} x_[i](x, u) tau^i  +  x_[K](x(xi), u) tau^K        (Lagrange form, per coordinate)

with ``x_[i]`` the normalised Taylor coefficients of the solution
([`solution_series`][reachopt.integration.series.solution_series]) and ``xi`` in ``[t, t + tau]``. The terms of
degree ``i <= D`` are part of the loop's captured graph, so the bound methods keep their dependence on ``x``; the
terms ``D < i < K`` are bounded by interval evaluation over the substep's start box ``Z``, and the Lagrange term by
interval evaluation of ``x_[K]`` over an a-priori enclosure ``E`` of the trajectory
([`a_priori_enclosure`][reachopt.integration.intervals.a_priori_enclosure]); together they are the remainder
interval. The same coefficients bound the trajectory *during* the substep: ``x(t + s)`` for ``s`` in ``[0, tau]``
lies in ``X + sum_{1 <= i < K} hull(0, tau^i x_[i](Z)) + hull(0, tau^K x_[K](E))`` and in ``E``.

Floating point: the bounds are computed in the dtype of the boxes (float64 for certificates). In float64 the
interval evaluations and the Picard check are rounded outward ([reachopt.primitives.rounding][]), and so are the
sums of the remainder and enclosure terms (by ``gamma(2K + 4)`` times the sum of their magnitudes, which also covers
the rounded powers ``tau**i``). Every remainder and enclosure box is moreover widened by ``rel * (1 + |E|)`` per
coordinate, with ``rel = max(2**-40, 64 eps)`` (``9.1e-13`` in float64): this covers the substep's length and the
polynomial's coefficients being float64 numbers (the exact flow over the float ``tau`` differs from the graph's
polynomial with rounded coefficients by a few ulp of its terms).
"""

from __future__ import annotations

import torch
from torch import nn

from ..errors import IntegrationError, UnsupportedOperationError
from ..graph.capture import capture
from ..graph.graph import ConcreteGraph, Graph
from ..primitives.flow import register_oracle
from ..primitives.rounding import gamma, is_rigorous, round_down, round_up
from .intervals import PicardSettings, a_priori_enclosure, graph_interval
from .series import Series, constant_nodes, solution_series

__all__ = ["TaylorFlow", "margin"]

Bounds = tuple[torch.Tensor, torch.Tensor]


def margin(dtype: torch.dtype) -> float:
    """The relative outward widening of remainder and enclosure boxes in ``dtype``."""
    return max(2.0**-40, 64 * torch.finfo(dtype).eps)


class _Coefficients(nn.Module):
    """``z -> [x_[1]; ...; x_[K]]`` (for interval bounds of the coefficients over boxes)."""

    def __init__(self, flow: TaylorFlow) -> None:
        super().__init__()
        self.flow = flow
        self.register_buffer("_dtype", torch.zeros(1, dtype=torch.float64))  # capture samples in float64

    def forward(self, z):
        xs = self.flow.series(z, self.flow.order)
        x0 = xs[0]
        return torch.cat([torch.zeros_like(x0) if c is None else c for c in xs[1:]], 1)


class _Polynomial(nn.Module):
    """``z -> P(z)``: the substep's Taylor polynomial alone (for backends that rebuild the remainder's value)."""

    def __init__(self, flow: TaylorFlow) -> None:
        super().__init__()
        self.flow = flow
        self.register_buffer("_dtype", torch.zeros(1, dtype=torch.float64))

    def forward(self, z):
        return self.flow.polynomial(z)


class TaylorFlow:
    """The integration oracle of one plant and substep (see the module docstring).

    Args:
        rhs: the captured right-hand side ``z = [x; u] -> x'``.
        state_dim, control_dim: ``n`` and ``m``.
        step: the substep ``tau`` in seconds.
        order: ``K``: the Lagrange remainder is of order ``K``.
        degree: ``D <= K - 1``: the polynomial in the graph has degree ``D``; terms ``D < i < K`` join the remainder
            as intervals over the substep's start box (default ``K - 1``).
        picard: settings of the a-priori enclosure search.
        simulation_steps: Runge-Kutta steps per substep for the remainder's *value* at points (simulation only).
    """

    def __init__(self, rhs: Graph, state_dim: int, control_dim: int, step: float, order: int,
                 picard: PicardSettings | None = None, simulation_steps: int = 4, degree: int | None = None) -> None:
        if any(not w.is_const for n in rhs.nodes for w in (*n.weights, *(() if n.bias is None else (n.bias,)))):
            raise UnsupportedOperationError("the plant's right-hand side reads trainable parameters; validated "
                                            "integration treats the plant as fixed (use constants or buffers)")
        self.rhs, self.n, self.m = rhs, int(state_dim), int(control_dim)
        self.tau, self.order = float(step), int(order)
        self.degree = self.order - 1 if degree is None else int(degree)
        self.picard = picard or PicardSettings()
        self.simulation_steps = int(simulation_steps)
        self._concrete: dict[tuple, ConcreteGraph] = {}
        self._rhs64 = self.concrete(rhs, torch.float64, torch.device("cpu"))
        self.const = constant_nodes(self._rhs64, self.n)
        self.coefficients = capture(_Coefficients(self), self.n + self.m)
        self.handle = register_oracle(self)
        self._memo: list[tuple] = []
        self._polynomial: Graph | None = None

    @property
    def polynomial_graph(self) -> Graph:
        """The polynomial ``z -> P(z)`` as a captured graph (captured on first use), for backends such as CasADi
        that rebuild the remainder's point value as ``RK4(z) - P(z)``."""
        if self._polynomial is None:
            self._polynomial = capture(_Polynomial(self), self.n + self.m)
        return self._polynomial

    def concrete(self, graph: Graph, dtype: torch.dtype, device: torch.device) -> ConcreteGraph:
        """``graph`` materialised for ``dtype`` / ``device`` (cached: the plant's graphs are constant)."""
        key = (id(graph), dtype, torch.device(device))
        if key not in self._concrete:
            self._concrete[key] = graph.materialize(dtype, device)
        return self._concrete[key]

    # ----------------------------------------------------------------- points (traceable)
    def series(self, z: torch.Tensor, order: int) -> Series:
        """State Taylor coefficients ``x_[0..order]`` at points ``z = [x; u]``."""
        return solution_series(self._rhs64, self.const, z, self.n, order)

    def polynomial(self, z: torch.Tensor) -> torch.Tensor:
        """``sum_{i <= D} x_[i](z) tau^i``: the Taylor polynomial in the graph, at the end of the substep."""
        xs = self.series(z, self.degree)
        out = xs[0]
        for i, c in enumerate(xs[1:], start=1):
            if c is not None:
                out = out + c * (self.tau**i)
        return out

    def remainder_value(self, z: torch.Tensor) -> torch.Tensor:
        """Numerical flow (classical Runge-Kutta) minus the polynomial, padded with 0 for the control part.

        A point value, for simulation through the graph and for graph capture (which evaluates it on a fixed
        standard-normal sample of states); where the numerical flow is not finite (the solution blows up) it is 0.
        Bounds never use it.
        """
        with torch.no_grad():
            rhs = self.concrete(self.rhs, z.dtype, z.device)
            x, u = z[:, : self.n], z[:, self.n :]
            h = self.tau / self.simulation_steps
            for _ in range(self.simulation_steps):
                k1 = rhs.forward(torch.cat([x, u], 1))
                k2 = rhs.forward(torch.cat([x + h / 2 * k1, u], 1))
                k3 = rhs.forward(torch.cat([x + h / 2 * k2, u], 1))
                k4 = rhs.forward(torch.cat([x + h * k3, u], 1))
                x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
            r = torch.nan_to_num(x - self.polynomial(z), nan=0.0, posinf=0.0, neginf=0.0)
            return torch.cat([r, torch.zeros_like(u)], 1)

    # ----------------------------------------------------------------- boxes
    def remainder_bounds(self, lower: torch.Tensor, upper: torch.Tensor) -> Bounds:
        """Bounds of the remainder for every ``z`` in the box (control part 0)."""
        return self._analysis(lower, upper)[:2]

    def enclosure_bounds(self, lower: torch.Tensor, upper: torch.Tensor) -> Bounds:
        """A box containing ``x(s)`` for every ``s`` in the substep, from every ``z`` in the box (control part: U)."""
        return self._analysis(lower, upper)[2:]

    def _analysis(self, lower: torch.Tensor, upper: torch.Tensor) -> tuple[torch.Tensor, ...]:
        shape = lower.shape
        lower, upper = lower.reshape(-1, shape[-1]), upper.reshape(-1, shape[-1])
        out = self._bounds(lower, upper)
        return tuple(t.reshape(shape) for t in out)

    def _bounds(self, lower: torch.Tensor, upper: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """Remainder and enclosure boxes. They are computed without autograd; the enclosure keeps the gradient of
        the substep's start box (its dominant term), the remainder (``O(tau^K)``) is a constant for autograd."""
        n = self.n
        rl, rh, el, eh = self._cached_intervals(lower.detach(), upper.detach())
        xl, xh, ul, uh = lower[:, :n], upper[:, :n], lower[:, n:], upper[:, n:]
        zero = torch.zeros_like(ul)
        return (torch.cat([rl, zero], 1), torch.cat([rh, zero], 1),
                torch.cat([xl + (el - xl.detach()), ul], 1), torch.cat([xh + (eh - xh.detach()), uh], 1))

    def _cached_intervals(self, lower: torch.Tensor, upper: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """[`_intervals`][reachopt.integration.flow.TaylorFlow._intervals] of these input *values*, from a memo of
        the last few boxes: a substep's remainder and enclosure nodes read equal boxes (different tensors), and
        the intervals depend on nothing else (the values, the dtype and whether rounding is outward). The memo
        holds copies, so a later in-place change of an input cannot alter an entry."""
        key = (lower.dtype, lower.device, lower.shape, is_rigorous(lower))
        for k, lo, up, out in reversed(self._memo):
            if k == key and torch.equal(lo, lower) and torch.equal(up, upper):
                return out
        if not (bool(torch.isfinite(lower).all()) and bool(torch.isfinite(upper).all())):
            raise IntegrationError("the state or control bounds at the start of an integration substep are not "
                                   "finite; no sound enclosure of the flow exists")
        with torch.no_grad():
            out = self._intervals(lower, upper)
        self._memo = [*self._memo[-7:], (key, lower.clone(), upper.clone(), out)]
        return out

    def _intervals(self, lower: torch.Tensor, upper: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """``(remainder lo, hi, enclosure lo, hi)`` of the state part, widened by the float margin."""
        n, K, tau = self.n, self.order, self.tau
        xl, xh, ul, uh = lower[:, :n], upper[:, :n], lower[:, n:], upper[:, n:]
        rel = margin(lower.dtype)
        rhs = self.concrete(self.rhs, lower.dtype, lower.device)
        pad = rel * (1 + torch.maximum(xl.abs(), xh.abs()))
        el, eh = a_priori_enclosure(rhs, (xl, xh), (ul, uh), tau, self.picard, pad)
        coeff = self.concrete(self.coefficients, lower.dtype, lower.device)
        rows = lower.shape[0]  # the coefficients over E x U (the Lagrange term) and over the start box, in one pass
        bl, bh = graph_interval(coeff, torch.cat([torch.cat([el, ul], 1), lower]),
                                torch.cat([torch.cat([eh, uh], 1), upper]))
        rl, rh = bl[:rows, (K - 1) * n :] * tau**K, bh[:rows, (K - 1) * n :] * tau**K
        cl, ch = bl[rows:], bh[rows:]
        lag_l, lag_h = rl, rh
        for i in range(self.degree + 1, K):  # terms outside the graph: intervals over the start box
            blk = slice((i - 1) * n, i * n)
            rl, rh = rl + cl[:, blk] * tau**i, rh + ch[:, blk] * tau**i
        enc_l, enc_h = xl + lag_l.clamp(max=0), xh + lag_h.clamp(min=0)
        for i in range(1, K):
            blk = slice((i - 1) * n, i * n)
            enc_l = enc_l + (cl[:, blk] * tau**i).clamp(max=0)
            enc_h = enc_h + (ch[:, blk] * tau**i).clamp(min=0)
        enc_l, enc_h = torch.maximum(enc_l, el), torch.minimum(enc_h, eh)
        for t in (rl, rh, enc_l, enc_h):
            if not bool(torch.isfinite(t).all()):
                raise IntegrationError(f"the Taylor coefficients of order up to {K} are not finite over the "
                                       "a-priori enclosure of a substep; no sound remainder exists")
        delta = rel * (1 + torch.maximum(el.abs(), eh.abs()))
        if not is_rigorous(rl):
            return rl - delta, rh + delta, enc_l - delta, enc_h + delta
        # the sums above and the powers tau**i round: gamma(2K + 4) times the sum of the terms' magnitudes
        g = 2 * gamma(2 * K + 4)
        lag = torch.maximum(lag_l.abs(), lag_h.abs())
        terms = [torch.maximum(cl[:, (i - 1) * n : i * n].abs(), ch[:, (i - 1) * n : i * n].abs()) * tau**i
                 for i in range(1, K)]
        err_r = g * (lag + sum(terms[self.degree :], torch.zeros_like(lag)))
        err_e = g * (torch.maximum(xl.abs(), xh.abs()) + lag + sum(terms, torch.zeros_like(lag)))
        return (round_down(rl - delta - err_r), round_up(rh + delta + err_r), round_down(enc_l - delta - err_e),
                round_up(enc_h + delta + err_e))
