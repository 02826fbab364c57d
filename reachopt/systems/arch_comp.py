"""The continuous-time plants of the ARCH-COMP AINNCS benchmarks, written once in torch.

Each plant is an [ODESystem][reachopt.systems.base.ODESystem]: ``x' = rhs(x, u)`` on batches, sampled every
``period`` seconds with the controller's output held in between. The equations come from the benchmark
repository's ``dynamics*.m`` files (github.com/verivital/ARCH-COMP2025 at 77879ff); each docstring states them,
and says where we depart from the file and why. Offsets and scales that the files apply to a network's output
(``u = f(x) - 10`` for TORA, ``u = f(x) - 20`` for the unicycle, ``u = 11 f(x)`` for the heterogeneous TORA)
belong to the controller, not the plant: the problem files state them as output maps, so a plant here takes the
physical control.

Only plain torch operations appear (products, ``sin``, ``cos``, ``tanh``, division by constants or by state
expressions such as ``cos(theta)``), so the captured graph of a loop reads the same maths that simulation runs.
"""

from __future__ import annotations

import torch

from .base import ODESystem

__all__ = [
    "ACC",
    "NAV",
    "TORA",
    "Airplane",
    "AttitudeControl",
    "CartPole",
    "Docking",
    "DoublePendulum",
    "Quadrotor",
    "SinglePendulum",
    "UnicycleCar",
]


def _stack(*columns: torch.Tensor) -> torch.Tensor:
    return torch.stack(columns, dim=1)


class ACC(ODESystem):
    """Adaptive cruise control: a lead car braking at ``a_lead`` and an ego car driven by the controller::

        x1' = x2,  x2' = x3,  x3' = -2 x3 + 2 a_lead - mu x2^2        (lead: position, speed, internal state)
        x4' = x5,  x5' = x6,  x6' = -2 x6 + 2 u      - mu x5^2        (ego;  u = a_ego)

    ``a_lead = -2``, ``mu = 1e-4``, period 0.1 s, as in ``ACC/dynamicsACC.m`` (followed exactly).
    """

    state_names = ("x_lead", "v_lead", "g_lead", "x_ego", "v_ego", "g_ego")
    positional_dims = (0, 3)

    def __init__(self, period: float = 0.1, a_lead: float = -2.0, mu: float = 1e-4) -> None:
        super().__init__(6, 1, period)
        self.a_lead, self.mu = float(a_lead), float(mu)

    def rhs(self, x, u):
        v_l, g_l, v_e, g_e = x[:, 1], x[:, 2], x[:, 4], x[:, 5]
        return _stack(v_l, g_l, -2 * g_l + 2 * self.a_lead - self.mu * v_l * v_l,
                      v_e, g_e, -2 * g_e + 2 * u[:, 0] - self.mu * v_e * v_e)


class TORA(ODESystem):
    """Translational oscillator with a rotational actuator::

        x1' = x2,  x2' = -x1 + eps sin(x3),  x3' = x4,  x4' = u

    ``eps = 0.1``. ``Benchmark9-Tora/dynamics9.m`` writes ``x4' = u - 10`` (the offset of its network's ReLU
    output); here the offset is part of the controller, so one plant serves both TORA benchmarks
    (``Tora_Heterogeneous/dynamicsTora.m`` has ``x4' = u``). Period 1 s (remain) or 0.5 s (reach).
    """

    state_names = ("x1", "x2", "x3", "x4")

    def __init__(self, period: float = 1.0, eps: float = 0.1) -> None:
        super().__init__(4, 1, period)
        self.eps = float(eps)

    def rhs(self, x, u):
        return _stack(x[:, 1], -x[:, 0] + self.eps * torch.sin(x[:, 2]), x[:, 3], u[:, 0])


class UnicycleCar(ODESystem):
    """The ARCH-COMP unicycle (a car model), with its disturbance ``w`` as a fifth, constant state::

        x1' = x4 cos(x3),  x2' = x4 sin(x3),  x3' = u2,  x4' = u1 + w,  w' = 0

    The benchmark states ``w`` in ``[-1e-4, 1e-4]``; as an extra state coordinate with zero derivative its
    interval is part of ``X_0``. ``Benchmark10-Unicycle/dynamics10.m`` names ``w`` in its comments but leaves it
    out of the equations, and subtracts the network's output offset 20 inside the plant; we follow the
    benchmark's specification (``x4' = u1 + w``) and put the offset into the controller. Period 0.2 s.
    """

    state_names = ("x1", "x2", "x3", "x4", "w")

    def __init__(self, period: float = 0.2) -> None:
        super().__init__(5, 2, period)

    def rhs(self, x, u):
        th, v = x[:, 2], x[:, 3]
        return _stack(v * torch.cos(th), v * torch.sin(th), u[:, 1], u[:, 0] + x[:, 4], torch.zeros_like(v))


