"""VCAS: the vertical collision avoidance benchmark, a discrete-time loop that switches networks.

State ``(h, hdot0, tau)`` -- intruder altitude relative to the ownship [ft], ownship climb rate [ft/s], time to loss
of horizontal separation [s] -- plus the previous advisory ``adv``. Every second (``T = 1``)::

    adv+   = argmax N_adv(normalise(h, hdot0, tau))       nine ReLU networks, one per previous advisory
    a      = acceleration(adv+, adv, hdot0)
    h+     = h - hdot0 - a / 2,   hdot0+ = hdot0 + a,   tau+ = tau - 1

The advisories are COC, DNC, DND, DES1500, CL1500, SDES1500, SCL1500, SDES2500, SCL2500. Each advisory lists up to
three accelerations (``g = 32.2`` ft/s^2); ``"middle"`` takes the middle one, ``"worst"`` the first one, which is
the smallest, and for this encounter (intruder below the ownship, ``h < 0``) the one that closes the gap fastest
(the benchmark text and CORA's ARCH-COMP code use the same lists). A pilot who already complies keeps the rate
(``a = 0``). Compliance means the climb rate lies in the advisory's range (DNC: ``<= 0`` ft/min, DND: ``>= 0``,
DES1500 / SDES1500: ``<= -1500``, CL1500 / SCL1500: ``>= 1500``, SDES2500: ``<= -2500``, SCL2500: ``>= 2500``; COC
never complies, so it takes its listed acceleration). Two conventions exist among the competition's tools; both
are options (``compliance``):

- ``"juliareach"`` (default): the rate is converted to ft/min (``60 hdot0``), and ``a = 0`` needs the new advisory
  to equal the previous one (a continuing advisory); this is the benchmark's description, with consistent units.
- ``"cora"``: the rate in ft/s is compared with the ft/min thresholds, whatever the previous advisory.

**Reachability** is exact-branching: over a box of states every advisory whose score can be maximal (no other score
is provably larger, by CROWN bounds on all pairwise differences of the nine outputs) is followed, and so is every
acceleration the compliance test cannot decide; branches reaching the same advisory are merged into their hull. The
affine update is computed with outward rounding. The boxes of the branches are the pieces of the reachable set.
"""

from __future__ import annotations

import time
from typing import Any

import torch
from torch import nn

from ...bounds.crown import crown_bounds
from ...errors import ConfigError
from ...graph.capture import capture
from ...sets import Box
from .instance import AbstractInstance, CellTube, Confirmation, Simulation

__all__ = ["ACCELERATIONS", "ADVISORIES", "COMPLIANCE", "VCASInstance"]

ADVISORIES = ("COC", "DNC", "DND", "DES1500", "CL1500", "SDES1500", "SCL1500", "SDES2500", "SCL2500")
G = 32.2
ACCELERATIONS: dict[str, tuple[float, float, float]] = {
    "COC": (-G / 8, 0.0, G / 8),
    "DNC": (-G / 3, -7 * G / 24, -G / 4),
    "DND": (G / 4, 7 * G / 24, G / 3),
    "DES1500": (-G / 3, -7 * G / 24, -G / 4),
    "CL1500": (G / 4, 7 * G / 24, G / 3),
    "SDES1500": (-G / 3, -G / 3, -G / 3),
    "SCL1500": (G / 3, G / 3, G / 3),
    "SDES2500": (-G / 3, -G / 3, -G / 3),
    "SCL2500": (G / 3, G / 3, G / 3),
}
"""The benchmark's acceleration choices per advisory [ft/s^2]: (first = worst, middle, last)."""
INF = float("inf")
COMPLIANCE: dict[str, tuple[float, float] | None] = {
    "COC": None, "DNC": (-INF, 0.0), "DND": (0.0, INF), "DES1500": (-INF, -1500.0), "CL1500": (1500.0, INF),
    "SDES1500": (-INF, -1500.0), "SCL1500": (1500.0, INF), "SDES2500": (-INF, -2500.0), "SCL2500": (2500.0, INF),
}
"""Climb rates [ft/min] that comply with each advisory (``None``: none does)."""
MODES = {"worst": 0, "middle": 1}
CONVENTIONS = ("juliareach", "cora")
_AMBIGUOUS = 1e-9  # relative score gap under which a simulated argmax is not trusted for a counterexample


def _down(v: torch.Tensor) -> torch.Tensor:
    return torch.nextafter(v, torch.full_like(v, -INF))


def _up(v: torch.Tensor) -> torch.Tensor:
    return torch.nextafter(v, torch.full_like(v, INF))


