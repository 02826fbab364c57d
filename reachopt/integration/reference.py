"""Reference trajectories of sampled-data loops by high-accuracy adaptive integration (scipy's ``solve_ivp``).

For checking bounds, not for bounding: the controller's output is computed at each sample time and held, and the
plant's ODE is integrated over each period by an adaptive Runge-Kutta method of order 8 (``DOP853``) at a tight
tolerance, for all trajectories at once (one ODE of dimension ``N n``). scipy is imported on first use.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from ..systems.base import ODESystem

__all__ = ["ReferenceTrajectories", "reference_trajectories"]


@dataclass
class ReferenceTrajectories:
    """Trajectories of a sampled-data loop.

    Attributes:
        samples: states at the sample times ``k h``, ``[K + 1, N, n]``.
        dense: states at ``points`` equally spaced times per period (ends included), ``[K, points, N, n]``.
        times: the times of ``dense`` within a period, ``[points]`` (seconds from the period's start).
    """

    samples: torch.Tensor
    dense: torch.Tensor
    times: torch.Tensor


def reference_trajectories(loop, x0: torch.Tensor, horizon: int, points: int = 21, rtol: float = 1e-10,
                           atol: float = 1e-12) -> ReferenceTrajectories:
    """Integrate the loop from the states ``x0`` ``[N, n]`` for ``horizon`` periods (float64, no gradients)."""
    from scipy.integrate import solve_ivp

    system = loop.system
    if not isinstance(system, ODESystem):
        raise TypeError(f"{type(system).__name__} is not a continuous-time plant")
    x = x0.detach().to(torch.float64)
    n_traj, n = x.shape
    h = system.period
    t_eval = np.linspace(0.0, h, int(points))
    samples, dense = [x], []
    controller = loop.controller
    dtype = next((p.dtype for p in controller.parameters()), torch.float64)
    for _ in range(int(horizon)):
        with torch.no_grad():
            u = controller(x.to(dtype)).to(torch.float64)

        def f(t, y, u=u):
            with torch.no_grad():
                return system.rhs(torch.from_numpy(y).reshape(n_traj, n), u).reshape(-1).numpy()

        sol = solve_ivp(f, (0.0, h), x.reshape(-1).numpy(), method="DOP853", t_eval=t_eval, rtol=rtol, atol=atol)
        if not sol.success:
            raise RuntimeError(f"reference integration failed: {sol.message}")
        traj = torch.from_numpy(sol.y.T.copy()).reshape(len(t_eval), n_traj, n)
        dense.append(traj)
        x = traj[-1]
        samples.append(x)
    return ReferenceTrajectories(torch.stack(samples), torch.stack(dense) if dense else torch.empty(0, len(t_eval),
                                 n_traj, n, dtype=torch.float64), torch.from_numpy(t_eval))