class SinglePendulum(ODESystem):
    """Torque-controlled pendulum (``theta = 0`` upright)::

        theta' = omega,  omega' = g / l sin(theta) + (u - c omega) / (m l^2)

    ``m = l = 0.5``, ``g = 1``, ``c = 0``, period 0.05 s, as in ``Single_Pendulum/dynamics_sp.m``; that file also
    integrates time as a third state, which the runner tracks itself.
    """

    state_names = ("theta", "omega")

    def __init__(self, period: float = 0.05, mass: float = 0.5, length: float = 0.5, gravity: float = 1.0,
                 friction: float = 0.0) -> None:
        super().__init__(2, 1, period)
        self.m, self.l, self.g, self.c = float(mass), float(length), float(gravity), float(friction)

    def rhs(self, x, u):
        th, om = x[:, 0], x[:, 1]
        ml2 = self.m * self.l**2
        return _stack(om, self.g / self.l * torch.sin(th) + (u[:, 0] - self.c * om) / ml2)


class DoublePendulum(ODESystem):
    """Double inverted pendulum, equal point masses ``m`` on massless links of length ``L``, torques ``T1, T2``.

    With ``d = theta2 - theta1``, ``C = cos(d)``, ``k = 1 / (m L^2)`` the equations of motion
    (``Double_Pendulum/double_pendulum_solver.m``)::

        2 a1 + C a2 = r1 = w2^2 sin(d) + 2 g / L sin(theta1) + k (T1 - c w1)
        C a1 + a2   = r2 = -w1^2 sin(d) + g / L sin(theta2) + k (T2 - c w2)

    are solved for the angular accelerations: ``a1 = (r1 - C r2) / (2 - C^2)``, ``a2 = (2 r2 - C r1) / (2 - C^2)``.
    State ``(theta1, theta2, w1, w2)``. With the defaults ``m = L = 0.5``, ``g = 1``, ``c = 0`` this is exactly
    the closed form of ``dynamics_dp.m`` (checked in the tests); the general form keeps the parameters.
    """

    state_names = ("theta1", "theta2", "omega1", "omega2")

    def __init__(self, period: float = 0.05, mass: float = 0.5, length: float = 0.5, gravity: float = 1.0,
                 friction: float = 0.0) -> None:
        super().__init__(4, 2, period)
        self.m, self.L, self.g, self.c = float(mass), float(length), float(gravity), float(friction)

    def rhs(self, x, u):
        th1, th2, w1, w2 = x[:, 0], x[:, 1], x[:, 2], x[:, 3]
        d = th2 - th1
        cd, sd = torch.cos(d), torch.sin(d)
        k, gl = 1.0 / (self.m * self.L**2), self.g / self.L
        r1 = w2 * w2 * sd + 2 * gl * torch.sin(th1) + k * (u[:, 0] - self.c * w1)
        r2 = -(w1 * w1) * sd + gl * torch.sin(th2) + k * (u[:, 1] - self.c * w2)
        det = 2 - cd * cd
        return _stack(w1, w2, (r1 - cd * r2) / det, (2 * r2 - cd * r1) / det)


class Airplane(ODESystem):
    """Rigid airplane, 12 states ``(s_x, s_y, s_z, v_x, v_y, v_z, phi, theta, psi, r, p, q)``, 6 controls
    ``(F_x, F_y, F_z, M_x, M_y, M_z)``, ``m = 1``, unit inertias, ``g = 1`` (``Airplane/dynamics.m``)::

        s' = R_psi R_theta R_phi v                                          (body to inertial velocity)
        (phi', theta', psi') = (p + tan(theta) (sin(phi) q + cos(phi) r),
                                cos(phi) q - sin(phi) r,
                                (sin(phi) q + cos(phi) r) / cos(theta))
        v_x' = -g sin(theta) + F_x - q v_z + r v_y
        v_y' =  g cos(theta) sin(phi) + F_y - r v_x + p v_z
        v_z' =  g cos(theta) cos(phi) + F_z - p v_y + q v_x
        r' = M_z,  p' = M_x,  q' = M_y

    Followed exactly, including the file's state order (``r`` is x10, ``p`` x11, ``q`` x12). JuliaReach's model
    has ``cos(theta)`` where the file (and the standard Euler kinematics) have ``cos(phi)`` in ``theta'``; we
    follow the file.
    """

    state_names = ("s_x", "s_y", "s_z", "v_x", "v_y", "v_z", "phi", "theta", "psi", "r", "p", "q")

    def __init__(self, period: float = 0.1, gravity: float = 1.0, mass: float = 1.0) -> None:
        super().__init__(12, 6, period)
        self.g, self.mass = float(gravity), float(mass)

    def rhs(self, x, u):
        vx, vy, vz, phi, th, psi, r, p, q = (x[:, i] for i in range(3, 12))
        cf, sf, ct, st, cp, sp = (torch.cos(phi), torch.sin(phi), torch.cos(th), torch.sin(th), torch.cos(psi),
                                  torch.sin(psi))
        # R_theta R_phi v, then R_psi
        a1 = ct * vx + st * (sf * vy + cf * vz)
        a2 = cf * vy - sf * vz
        a3 = -st * vx + ct * (sf * vy + cf * vz)
        turn = sf * q + cf * r
        g, m = self.g, self.mass
        return _stack(cp * a1 - sp * a2, sp * a1 + cp * a2, a3,
                      -g * st + u[:, 0] / m - q * vz + r * vy,
                      g * ct * sf + u[:, 1] / m - r * vx + p * vz,
                      g * ct * cf + u[:, 2] / m - p * vy + q * vx,
                      p + st * turn / ct, cf * q - sf * r, turn / ct,
                      u[:, 5], u[:, 3], u[:, 4])