class VCASInstance(AbstractInstance):
    """The VCAS problem (module docstring): nine networks indexed by the previous advisory.

    Args:
        networks: nine float64 modules (normalisation included) mapping ``(h, hdot0, tau)`` to nine scores.
        mode: ``"worst"`` or ``"middle"`` acceleration.
        compliance: ``"juliareach"`` or ``"cora"`` (see the module docstring).
        initial_advisory: the advisory before the first step (``"COC"``).
    """

    kind = "vcas"
    continuous = False
    plant_name = "VCAS (9 networks)"

    def __init__(self, name: str, description: str, networks: list[nn.Module], mode: str, compliance: str,
                 initial_advisory: str, initial: Box, steps: int, prop, settings: dict[str, Any],
                 plot: list[tuple[str, str]]) -> None:
        if len(networks) != len(ADVISORIES):
            raise ConfigError(f"VCAS needs {len(ADVISORIES)} networks (one per advisory), got {len(networks)}")
        if mode not in MODES:
            raise ConfigError(f"VCAS acceleration must be one of {sorted(MODES)}, got {mode!r}")
        if compliance not in CONVENTIONS:
            raise ConfigError(f"VCAS compliance must be one of {list(CONVENTIONS)}, got {compliance!r}")
        if initial_advisory not in ADVISORIES:
            raise ConfigError(f"unknown advisory {initial_advisory!r}; advisories: {', '.join(ADVISORIES)}")
        if initial.dim != 3:
            raise ConfigError(f"the VCAS state is (h, hdot0, tau): X_0 needs 3 coordinates, got {initial.dim}")
        self.name, self.description = name, description
        self.networks = [net.double() for net in networks]
        self.mode, self.compliance = mode, compliance
        self.adv0 = ADVISORIES.index(initial_advisory)
        self.initial, self.period, self.steps, self.prop = initial, 1.0, int(steps), prop
        self.settings, self.plot = settings, plot
        self.state_names = ("h", "hdot0", "tau")
        self.accel = torch.tensor([ACCELERATIONS[a][MODES[mode]] for a in ADVISORIES], dtype=torch.float64)
        self._graphs: dict[int, Any] = {}

    def method_settings(self) -> dict[str, Any]:
        """The acceleration choice and compliance convention; how advisories are bounded."""
        return {"acceleration": self.mode, "compliance": self.compliance,
                "initial_advisory": ADVISORIES[self.adv0], "reach_method": "crown advisory branching"}

    # ------------------------------------------------------------- dynamics
    def _rate(self, hdot: torch.Tensor) -> torch.Tensor:
        return hdot * 60.0 if self.compliance == "juliareach" else hdot

    def _complies(self, adv: torch.Tensor, hdot: torch.Tensor) -> torch.Tensor:
        rate, out = self._rate(hdot), torch.zeros_like(hdot, dtype=torch.bool)
        for i, name in enumerate(ADVISORIES):
            rng = COMPLIANCE[name]
            if rng is not None:
                out |= (adv == i) & (rate >= rng[0]) & (rate <= rng[1])
        return out

    def _scores(self, adv: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        out = x.new_zeros((x.shape[0], len(ADVISORIES)))
        for i in adv.unique().tolist():
            sel = adv == i
            out[sel] = self.networks[i](x[sel])
        return out

    def _rollout(self, x0: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(states [K+1, N, 3], advisories [K+1, N], smallest relative score gap [N])``."""
        x = x0.to(torch.float64)
        adv = torch.full((x.shape[0],), self.adv0, dtype=torch.long)
        states, advs, gap = [x], [adv], torch.full((x.shape[0],), INF, dtype=torch.float64)
        with torch.no_grad():
            for _ in range(self.steps):
                y = self._scores(adv, x)
                top = torch.topk(y, 2, dim=1).values
                gap = torch.minimum(gap, (top[:, 0] - top[:, 1]) / (1 + top[:, 0].abs()))
                new = y.argmax(1)
                keep = self._complies(new, x[:, 1])
                if self.compliance == "juliareach":
                    keep &= new == adv
                a = torch.where(keep, torch.zeros_like(x[:, 1]), self.accel[new])
                x = torch.stack([x[:, 0] - x[:, 1] - a / 2, x[:, 1] + a, x[:, 2] - 1.0], dim=1)
                adv = new
                states.append(x)
                advs.append(adv)
        return torch.stack(states), torch.stack(advs), gap

    def simulate(self, x0: torch.Tensor, substeps: int | None = None) -> Simulation:
        """Exact float64 trajectories (the advisory logic is not differentiable; ``substeps`` does not apply)."""
        states, _, _ = self._rollout(x0)
        return Simulation(states, torch.zeros(0, dtype=torch.float64), states.new_zeros((0, *states.shape[1:])))

    def confirm(self, x0: torch.Tensor) -> Confirmation:
        """Re-run ``x0`` in float64; a trajectory whose advisory choice was nearly a tie (relative score gap under
        1e-9) gets a NaN margin, so it is never reported as a counterexample."""
        states, advs, gap = self._rollout(x0.reshape(1, -1))
        m, t, c = self.prop.worst_point(states, self.period)
        if not float(gap[0]) > _AMBIGUOUS:
            m = float("nan")
        method = f"discrete map in float64 (advisories {[ADVISORIES[i] for i in advs[:, 0].tolist()]})"
        return Confirmation(x0.reshape(-1).to(torch.float64), states[:, 0], [m], (t, c), method)

    # ----------------------------------------------------------- reachability
    def _graph(self, adv: int):
        """Captured graph (float64, concrete) of network ``adv`` followed by all pairwise score differences."""
        if adv not in self._graphs:
            k = len(ADVISORIES)
            rows = [(j, i) for i in range(k) for j in range(k) if j != i]  # row -> y_j - y_i
            diff = nn.Linear(k, len(rows), bias=False, dtype=torch.float64)
            with torch.no_grad():
                diff.weight.zero_()
                for r, (j, i) in enumerate(rows):
                    diff.weight[r, j], diff.weight[r, i] = 1.0, -1.0
            diff.weight.requires_grad_(False)
            module = nn.Sequential(self.networks[adv], diff)
            self._graphs[adv] = (capture(module, 3).materialize(torch.float64), rows)
        return self._graphs[adv]

    def _possible(self, adv: int, lo: torch.Tensor, hi: torch.Tensor) -> list[int]:
        """Advisories whose score can be maximal over the box (no other score provably larger)."""
        graph, rows = self._graph(adv)
        with torch.no_grad():
            lower, upper = crown_bounds(graph, lo.reshape(1, -1), hi.reshape(1, -1))
        lower = lower[0]
        eps = 1e-9 * (1 + float(torch.maximum(lower.abs(), upper[0].abs()).max()))
        beaten = {i for r, (_, i) in enumerate(rows) if float(lower[r]) > eps}
        return [i for i in range(len(ADVISORIES)) if i not in beaten]

    def _accelerations(self, new: int, prev: int, hd_lo: float, hd_hi: float) -> list[float]:
        rng = COMPLIANCE[ADVISORIES[new]]
        listed = float(self.accel[new])
        if rng is None or (self.compliance == "juliareach" and new != prev):
            return [listed]
        r_lo, r_hi = self._rate(torch.tensor(hd_lo)), self._rate(torch.tensor(hd_hi))
        if rng[0] <= r_lo and r_hi <= rng[1]:
            return [0.0]
        if r_hi < rng[0] or r_lo > rng[1]:
            return [listed]
        return [0.0, listed]

    @staticmethod
    def _update(lo: torch.Tensor, hi: torch.Tensor, a: float) -> tuple[torch.Tensor, torch.Tensor]:
        half = torch.tensor(a / 2, dtype=torch.float64)
        h_lo = _down(_down(lo[0] - hi[1]) - half)
        h_hi = _up(_up(hi[0] - lo[1]) - half)
        acc = torch.tensor(a, dtype=torch.float64)
        return (torch.stack([h_lo, _down(lo[1] + acc), lo[2] - 1.0]),
                torch.stack([h_hi, _up(hi[1] + acc), hi[2] - 1.0]))

    def reach_cell(self, cell: Box) -> CellTube:
        """Branching reachable boxes from ``cell`` (module docstring); pieces are the branches of each step."""
        start = time.perf_counter()
        branches = {self.adv0: (cell.lower.detach().to(torch.float64), cell.upper.detach().to(torch.float64))}
        pieces = [_stack(branches)]
        advisories = [[ADVISORIES[self.adv0]]]
        for _ in range(self.steps):
            nxt: dict[int, tuple[torch.Tensor, torch.Tensor]] = {}
            for prev, (lo, hi) in branches.items():
                for new in self._possible(prev, lo, hi):
                    for a in self._accelerations(new, prev, float(lo[1]), float(hi[1])):
                        nlo, nhi = self._update(lo, hi, a)
                        if new in nxt:
                            nlo, nhi = torch.minimum(nxt[new][0], nlo), torch.maximum(nxt[new][1], nhi)
                        nxt[new] = (nlo, nhi)
            branches = nxt
            pieces.append(_stack(branches))
            advisories.append([ADVISORIES[i] for i in sorted(branches)])
        info = {"method": "crown advisory branching", "advisories": advisories,
                "seconds": time.perf_counter() - start}
        return CellTube(pieces, None, info)


def _stack(branches: dict[int, tuple[torch.Tensor, torch.Tensor]]) -> tuple[torch.Tensor, torch.Tensor]:
    keys = sorted(branches)
    return torch.stack([branches[k][0] for k in keys]), torch.stack([branches[k][1] for k in keys])
