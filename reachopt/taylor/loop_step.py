"""One period of a closed loop on Taylor models: controller by linear substitution, plant by model arithmetic.

For the state model ``x = p(z) + [-r, r]`` of a batch of ``X_0`` cells (the construction of CROWN-Reach and POLAR,
in one process): the controller's output is ``u = A x + b + [-g, g]`` from CROWN's linear bounds over the model's
range ([linear_substitution][reachopt.taylor.graph_eval.linear_substitution]; the controller's input and output
maps, offsets, scales and clipping, are part of its graph and so of the bounds); then the plant maps ``[x; u]``:

* a discrete-time plant's ``step(x, u)``, captured once, evaluated on the models
  ([evaluate][reachopt.taylor.graph_eval.evaluate]);
* a continuous-time plant's period: its validated Taylor substeps ([reachopt.integration.sampled_data][]) -- the
  Taylor polynomial of each substep's flow in ordinary primitives, evaluated on the models, plus the Lagrange
  remainder node, a validated interval over the model's range -- and per substep the validated enclosure of the
  states during it, from the same oracle. So the polynomial of the flow composes with the state's model (the
  dependence on ``X_0`` survives the period) and only the remainders are intervals.

Every quantity is float64 and rounded outward (the models' arithmetic, the relaxations, CROWN's rounding ledger,
the integrator's remainders), so the model's set contains the exact set of successors of the model's set.
"""

from __future__ import annotations

import torch
from torch import nn

from ..graph.capture import capture
from ..graph.closed_loop import ClosedLoop
from ..graph.graph import ConcreteGraph
from ..integration.intervals import graph_interval
from ..integration.sampled_data import substeps
from ..primitives.rounding import gamma, round_down, round_up
from .graph_eval import evaluate, linear_substitution
from .model import TaylorModel

__all__ = ["TaylorLoopStep"]

class _Plant(nn.Module):
    """``[x; u] -> step(x, u)``."""

    def __init__(self, system) -> None:
        super().__init__()
        self.system = system
        self.register_buffer("_dtype", torch.zeros(1, dtype=torch.float64))

    def forward(self, z):
        n = self.system.state_dim
        return self.system.step(z[:, :n], z[:, n:])


class _Period(nn.Module):
    """``[x; u] -> [x(h); x_0; ...; x_{S-1}; E_0; ...; E_{S-1}]``: the validated substeps of a continuous-time plant
    under held ``u``, with each substep's start state and the oracle's enclosure of the states during it."""

    def __init__(self, flow, count: int) -> None:
        super().__init__()
        self.flow, self.substeps = flow, int(count)
        self.register_buffer("_dtype", torch.zeros(1, dtype=torch.float64))

    def forward(self, z):
        end, starts, boxes = substeps(self.flow, z, self.substeps, starts=True)
        return torch.cat([end, *starts, *boxes], 1)


class TaylorLoopStep:
    """The period map of ``loop`` on Taylor models (see the module docstring).

    ``step(x)`` returns the next state model and, for a continuous-time plant, the enclosures of the states
    between samples as ``pieces`` boxes per substep, in time order (``None`` for a discrete-time plant).
    """

    def __init__(self, loop: ClosedLoop, pieces: int = 16) -> None:
        if pieces < 1 or pieces & (pieces - 1):
            raise ValueError(f"pieces must be a power of 2, got {pieces}")
        self.loop, self.n, self.pieces = loop, loop.state_dim, int(pieces)
        self.sampled = bool(loop.sampled_data)
        system = loop.system
        self.m = system.control_dim
        dev = torch.device("cpu")
        self.controller: ConcreteGraph = capture(loop.controller, self.n).materialize(torch.float64, dev)
        if self.sampled:
            flow = loop.graph.cache["flow"]  # the loop's own integration oracle
            self.substeps = system.integration.substeps
            self._keep = flow
            plant = capture(_Period(flow, self.substeps), self.n + self.m)
        else:
            self.substeps = 0
            plant = capture(_Plant(system), self.n + self.m)
        self.plant: ConcreteGraph = plant.materialize(torch.float64, dev)

    def control(self, x: TaylorModel) -> TaylorModel:
        """The controller's output model on the state model ``x``."""
        return linear_substitution(self.controller, x)

    def step(self, x: TaylorModel) -> tuple[TaylorModel, tuple[torch.Tensor, torch.Tensor] | None]:
        """The next state model, and the enclosures of the states between samples (continuous-time plants):
        ``(lower, upper)`` of shape ``[B, S * P, n]``, ``P`` time pieces per substep in time order."""
        u = self.control(x)
        out = evaluate(self.plant, TaylorModel.cat([x, u]))
        n = self.n
        nxt = out.outputs(slice(0, n))
        if not self.sampled:
            return nxt, None
        s = self.substeps
        ends = [out.outputs(slice((j + 1) * n, (j + 2) * n)) for j in range(1, s)] + [nxt]
        starts = [out.outputs(slice((j + 1) * n, (j + 2) * n)) for j in range(s)]
        lo, hi = out.outputs(slice((s + 1) * n, None)).bounds()
        ulo, uhi = u.bounds()
        pieces = [self._chords(a, b, lo[:, j * n : (j + 1) * n], hi[:, j * n : (j + 1) * n], ulo, uhi)
                  for j, (a, b) in enumerate(zip(starts, ends, strict=True))]
        return nxt, (torch.cat([p[0] for p in pieces], 1), torch.cat([p[1] for p in pieces], 1))

    def _chords(self, a: TaylorModel, b: TaylorModel, e_lo: torch.Tensor, e_hi: torch.Tensor, ulo: torch.Tensor,
                uhi: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """One substep's states in ``P`` time pieces ``[B, P, n]``.

        Along one trajectory (one point ``z``, ``e`` of the models) each coordinate is within ``tau^2 / 8 max |x''|``
        of the chord between its values at the substep's start and end (models ``a`` and ``b``), and ``x'' = 2
        x_[2]`` is bounded over the oracle's enclosure ``E`` of the substep. The chord over the time fraction
        ``lambda`` in ``[l0, l1]`` is ``(1 - lm) a + lm b + (lambda - lm)(b - a)``: a model plus ``lr |b - a|``. Each
        piece is intersected with ``E`` (both are sound)."""
        flow = self._keep
        count = self.pieces if flow.order >= 2 else 1
        if count == 1:
            return e_lo.unsqueeze(1), e_hi.unsqueeze(1)
        coeff = flow.concrete(flow.coefficients, torch.float64, e_lo.device)
        n = self.n
        cl, ch = graph_interval(coeff, torch.cat([e_lo, ulo], 1), torch.cat([e_hi, uhi], 1))
        second = torch.maximum(cl[:, n : 2 * n].abs(), ch[:, n : 2 * n].abs())
        bend = round_up(round_up(second * (flow.tau**2)) * 0.25 * (1 + 4 * gamma(4)))
        span = (b - a).magnitude()
        out_lo, out_hi = [], []
        for i in range(count):
            mid, rad = (2 * i + 1) / (2 * count), 1 / (2 * count)  # exact binary fractions for a power-of-2 count
            chord = a.scale(torch.full_like(e_lo, 1 - mid)) + b.scale(torch.full_like(e_lo, mid))
            lo, hi = chord.bounds()
            widen = round_up(round_up(span * rad) + bend)
            out_lo.append(torch.maximum(round_down(lo - widen), e_lo))
            out_hi.append(torch.minimum(round_up(hi + widen), e_hi))
        return torch.stack(out_lo, 1), torch.stack(out_hi, 1)