class AttitudeControl(ODESystem):
    """Rigid-body attitude control: angular velocity ``w = (x1, x2, x3)`` and Rodrigues parameters
    ``(x4, x5, x6)``, torques ``u`` (``Attitude-Control/dynamics.m``, followed exactly)::

        x1' = 0.25 (u1 + x2 x3),  x2' = 0.5 (u2 - 3 x1 x3),  x3' = u3 + 2 x1 x2
        x4' = 0.5 (x2 (S - x6) + x3 (S + x5) + x1 (S + 1))
        x5' = 0.5 (x1 (S + x6) + x3 (S - x4) + x2 (S + 1))
        x6' = 0.5 (x1 (S - x5) + x2 (S + x4) + x3 (S + 1))

    with ``S = x4^2 + x5^2 + x6^2``. Period 0.1 s.
    """

    state_names = ("w1", "w2", "w3", "psi1", "psi2", "psi3")

    def __init__(self, period: float = 0.1) -> None:
        super().__init__(6, 3, period)

    def rhs(self, x, u):
        x1, x2, x3, x4, x5, x6 = (x[:, i] for i in range(6))
        s = x4 * x4 + x5 * x5 + x6 * x6
        return _stack(0.25 * (u[:, 0] + x2 * x3), 0.5 * (u[:, 1] - 3 * x1 * x3), u[:, 2] + 2 * x1 * x2,
                      0.5 * (x2 * (s - x6) + x3 * (s + x5) + x1 * (s + 1)),
                      0.5 * (x1 * (s + x6) + x3 * (s - x4) + x2 * (s + 1)),
                      0.5 * (x1 * (s - x5) + x2 * (s + x4) + x3 * (s + 1)))


