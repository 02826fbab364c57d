"""Continuous-time counterparts of the paper's systems, under sample-and-hold control.

Each is an [ODESystem][reachopt.systems.base.ODESystem]: the equations are written once in torch as ``rhs``; the
controller's output is held over each period; reachable sets come from validated integration.
"""

from __future__ import annotations

import torch

from .base import ODESystem, TaylorIntegration

__all__ = ["UnicycleCT"]


class UnicycleCT(ODESystem):
    """The kinematic unicycle in continuous time, state ``(p_x, p_y, theta)``, held control ``(v, omega)``::

        p_x' = v cos(theta),   p_y' = v sin(theta),   theta' = omega

    The paper's [`Unicycle`][reachopt.systems.presets.Unicycle] is this plant's Euler step. Over a period the
    exact motion is an arc; the loop's bounds integrate it (default: order 4, one substep per 0.25 s period, the
    first-degree terms in the graph and the rest in the validated remainder: cheap enough for training).
    Control limits belong to the policy (e.g. ``MLP(..., output_limits=...)``).
    """

    state_names = ("p_x", "p_y", "theta")
    positional_dims = (0, 1)
    default_integration = TaylorIntegration(order=4, substeps=1, graph_degree=1)

    def __init__(self, period: float = 0.25, integration: TaylorIntegration | dict | None = None) -> None:
        super().__init__(3, 2, period, integration=integration)

    def rhs(self, x, u):
        th, v, w = x[:, 2], u[:, 0], u[:, 1]
        return torch.stack([v * torch.cos(th), v * torch.sin(th), w], dim=1)
