"""Preset systems of the paper and of the reachability literature.

Each preset writes its equations once in torch (``step``); parameters are constructor arguments with
the paper's values as defaults.
"""

from __future__ import annotations

import math

import torch

from .base import System

__all__ = ["CruiseControl", "DoubleIntegrator", "Pendulum", "Quadrotor6D", "Unicycle", "VanDerPol"]


def _limits(limits: tuple[float, float] | None) -> tuple[float, float] | None:
    if limits is None:
        return None
    lo, hi = float(limits[0]), float(limits[1])
    if not lo < hi:
        raise ValueError(f"control limits need lower < upper, got {limits}")
    return lo, hi


def _cos_sign(lo: torch.Tensor, hi: torch.Tensor) -> torch.Tensor:
    """``+1`` / ``-1`` where ``cos`` is ``>= 0`` / ``<= 0`` on all of ``[lo, hi]``, else ``0`` (integer tensor)."""
    k = torch.round(lo / (2 * math.pi))
    lo_n, hi_n = lo - 2 * math.pi * k, hi - 2 * math.pi * k  # lo_n in [-pi, pi]
    half = math.pi / 2
    pos = (lo_n >= -half) & (hi_n <= half)
    neg = ((lo_n >= half) & (hi_n <= 3 * half)) | ((lo_n >= -3 * half) & (hi_n <= -half))
    return pos.long() - neg.long()


def _clip(u: torch.Tensor, limits: tuple[float, float] | None) -> torch.Tensor:
    return u if limits is None else torch.clamp(u, limits[0], limits[1])


class Unicycle(System):
    """Kinematic unicycle, state ``(p_x, p_y, theta)``, control ``(v, omega)``::

        p_x+   = p_x + dt * v * cos(theta)
        p_y+   = p_y + dt * v * sin(theta)
        theta+ = theta + dt * omega

    The paper uses ``dt = 1`` (its equations carry no time step). The authors' notebook uses
    ``dt = 0.1`` with ``v`` clipped to ``[-7, 7]`` and ``omega`` to ``[-pi, pi]``: see
    [`notebook`][reachopt.systems.presets.Unicycle.notebook].
    """

    state_names = ("p_x", "p_y", "theta")
    positional_dims = (0, 1)

    def __init__(self, dt: float = 1.0, v_limits: tuple[float, float] | None = None,
                 w_limits: tuple[float, float] | None = None) -> None:
        super().__init__(3, 2)
        self.dt = float(dt)
        self.v_limits = _limits(v_limits)
        self.w_limits = _limits(w_limits)

    @classmethod
    def notebook(cls) -> Unicycle:
        """The authors' notebook variant: ``dt = 0.1``, ``v in [-7, 7]``, ``omega in [-pi, pi]``."""
        return cls(dt=0.1, v_limits=(-7.0, 7.0), w_limits=(-math.pi, math.pi))

    def step(self, x, u):
        px, py, th = x[:, 0], x[:, 1], x[:, 2]
        v, w = _clip(u[:, 0], self.v_limits), _clip(u[:, 1], self.w_limits)
        dt = self.dt
        return torch.stack([px + dt * v * torch.cos(th), py + dt * v * torch.sin(th), th + dt * w], dim=1)

    def rest_input(self) -> tuple[float, ...] | None:
        """``(0, 0)``: standing still leaves the state unchanged (``None`` if a limit excludes 0)."""
        for lim in (self.v_limits, self.w_limits):
            if lim is not None and not lim[0] <= 0.0 <= lim[1]:
                return None
        return (0.0, 0.0)

    def rest_channels(self) -> dict[int, tuple[int, ...]]:
        """``v = 0`` leaves ``(p_x, p_y)`` unchanged, ``omega = 0`` leaves ``theta`` unchanged."""
        return {} if self.rest_input() is None else {0: (0, 1), 1: (2,)}

    def step_signs(self, lower: torch.Tensor, upper: torch.Tensor, control_signs: torch.Tensor) -> torch.Tensor | None:
        """Signs of the steps: ``dx ~ v cos(theta)``, ``dy ~ v sin(theta)``, ``dtheta ~ omega`` (``dt > 0``).

        The clips keep the signs of ``v`` and ``omega``: their limits contain 0 whenever a rest input exists.
        """
        if self.rest_input() is None:
            return None
        sv, sw = control_signs[:, 0], control_signs[:, 1]
        th_lo, th_hi = lower[:, 2], upper[:, 2]
        return torch.stack([sv * _cos_sign(th_lo, th_hi), sv * _cos_sign(th_lo - math.pi / 2, th_hi - math.pi / 2),
                            sw], dim=1)


