"""Nodes of sampled-data graphs whose bounds come from validated integration of a plant's flow.

The captured step of a continuous-time plant ([reachopt.integration][]) holds, for each integration substep, the
Taylor polynomial of the flow in time, built from ordinary primitives, and two kinds of node whose bounds an
integration *oracle* ([`TaylorFlow`][reachopt.integration.flow.TaylorFlow]) computes from the bounds of their input
``z = [x; u]`` (the state at the start of the substep and the held control):

* ``flow-remainder``: the Lagrange remainder ``x(t + tau) - P(x(t), u)`` of the Taylor polynomial ``P``;
* ``flow-enclosure``: a state on the trajectory during the substep; its bounds contain ``x(s)`` for every ``s`` in
  ``[t, t + tau]`` (the between-sample enclosure).

Both relax to their interval (slope 0): the remainder enters CROWN, alpha-CROWN, the LP and the MILP as an interval
while the polynomial keeps its linear dependence on the state. Input and output have the size of ``z``; the control
part of the output is 0 (remainder) or the control's own box (enclosure). The node's ``flow`` parameter holds the
oracle's handle ([`register_oracle`][reachopt.primitives.flow.register_oracle]); an oracle lives as long as a graph
that uses it (the graph keeps a reference in its ``cache``).
"""

from __future__ import annotations

import itertools
import weakref
from typing import Any, Protocol

import torch

from ..errors import IntegrationError
from .base import Primitive, Relaxation

__all__ = ["FlowEnclosure", "FlowOracle", "FlowRemainder", "flow_enclosure", "flow_remainder", "oracle_of",
           "register_oracle"]

_ORACLES: weakref.WeakValueDictionary[int, Any] = weakref.WeakValueDictionary()
_HANDLES = itertools.count(1)


class FlowOracle(Protocol):
    """What a flow node asks its integration scheme (shapes ``[..., n + m]``)."""

    def remainder_bounds(self, lower: torch.Tensor, upper: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Bounds of the remainder for every ``z`` in the box."""

    def enclosure_bounds(self, lower: torch.Tensor, upper: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """A box containing the trajectory over the substep from every ``z`` in the box."""

    def remainder_value(self, z: torch.Tensor) -> torch.Tensor:
        """The remainder at points ``z`` (numerical flow minus the Taylor polynomial: simulation, not a bound)."""


def register_oracle(oracle: FlowOracle) -> int:
    """Register an integration oracle; returns the handle that flow nodes store (small integers, exact in float32)."""
    handle = next(_HANDLES)
    _ORACLES[handle] = oracle
    return handle


def oracle_of(params: dict[str, torch.Tensor] | int) -> FlowOracle:
    """The oracle of a flow node (from its parameters or its handle)."""
    handle = params if isinstance(params, int) else int(params["flow"].reshape(-1)[0].item())
    oracle = _ORACLES.get(handle)
    if oracle is None:
        raise IntegrationError(f"flow node refers to integration scheme #{handle}, which no longer exists; "
                               "recapture the loop (loop.recapture())")
    return oracle


def flow_remainder(z: torch.Tensor, handle: int) -> torch.Tensor:
    """The remainder of substep integration at points ``z`` ``[B, n + m]`` (a leaf of graph capture)."""
    return oracle_of(handle).remainder_value(z)


def flow_enclosure(z: torch.Tensor, handle: int) -> torch.Tensor:
    """A state on the trajectory during the substep: at a point, the start ``z`` itself (a leaf of graph capture)."""
    return z + 0.0


class _FlowBox(Primitive):
    """A node whose value lies in a box computed by the oracle from the box of its input; relaxed by that box."""

    arity = 1
    lower_bias_zero = False
    elementwise = False  # the oracle's box of each element depends on the whole input box
    which = ""

    def _bounds(self, l: torch.Tensor, u: torch.Tensor, p: dict[str, torch.Tensor]):
        return getattr(oracle_of(p), f"{self.which}_bounds")(l, u)

    def interval(self, l, u, p):
        """The oracle's box (sound for every input in ``[l, u]``)."""
        return self._bounds(l, u, p)

    def relax(self, l, u, p) -> Relaxation:
        """Constant planes at the interval ends (slope 0)."""
        return self.relax_interval(l, u, p)[0]

    def relax_interval(self, l, u, p):
        """``(relax, interval)`` from one oracle call."""
        lo, hi = self._bounds(l, u, p)
        z = torch.zeros_like(lo)
        return Relaxation(z, lo, z, hi), (lo, hi)

    def relax_with_slopes(self, l, u, k_l, k_u, p) -> Relaxation:
        """The constant planes whatever the slopes (alpha-CROWN's slopes have no effect here)."""
        lo, hi = self._bounds(l, u, p)
        z = torch.zeros_like(k_l)
        return Relaxation(z, lo.expand_as(k_l), z, hi.expand_as(k_u))

    def project_slopes(self, l, u, k_l, k_u):
        """Identity (the slopes are unused)."""
        return k_l, k_u

    series = None  # a flow node is the integrator's output, never part of a right-hand side

    def capture_rules(self):
        """The leaf function (``flow_remainder`` / ``flow_enclosure``) of sampled-data graphs, with the handle of
        its oracle."""
        return {self.leaf: lambda b, args, kwargs: b.elementwise(self.name, args[0],
                                                                 {"flow": torch.tensor(float(args[1]))})}

    def lp(self, model, node) -> bool:
        """Relaxed by its interval: the node box ``l <= y <= u`` that every variable gets is its whole encoding."""
        return False

    milp = lp


class FlowRemainder(_FlowBox):
    """The Lagrange remainder of a substep's Taylor polynomial (see the module docstring)."""

    name = "flow-remainder"
    which = "remainder"
    leaf = staticmethod(flow_remainder)

    def forward(self, x, p):
        """The numerical remainder (simulation, not a bound)."""
        return oracle_of(p).remainder_value(x)

    def casadi(self, ca, z, p):
        """``RK4(z) - P(z)`` over one substep for ``z = [x; u]`` (control part 0), as in torch: the expression follows
        the simulated plant (``ca.step(graph, x)`` is the CasADi expression of a captured graph)."""
        flow = oracle_of(p)
        n = flow.n
        x, u = z[:n], z[n:]
        h = flow.tau / flow.simulation_steps

        def f(state):
            return ca.step(flow.rhs, ca.vertcat(state, u))

        for _ in range(flow.simulation_steps):
            k1 = f(x)
            k2 = f(x + h / 2 * k1)
            k3 = f(x + h / 2 * k2)
            k4 = f(x + h * k3)
            x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        return ca.vertcat(x - ca.step(flow.polynomial_graph, z), 0 * u)


class FlowEnclosure(_FlowBox):
    """A state during a substep; its bounds are the between-sample enclosure (see the module docstring)."""

    name = "flow-enclosure"
    which = "enclosure"
    leaf = staticmethod(flow_enclosure)

    def forward(self, x, p):
        """The substep's start point (a member of the enclosure)."""
        return x + 0.0

    def casadi(self, ca, z, p):
        """The substep's start point (as in torch)."""
        return z