class Quadrotor(ODESystem):
    """Quadrotor (Beard 2008), 12 states: position ``(x1, x2, x3)`` (north, east, altitude), body velocity
    ``(x4, x5, x6)``, roll/pitch/yaw ``(x7, x8, x9)``, body rates ``(x10, x11, x12)``; controls: thrust ``u1``
    and torques ``u2, u3``. With ``c_i = cos(x_i)``, ``s_i = sin(x_i)``::

        x1' = c8 c9 x4 + (s7 s8 c9 - c7 s9) x5 + (c7 s8 c9 + s7 s9) x6
        x2' = c8 s9 x4 + (s7 s8 s9 + c7 c9) x5 + (c7 s8 s9 - s7 c9) x6
        x3' = s8 x4 - s7 c8 x5 - c7 c8 x6
        x4' = x12 x5 - x11 x6 - g s8
        x5' = x10 x6 - x12 x4 + g c8 s7
        x6' = x11 x4 - x10 x5 + g c8 c7 - g - u1 / m
        x7' = x10 + (s7 x11 + c7 x12) s8 / c8,  x8' = c7 x11 - s7 x12,  x9' = (s7 x11 + c7 x12) / c8
        x10' = (Jy - Jz) / Jx x11 x12 + u2 / Jx,  x11' = (Jz - Jx) / Jy x10 x12 + u3 / Jy
        x12' = (Jx - Jy) / Jz x10 x11 + tau_psi / Jz

    ``g = 9.81``, ``m = 1.4``, ``Jx = Jy = 0.054``, ``Jz = 0.104``, ``tau_psi = 0``, period 0.1 s.
    ``QUAD/dynamics.m`` looks wrong in four places, and we follow Beard's model (as the ARCH'22 benchmark text,
    CORA and JuliaReach do): its ``x4'`` reads ``x12*x5 * x11*x6`` (a product where a difference belongs), its
    ``x5'`` repeats ``- x11 x6 - g sin(x8)`` from ``x4'``, and its ``x2'`` and ``x9'`` carry flipped signs. With
    ``Jx = Jy`` and ``tau_psi = 0`` the yaw rate ``x12`` stays 0 from the benchmark's ``X_0``, so the ``x9'``
    and ``x8'`` variants that tools use do not matter there.
    """

    state_names = tuple(f"x{i}" for i in range(1, 13))
    positional_dims = (0, 1, 2)

    def __init__(self, period: float = 0.1, gravity: float = 9.81, mass: float = 1.4, jx: float = 0.054,
                 jy: float = 0.054, jz: float = 0.104, tau_psi: float = 0.0) -> None:
        super().__init__(12, 3, period)
        self.g, self.m, self.jx, self.jy, self.jz, self.tau = (float(v) for v in (gravity, mass, jx, jy, jz, tau_psi))

    def rhs(self, x, u):
        x4, x5, x6, x7, x8, x9, x10, x11, x12 = (x[:, i] for i in range(3, 12))
        c7, s7, c8, s8 = torch.cos(x7), torch.sin(x7), torch.cos(x8), torch.sin(x8)
        c9, s9 = torch.cos(x9), torch.sin(x9)
        g, m, jx, jy, jz = self.g, self.m, self.jx, self.jy, self.jz
        turn = s7 * x11 + c7 * x12
        return _stack(c8 * c9 * x4 + (s7 * s8 * c9 - c7 * s9) * x5 + (c7 * s8 * c9 + s7 * s9) * x6,
                      c8 * s9 * x4 + (s7 * s8 * s9 + c7 * c9) * x5 + (c7 * s8 * s9 - s7 * c9) * x6,
                      s8 * x4 - s7 * c8 * x5 - c7 * c8 * x6,
                      x12 * x5 - x11 * x6 - g * s8,
                      x10 * x6 - x12 * x4 + g * c8 * s7,
                      x11 * x4 - x10 * x5 + g * c8 * c7 - g - u[:, 0] / m,
                      x10 + turn * s8 / c8, c7 * x11 - s7 * x12, turn / c8,
                      (jy - jz) / jx * x11 * x12 + u[:, 1] / jx,
                      (jz - jx) / jy * x10 * x12 + u[:, 2] / jy,
                      (jx - jy) / jz * x10 * x11 + self.tau / jz)


class Docking(ODESystem):
    """Spacecraft docking in Hill's frame (Clohessy-Wiltshire), state ``(x, y, x', y')``, thrusts ``(F_x, F_y)``::

        x'' = 2 n y' + 3 n^2 x + F_x / m,   y'' = -2 n x' + F_y / m

    ``m = 12``, ``n = 0.001027``, period 1 s (``Docking/dynamics.m``, followed exactly). The network's pre- and
    post-processing linear maps are layers of the shipped network file.
    """

    state_names = ("x", "y", "vx", "vy")

    def __init__(self, period: float = 1.0, mass: float = 12.0, mean_motion: float = 0.001027) -> None:
        super().__init__(4, 2, period)
        self.mass, self.n = float(mass), float(mean_motion)

    def rhs(self, x, u):
        n, m = self.n, self.mass
        return _stack(x[:, 2], x[:, 3], 2 * n * x[:, 3] + 3 * n * n * x[:, 0] + u[:, 0] / m,
                      -2 * n * x[:, 2] + u[:, 1] / m)


class CartPole(ODESystem):
    """Cart-pole balancing (``CartPole/dynamics.m``, followed exactly), state ``(x, x', theta, theta')``, force
    ``f``::

        x1' = x2,  x2' = 2 f,  x3' = x4,  x4' = (0.08 * 0.41 (9.8 sin(x3) - 2 f cos(x3)) - 0.0021 x4) / 0.0105

    Period 0.02 s.
    """

    state_names = ("x", "v", "theta", "omega")

    def __init__(self, period: float = 0.02) -> None:
        super().__init__(4, 1, period)

    def rhs(self, x, u):
        f, th = u[:, 0], x[:, 2]
        dom = (0.08 * 0.41 * (9.8 * torch.sin(th) - 2 * f * torch.cos(th)) - 0.0021 * x[:, 3]) / 0.0105
        return _stack(x[:, 1], 2 * f, x[:, 3], dom)


class NAV(ODESystem):
    """Point robot navigating to a goal around an obstacle (``NAV/dynamics.m``, followed exactly)::

        x1' = x3 cos(x4),  x2' = x3 sin(x4),  x3' = u1,  x4' = u2

    Period 0.2 s.
    """

    state_names = ("x1", "x2", "v", "heading")

    def __init__(self, period: float = 0.2) -> None:
        super().__init__(4, 2, period)

    def rhs(self, x, u):
        v, th = x[:, 2], x[:, 3]
        return _stack(v * torch.cos(th), v * torch.sin(th), u[:, 0], u[:, 1])