class Quadrotor6D(System):
    """Point-mass quadrotor with drag and velocity coupling, state ``(p, v)`` in R^6, control ``a`` in R^3::

        p+   = p + dt * v
        v_i+ = v_i + dt * (a_i - cd * v_i * |v_i| - cc * v_j * v_k)      ((i, j, k) cyclic)

    ``dt = 0.4``, ``cd = 0.01`` (quadratic drag), ``cc = 0.005`` (coupling) as in the paper. The paper
    names these coefficients but our sources do not print its equations; the drag and coupling terms
    above are our reconstruction of that description. ``accel_limit`` clips ``a`` to ``[-l, l]`` (the
    authors' notebook uses 5).
    """

    state_names = ("x", "y", "z", "vx", "vy", "vz")
    positional_dims = (0, 1, 2)

    def __init__(self, dt: float = 0.4, cd: float = 0.01, cc: float = 0.005,
                 accel_limit: float | None = None) -> None:
        super().__init__(6, 3)
        self.dt, self.cd, self.cc = float(dt), float(cd), float(cc)
        self.accel_limit = None if accel_limit is None else float(accel_limit)
        if self.accel_limit is not None and self.accel_limit <= 0:
            raise ValueError(f"accel_limit must be positive, got {accel_limit}")

    def step(self, x, u):
        p, v = x[:, 0:3], x[:, 3:6]
        a = u if self.accel_limit is None else torch.clamp(u, -self.accel_limit, self.accel_limit)
        vx, vy, vz = v[:, 0], v[:, 1], v[:, 2]
        coupling = torch.stack([vy * vz, vz * vx, vx * vy], dim=1)
        dv = a - self.cd * v * torch.abs(v) - self.cc * coupling
        return torch.cat([p + self.dt * v, v + self.dt * dv], dim=1)


class DoubleIntegrator(System):
    """Discrete double integrator ``x+ = [[1, 1], [0, 1]] x + [0.5, 1]^T u``.

    ``control_limits`` clips ``u`` (the nfl_veripy setup uses ``(-1, 1)``).
    """

    state_names = ("position", "velocity")
    positional_dims = (0, 1)

    def __init__(self, control_limits: tuple[float, float] | None = None) -> None:
        super().__init__(2, 1)
        self.control_limits = _limits(control_limits)
        self.register_buffer("A", torch.tensor([[1.0, 1.0], [0.0, 1.0]]))
        self.register_buffer("B", torch.tensor([[0.5], [1.0]]))

    def step(self, x, u):
        u = _clip(u, self.control_limits)
        return x @ self.A.T + u @ self.B.T


class VanDerPol(System):
    """Forced Van der Pol oscillator, explicit Euler with step ``dt``::

        x1+ = x1 + dt * x2
        x2+ = x2 + dt * (mu * (1 - x1^2) * x2 - x1 + u)
    """

    state_names = ("x1", "x2")
    positional_dims = (0, 1)

    def __init__(self, dt: float = 0.1, mu: float = 1.0) -> None:
        super().__init__(2, 1)
        self.dt, self.mu = float(dt), float(mu)

    def step(self, x, u):
        x1, x2 = x[:, 0], x[:, 1]
        dx2 = self.mu * (1 - x1 * x1) * x2 - x1 + u[:, 0]
        return torch.stack([x1 + self.dt * x2, x2 + self.dt * dx2], dim=1)


class Pendulum(System):
    """Torque-controlled pendulum (theta = 0 upright), explicit Euler::

        theta+ = theta + dt * omega
        omega+ = omega + dt * (g / l * sin(theta) - b / (m l^2) * omega + u / (m l^2))
    """

    state_names = ("theta", "omega")
    positional_dims = (0, 1)

    def __init__(self, dt: float = 0.05, mass: float = 0.5, length: float = 0.5, gravity: float = 1.0,
                 damping: float = 0.0, torque_limits: tuple[float, float] | None = None) -> None:
        super().__init__(2, 1)
        self.dt, self.m, self.l, self.g, self.b = float(dt), float(mass), float(length), float(gravity), float(damping)
        self.torque_limits = _limits(torque_limits)

    def step(self, x, u):
        th, om = x[:, 0], x[:, 1]
        tau = _clip(u[:, 0], self.torque_limits)
        ml2 = self.m * self.l**2
        dom = self.g / self.l * torch.sin(th) - self.b / ml2 * om + tau / ml2
        return torch.stack([th + self.dt * om, om + self.dt * dom], dim=1)


class CruiseControl(System):
    """Adaptive cruise control, longitudinal model behind a lead car at constant speed ``v_lead``.

    State ``(D, v)``: gap to the lead car [m] and ego speed [m/s]; control ``u``: commanded
    acceleration [m/s^2]. Rolling and aerodynamic resistance ``f0 + f1 v + f2 v^2`` (per unit mass)::

        D+ = D + dt * (v_lead - v)
        v+ = v + dt * (u - (f0 + f1 * v + f2 * v^2))

    This is the standard longitudinal model (Ames et al. 2014) with the resistance coefficients given
    per unit mass (defaults: 0.22 m/s^2 of resistance at 20 m/s). Wang et al. 2021 publish no
    parameters; ours are documented here and are constructor arguments.
    """

    state_names = ("gap", "speed")
    positional_dims = (0, 1)

    def __init__(self, dt: float = 0.1, v_lead: float = 20.0, f0: float = 0.1, f1: float = 0.003,
                 f2: float = 0.00015, accel_limits: tuple[float, float] | None = (-3.0, 3.0)) -> None:
        super().__init__(2, 1)
        self.dt, self.v_lead, self.f0, self.f1, self.f2 = float(dt), float(v_lead), float(f0), float(f1), float(f2)
        self.accel_limits = _limits(accel_limits)

    def step(self, x, u):
        gap, v = x[:, 0], x[:, 1]
        a = _clip(u[:, 0], self.accel_limits)
        resistance = self.f0 + self.f1 * v + self.f2 * v * v
        return torch.stack([gap + self.dt * (self.v_lead - v), v + self.dt * (a - resistance)], dim=1)
