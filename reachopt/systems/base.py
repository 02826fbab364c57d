"""The [`System`][reachopt.systems.base.System] interface: dynamics written once in torch.

A discrete-time system gives ``x_next = step(x, u)``. A continuous-time plant under sample-and-hold control
([ODESystem][reachopt.systems.base.ODESystem]) gives ``x' = rhs(x, u)`` and a sample period ``h``: the controller's
output ``u_k = pi(x(k h))`` is held constant on ``[k h, (k + 1) h)``. Its ``step`` integrates one period with a
fixed-step classical Runge-Kutta scheme: that is for *simulation* (sampled trajectories, falsification candidates),
accurate but not a bound. Sound reachable sets of such a plant come from validated integration
([reachopt.integration][]), configured per plant by a [`TaylorIntegration`][reachopt.systems.base.TaylorIntegration].
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, replace

import torch
from torch import nn

from ..errors import ConfigError

__all__ = ["FunctionODESystem", "FunctionSystem", "ODESystem", "System", "TaylorIntegration"]

MAX_SUBSTEP = 0.1
"""Seconds: the default number of substeps keeps each substep at most this long."""


class System(nn.Module):
    """Discrete-time dynamics on batches: ``step(x [B, n], u [B, m]) -> x_next [B, n]``.

    The step is plain torch code; every bound method and verifier derives from one capture of it.
    Subclasses set ``state_dim`` and ``control_dim`` and implement [`step`][reachopt.systems.base.System.step].
    """

    state_dim: int
    control_dim: int
    #: names of the state coordinates (for tables and plots)
    state_names: tuple[str, ...] = ()
    #: indices of the positional coordinates (used by volume and overlap losses, xy plots)
    positional_dims: tuple[int, ...] = (0, 1)

    def __init__(self, state_dim: int, control_dim: int) -> None:
        super().__init__()
        if state_dim < 1 or control_dim < 1:
            raise ValueError(f"state_dim and control_dim must be >= 1, got {state_dim}, {control_dim}")
        self.state_dim = int(state_dim)
        self.control_dim = int(control_dim)

    def step(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """Next states of a batch."""
        raise NotImplementedError(f"{type(self).__name__} must implement step(x, u)")

    def forward(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """Same as [`step`][reachopt.systems.base.System.step]."""
        return self.step(x, u)

    def rest_input(self) -> tuple[float, ...] | None:
        """A control ``u_r`` with ``step(x, u_r) == x`` for every state (exactly), or ``None`` if there is none.

        Invariance certificates use it: where a policy provably outputs ``u_r`` the state provably stays
        put. Only declare it when it holds by the equations (the tests check it bitwise on samples).
        """
        return None

    def rest_channels(self) -> dict[int, tuple[int, ...]]:
        """Per control ``j``: the state coordinates that stay unchanged whenever ``u_j`` equals ``rest_input()[j]``,
        whatever the other controls are (exactly, by the equations). Empty if nothing is declared.

        This refines [`rest_input`][reachopt.systems.base.System.rest_input] (all controls at rest leaves every
        coordinate unchanged): a policy
        that provably rests on one channel freezes those coordinates, and the invariance check then uses
        the cell's own interval for them instead of a bound.
        """
        return {}

    def step_signs(self, lower: torch.Tensor, upper: torch.Tensor, control_signs: torch.Tensor) -> torch.Tensor | None:
        """Proven signs of ``x_i+ - x_i`` on state cells ``[K, n]``, given proven control signs ``[K, m]``.

        ``control_signs`` holds ``+1`` where ``u_j >= rest_input()[j]`` is proven, ``-1`` where
        ``u_j <= rest_input()[j]``, ``0`` where nothing is known. Return ``[K, n]`` with ``+1`` where
        ``x_i+ >= x_i`` then holds exactly, ``-1`` where ``x_i+ <= x_i``, ``0`` where unknown; or ``None``
        (the default: nothing declared). Invariance checks use it on the faces of a box where the motion is
        inward but can be 0, which no bound with a margin can show.
        """
        return None

    @classmethod
    def from_function(
        cls,
        step: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
        *,
        state_dim: int,
        control_dim: int,
        name: str | None = None,
        positional_dims: tuple[int, ...] | None = None,
        rest_input: tuple[float, ...] | None = None,
    ) -> FunctionSystem:
        """Wrap a plain torch function ``step(x, u) -> x_next`` (batched) as a system.

        ``rest_input``: a control that leaves every state unchanged, if the dynamics have one
        (see [`System.rest_input`][reachopt.systems.base.System.rest_input]).
        """
        return FunctionSystem(step, state_dim, control_dim, name=name, positional_dims=positional_dims,
                              rest_input=rest_input)

    @classmethod
    def from_ode(
        cls,
        rhs: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
        *,
        state_dim: int,
        control_dim: int,
        period: float,
        name: str | None = None,
        positional_dims: tuple[int, ...] | None = None,
        integration: TaylorIntegration | None = None,
        simulation_substeps: int = 20,
    ) -> FunctionODESystem:
        """A continuous-time plant ``x' = rhs(x, u)`` (plain torch on batches) sampled every ``period`` seconds.

        The controller's output ``u = pi(x(k h))`` is held constant on ``[k h, (k + 1) h)``. Reachable sets of a
        loop with this plant come from validated integration, configured by ``integration``
        ([`TaylorIntegration`][reachopt.systems.base.TaylorIntegration]; default: order 4, substeps of at most
        0.1 s); ``simulation_substeps`` Runge-Kutta steps per period serve simulation.
        """
        return FunctionODESystem(rhs, state_dim, control_dim, period, name=name, positional_dims=positional_dims,
                                 simulation_substeps=simulation_substeps, integration=integration)

    def extra_repr(self) -> str:
        return f"state_dim={self.state_dim}, control_dim={self.control_dim}"


class FunctionSystem(System):
    """A system defined by a user's step function (see
    [`System.from_function`][reachopt.systems.base.System.from_function])."""

    def __init__(self, step: Callable[[torch.Tensor, torch.Tensor], torch.Tensor], state_dim: int,
                 control_dim: int, name: str | None = None, positional_dims: tuple[int, ...] | None = None,
                 rest_input: tuple[float, ...] | None = None) -> None:
        super().__init__(state_dim, control_dim)
        if not callable(step):
            raise TypeError("step must be callable: step(x, u) -> x_next")
        if rest_input is not None and len(rest_input) != control_dim:
            raise ValueError(f"rest_input has {len(rest_input)} entries, the system has {control_dim} controls")
        self._rest = None if rest_input is None else tuple(float(r) for r in rest_input)
        self._step_fn = step
        self.name = name or getattr(step, "__name__", "system")
        if positional_dims is not None:
            self.positional_dims = tuple(positional_dims)
        elif state_dim < 2:
            self.positional_dims = (0,)

    def step(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        return self._step_fn(x, u)

    def rest_input(self) -> tuple[float, ...] | None:
        return self._rest


@dataclass(frozen=True)
class TaylorIntegration:
    """How validated integration bounds a sampled-data plant between control steps (the Taylor series method).

    Each period is split into ``substeps`` steps of ``tau = period / substeps``. Over each, the solution is
    ``x(t + tau) = sum_{i < K} x_[i] tau^i + x_[K](xi) tau^K`` (Lagrange form, ``K = order``). The loop's graph holds
    the terms of degree ``<= graph_degree`` as ordinary primitives, so every bound method keeps their dependence on the
    state; the terms of degree ``graph_degree < i < K`` are bounded by intervals over the substep's start box, and the
    Lagrange term over an a-priori enclosure found by interval Picard iteration ([reachopt.integration.flow][]).
    Together they form the substep's remainder interval.

    Attributes:
        order: ``K >= 1``: the remainder shrinks like ``tau^K``.
        substeps: ``S >= 1`` Taylor steps per period; ``None`` picks ``ceil(period / 0.1)``.
        graph_degree: ``D`` with ``1 <= D <= K - 1`` (``None``: ``min(K - 1, 2)``). The graph grows like ``D^2``
            products per substep and CROWN's cost about quadratically in the graph, so a low ``D`` is much cheaper;
            the terms left out widen the boxes by about ``tau^(D+1)`` times the box's width (with order 4, degree 2 was
            within 1% of degree 3 on the test plants, at 30% to 95% of its cost).
        picard_iterations: Picard iterations per enclosure attempt.
        picard_splits: how often a substep may be halved when no enclosure is found (then an error is raised).
    """

    order: int = 4
    substeps: int | None = None
    graph_degree: int | None = None
    picard_iterations: int = 12
    picard_splits: int = 4

    def __post_init__(self) -> None:
        if int(self.order) < 1:
            raise ConfigError(f"the Taylor order must be >= 1, got {self.order}")
        if self.substeps is not None and int(self.substeps) < 1:
            raise ConfigError(f"substeps must be >= 1, got {self.substeps}")
        if self.graph_degree is not None and not 1 <= int(self.graph_degree) <= max(int(self.order) - 1, 1):
            raise ConfigError(f"graph_degree must lie in [1, order - 1] = [1, {max(int(self.order) - 1, 1)}], got "
                              f"{self.graph_degree}")
        if int(self.picard_iterations) < 1 or int(self.picard_splits) < 0:
            raise ConfigError("picard_iterations must be >= 1 and picard_splits >= 0, got "
                              f"{self.picard_iterations}, {self.picard_splits}")

    @property
    def degree(self) -> int:
        """The polynomial degree ``D`` the graph holds (``graph_degree``, or ``min(order - 1, 2)``)."""
        if self.graph_degree is not None:
            return int(self.graph_degree)
        return min(max(int(self.order) - 1, 0), 2)

    def for_period(self, period: float) -> TaylorIntegration:
        """These settings with ``substeps`` resolved for ``period``."""
        if self.substeps is not None:
            return self
        return replace(self, substeps=max(1, math.ceil(period / MAX_SUBSTEP - 1e-9)))


class ODESystem(System):
    """A plant ``x' = rhs(x, u)`` (batched torch) sampled every ``period`` seconds, control held in between.

    Subclasses set ``state_dim``, ``control_dim`` and ``period`` and implement
    [rhs][reachopt.systems.base.ODESystem.rhs]. ``simulation_substeps`` is the number of Runge-Kutta steps per period of
    [step][reachopt.systems.base.ODESystem.step] (simulation only). ``integration`` configures the validated
    integration that bounds the loop ([`TaylorIntegration`][reachopt.systems.base.TaylorIntegration]; a subclass may
    set a class-level default ``default_integration``).

    Uncertain constant parameters (a disturbance ``w`` in a known interval, as in the ARCH-COMP unicycle) are
    modelled as extra state coordinates with zero derivative, so their interval is part of ``X_0``.

    Raises:
        ConfigError: the period is not a positive finite number, or substeps < 1.
    """

    period: float
    simulation_substeps: int = 20
    #: the plant's default validated-integration settings
    default_integration: TaylorIntegration = TaylorIntegration()

    def __init__(self, state_dim: int, control_dim: int, period: float, simulation_substeps: int = 20,
                 integration: TaylorIntegration | dict | None = None) -> None:
        super().__init__(state_dim, control_dim)
        period = float(period)
        if not period > 0 or period == float("inf"):
            raise ConfigError(f"the sample period must be a positive finite number of seconds, got {period}")
        if int(simulation_substeps) < 1:
            raise ConfigError(f"simulation_substeps must be >= 1, got {simulation_substeps}")
        self.period = period
        self.simulation_substeps = int(simulation_substeps)
        self.integration = integration

    @property
    def integration(self) -> TaylorIntegration:
        """The validated-integration settings (with substeps resolved for the period); assign to change them."""
        return (self._integration or self.default_integration).for_period(self.period)

    @integration.setter
    def integration(self, value: TaylorIntegration | dict | None) -> None:
        if isinstance(value, dict):  # from JSON / TOML configurations
            try:
                value = TaylorIntegration(**value)
            except TypeError as exc:
                raise ConfigError(f"bad integration settings {value!r}: {exc}") from None
        if value is not None and not isinstance(value, TaylorIntegration):
            raise TypeError(f"integration must be a TaylorIntegration (or a dict of its fields), got "
                            f"{type(value).__name__}")
        self._integration = value

    def rhs(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """The time derivative ``x'`` of a batch of states ``[B, n]`` under held controls ``[B, m]``."""
        raise NotImplementedError(f"{type(self).__name__} must implement rhs(x, u)")

    def step(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """The state one period later (classical Runge-Kutta, ``simulation_substeps`` steps): simulation only."""
        h = self.period / self.simulation_substeps
        for _ in range(self.simulation_substeps):
            k1 = self.rhs(x, u)
            k2 = self.rhs(x + h / 2 * k1, u)
            k3 = self.rhs(x + h / 2 * k2, u)
            k4 = self.rhs(x + h * k3, u)
            x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        return x

    def extra_repr(self) -> str:
        return f"{super().extra_repr()}, period={self.period}"


class FunctionODESystem(ODESystem):
    """A plant defined by a user's right-hand side (see [System.from_ode][reachopt.systems.base.System.from_ode])."""

    def __init__(self, rhs: Callable[[torch.Tensor, torch.Tensor], torch.Tensor], state_dim: int, control_dim: int,
                 period: float, name: str | None = None, positional_dims: tuple[int, ...] | None = None,
                 simulation_substeps: int = 20, integration: TaylorIntegration | None = None) -> None:
        super().__init__(state_dim, control_dim, period, simulation_substeps, integration)
        if not callable(rhs):
            raise TypeError("rhs must be callable: rhs(x, u) -> x_dot")
        self._rhs = rhs
        self.name = name or getattr(rhs, "__name__", "plant")
        if positional_dims is not None:
            self.positional_dims = tuple(positional_dims)
        elif state_dim < 2:
            self.positional_dims = (0,)

    def rhs(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        return self._rhs(x, u)
