"""The ARCH-COMP plants: each rhs against an independent numpy transcription of its benchmark dynamics file.

The transcriptions below follow ``benchmarks/arch-comp/<dir>/dynamics*.m`` line by line (matrix products where the
file uses them), so a slip in the torch version shows up as a mismatch. Where the preset departs from the file on
purpose (QUAD, the TORA and unicycle output offsets, the unicycle disturbance), the test states the departure.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

import reachopt as ro
from reachopt.systems import PRESETS
from reachopt.systems import arch_comp as ac

GEN = torch.Generator().manual_seed(5)


def _xu(n: int, m: int, batch: int = 64, scale: float = 1.0) -> tuple[torch.Tensor, torch.Tensor]:
    x = (torch.rand(batch, n, generator=GEN, dtype=torch.float64) - 0.5) * 2 * scale
    u = (torch.rand(batch, m, generator=GEN, dtype=torch.float64) - 0.5) * 2 * scale
    return x, u


def _rows(fn, x: torch.Tensor, u: torch.Tensor) -> np.ndarray:
    return np.stack([fn(xi, ui) for xi, ui in zip(x.numpy(), u.numpy(), strict=True)])


def _airplane_m(s, a):
    """``Airplane/dynamics.m`` with its rotation matrices."""
    u, v, w, phi, th, psi, r, p, q = s[3:12]
    t_psi = np.array([[np.cos(psi), -np.sin(psi), 0], [np.sin(psi), np.cos(psi), 0], [0, 0, 1]])
    t_th = np.array([[np.cos(th), 0, np.sin(th)], [0, 1, 0], [-np.sin(th), 0, np.cos(th)]])
    t_phi = np.array([[1, 0, 0], [0, np.cos(phi), -np.sin(phi)], [0, np.sin(phi), np.cos(phi)]])
    mat_2 = np.array([[np.cos(th), np.sin(th) * np.sin(phi), np.sin(th) * np.cos(phi)],
                      [0, np.cos(th) * np.cos(phi), -np.cos(th) * np.sin(phi)],
                      [0, np.sin(phi), np.cos(phi)]]) / np.cos(th)
    pos = t_psi @ t_th @ t_phi @ np.array([u, v, w])
    ang = mat_2 @ np.array([p, q, r])
    du = -np.sin(th) + a[0] - q * w + r * v
    dv = np.cos(th) * np.sin(phi) + a[1] - r * u + p * w
    dw = np.cos(th) * np.cos(phi) + a[2] - p * v + q * u
    return np.array([*pos, du, dv, dw, *ang, a[5], a[3], a[4]])


def _double_pendulum_m(x, t):
    """The closed form of ``Double_Pendulum/dynamics_dp.m`` (m = L = 0.5, g = 1, c = 0)."""
    th1, th2, u1, u2 = x
    s, c = np.sin(th1 - th2), np.cos(th1 - th2)
    inner = s * u1**2 + 8 * t[1] + 2 * np.sin(th2) - c * (-(s * u2**2) / 2 + 4 * t[0] + 2 * np.sin(th1))
    dx3 = 4 * t[0] + 2 * np.sin(th1) - (u2**2 * s) / 2 + (c * inner) / (2 * (c**2 / 2 - 1))
    dx4 = -inner / (c**2 / 2 - 1)
    return np.array([u1, u2, dx3, dx4])


def _attitude_m(x, u):
    s = x[3] ** 2 + x[4] ** 2 + x[5] ** 2
    return np.array([0.25 * (u[0] + x[1] * x[2]), 0.5 * (u[1] - 3 * x[0] * x[2]), u[2] + 2 * x[0] * x[1],
                     0.5 * (x[1] * (s - x[5]) + x[2] * (s + x[4]) + x[0] * (s + 1)),
                     0.5 * (x[0] * (s + x[5]) + x[2] * (s - x[3]) + x[1] * (s + 1)),
                     0.5 * (x[0] * (s - x[4]) + x[1] * (s + x[3]) + x[2] * (s + 1))])


def _quad_beard(x, u):
    """Beard's quadrotor (the ARCH'22 benchmark text; CORA's and JuliaReach's models agree on it when x12 = 0)."""
    g, m, jx, jy, jz = 9.81, 1.4, 0.054, 0.054, 0.104
    x4, x5, x6, x7, x8, x9, x10, x11, x12 = x[3:]
    c, s = np.cos, np.sin
    return np.array([
        c(x8) * c(x9) * x4 + (s(x7) * s(x8) * c(x9) - c(x7) * s(x9)) * x5
        + (c(x7) * s(x8) * c(x9) + s(x7) * s(x9)) * x6,
        c(x8) * s(x9) * x4 + (s(x7) * s(x8) * s(x9) + c(x7) * c(x9)) * x5
        + (c(x7) * s(x8) * s(x9) - s(x7) * c(x9)) * x6,
        s(x8) * x4 - s(x7) * c(x8) * x5 - c(x7) * c(x8) * x6,
        x12 * x5 - x11 * x6 - g * s(x8), x10 * x6 - x12 * x4 + g * c(x8) * s(x7),
        x11 * x4 - x10 * x5 + g * c(x8) * c(x7) - g - u[0] / m,
        x10 + s(x7) * np.tan(x8) * x11 + c(x7) * np.tan(x8) * x12, c(x7) * x11 - s(x7) * x12,
        s(x7) / c(x8) * x11 + c(x7) / c(x8) * x12,
        (jy - jz) / jx * x11 * x12 + u[1] / jx, (jz - jx) / jy * x10 * x12 + u[2] / jy, (jx - jy) / jz * x10 * x11])


CASES = {
    "arch-acc": lambda x, u: np.array([x[1], x[2], -2 * x[2] + 2 * -2 - 1e-4 * x[1] ** 2,
                                       x[4], x[5], -2 * x[5] + 2 * u[0] - 1e-4 * x[4] ** 2]),
    # dynamics9.m has x4' = u - 10: the offset is the controller's output map here
    "arch-tora": lambda x, u: np.array([x[1], -x[0] + 0.1 * np.sin(x[2]), x[3], u[0]]),
    # dynamics10.m has x3' = u2 - 20, x4' = u1 - 20 and no w: offsets in the controller, w from the specification
    "arch-unicycle": lambda x, u: np.array([x[3] * np.cos(x[2]), x[3] * np.sin(x[2]), u[1], u[0] + x[4], 0.0]),
    "arch-single-pendulum": lambda x, u: np.array([x[1], 1 / 0.5 * np.sin(x[0]) + u[0] / (0.5 * 0.5**2)]),
    "arch-double-pendulum": _double_pendulum_m,
    "arch-airplane": _airplane_m,
    "arch-attitude-control": _attitude_m,
    "arch-quad": _quad_beard,
    "arch-docking": lambda x, f: np.array([x[2], x[3], 2 * 0.001027 * x[3] + 3 * 0.001027**2 * x[0] + f[0] / 12,
                                           -2 * 0.001027 * x[2] + f[1] / 12]),
    "arch-cartpole": lambda x, f: np.array([x[1], 2 * f[0], x[3], (0.08 * 0.41 * (9.8 * np.sin(x[2])
                                            - 2 * f[0] * np.cos(x[2])) - 0.0021 * x[3]) / 0.0105]),
    "arch-nav": lambda x, u: np.array([x[2] * np.cos(x[3]), x[2] * np.sin(x[3]), u[0], u[1]]),
}


@pytest.mark.parametrize("name", sorted(CASES))
def test_rhs_matches_the_dynamics_file(name: str) -> None:
    plant = PRESETS[name]()
    assert isinstance(plant, ro.systems.ODESystem)
    x, u = _xu(plant.state_dim, plant.control_dim)
    got = plant.rhs(x, u).numpy()
    want = _rows(CASES[name], x, u)
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12)


def test_every_arch_plant_is_registered_with_a_test() -> None:
    registered = {n for n, c in PRESETS.items() if c.__module__ == ac.__name__}
    assert registered == set(CASES)
    for name in registered:
        plant = PRESETS[name]()
        assert len(plant.state_names) == plant.state_dim and plant.period > 0


def test_quad_departs_from_the_dynamics_file_only_where_it_looks_wrong() -> None:
    """QUAD/dynamics.m, as written, differs in x2', x4', x5' (and x9' when x12 != 0)."""
    def quad_m(x, u):  # the file's rows 2, 4, 5 as written
        c, s, g = np.cos, np.sin, 9.81
        x4, x5, x6, x7, x8, x9, x10, x11, x12 = x[3:]
        return np.array([
            c(x8) * s(x9) * x4 + (s(x7) * s(x8) * s(x9) - c(x7) * c(x9)) * x5
            + (c(x7) * s(x8) * s(x9) + s(x7) * c(x9)) * x6,
            x12 * x5 * x11 * x6 - g * s(x8), x10 * x6 - x11 * x6 - g * s(x8)])

    plant = ac.Quadrotor()
    x, u = _xu(12, 3)
    ours = plant.rhs(x, u).numpy()[:, [1, 3, 4]]
    file_rows = _rows(quad_m, x, u)
    for j in range(3):  # each of the three rows really differs from the file as written
        assert not np.allclose(ours[:, j], file_rows[:, j]), j
    x[:, 11] = 0  # x12 = 0: the yaw rate of the benchmark's X_0 (it stays 0)
    np.testing.assert_allclose(plant.rhs(x, u)[:, 8].numpy(), _rows(_quad_beard, x, u)[:, 8], rtol=1e-12)


def test_general_double_pendulum_keeps_its_parameters() -> None:
    """With other masses, lengths and friction the closed form still solves the two equations of motion."""
    plant = ac.DoublePendulum(mass=1.3, length=0.7, gravity=9.81, friction=0.2)
    x, u = _xu(4, 2)
    d = plant.rhs(x, u)
    th1, th2, w1, w2 = x.T
    a1, a2 = d[:, 2], d[:, 3]
    k, gl = 1 / (1.3 * 0.7**2), 9.81 / 0.7
    e1 = 2 * a1 + a2 * torch.cos(th2 - th1) - w2**2 * torch.sin(th2 - th1) - 2 * gl * torch.sin(th1) \
        + k * (0.2 * w1 - u[:, 0])
    e2 = a1 * torch.cos(th2 - th1) + a2 + w1**2 * torch.sin(th2 - th1) - gl * torch.sin(th2) + k * (0.2 * w2 - u[:, 1])
    assert float(e1.abs().max()) < 1e-10 and float(e2.abs().max()) < 1e-10


def test_simulation_step_integrates_the_rhs() -> None:
    """The RK4 step of an ARCH plant agrees with scipy's solve_ivp at tight tolerance (held control)."""
    from scipy.integrate import solve_ivp

    plant = ac.TORA(period=0.5)
    x, u = _xu(4, 1, batch=3)
    nxt = plant.double().step(x, u)
    for i in range(3):
        sol = solve_ivp(lambda _t, y, i=i: plant.rhs(torch.as_tensor(y).reshape(1, -1), u[i:i + 1])[0].numpy(),
                        (0, 0.5), x[i].numpy(), method="DOP853", rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(nxt[i].numpy(), sol.y[:, -1], atol=1e-7)
