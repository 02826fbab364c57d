"""The controller a problem-file run trains: a fresh network between fixed scaling layers, or the problem's own.

A new controller is ``clamp(D_out * mlp(D_in (x - c)) + u_c)``: ``c`` and ``D_in`` centre and scale the states the
loop visits, ``u_c`` and ``D_out`` the controls it applies (both measured by simulating the problem's own controller
from samples of ``X_0``, or, without one, taken from ``X_0`` and the property's boxes and from ``output_limits``),
so the network works on numbers of order one whatever the plant's units. The scaling layers are plain
``nn.Linear`` layers with frozen weights: verification captures them like any layer, and
[export_onnx][reachopt.io.onnx_export.export_onnx] folds them into the exported network.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

import torch
from torch import nn

from ...errors import ConfigError
from ...policies.layers import Clamp
from ...policies.networks import MLP
from ..arch_comp.instance import AbstractInstance
from .checks import corners, with_controller
from .settings import TrainTable

__all__ = ["Reference", "aggregate", "imitate", "new_policy", "reference", "repair_policy"]


@dataclass
class Reference:
    """States and controls of the problem's own loop (or of ``X_0`` alone without a controller).

    Attributes:
        states: ``[N, n]`` states at the sample times of simulated trajectories from samples of ``X_0``.
        controls: ``[N, m]`` the problem's controller at those states (``None`` without one).
    """

    states: torch.Tensor
    controls: torch.Tensor | None


def reference(instance: AbstractInstance, samples: int, seed: int = 0) -> Reference:
    """Simulate the problem's controller from ``samples`` uniform starts in ``X_0`` (corners and centre included)."""
    box = instance.initial
    n = box.dim
    gen = torch.Generator().manual_seed(int(seed))
    lo, hi = box.lower.to(torch.float64), box.upper.to(torch.float64)
    r = torch.cat([torch.rand(samples, n, generator=gen, dtype=torch.float64),
                   torch.full((1, n), 0.5, dtype=torch.float64)])
    x0 = torch.cat([lo + r * (hi - lo), corners(instance, 64)])
    if not instance.has_controller:
        return Reference(x0, None)
    return _visited(instance, instance.controller, x0)


def _visited(loop: AbstractInstance, label: nn.Module, starts: torch.Tensor) -> Reference:
    """The states ``loop`` visits at the sample times from ``starts``, with ``label``'s controls there (rows where
    either is not finite dropped)."""
    with torch.no_grad():
        states = loop.simulate(starts).samples[:-1].reshape(-1, starts.shape[1])
        controls = label(states)
    keep = torch.isfinite(states).all(-1) & torch.isfinite(controls).all(-1)
    return Reference(states[keep], controls[keep])


def _scale(values: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    lo, hi = values.amin(0), values.amax(0)
    centre, half = (lo + hi) / 2, (hi - lo) / 2
    return centre, torch.where(half > 1e-6, half, torch.ones_like(half))


def _state_scale(instance: AbstractInstance, ref: Reference) -> tuple[torch.Tensor, torch.Tensor]:
    """Centre and half-range of the states: the reference states, with the property's finite boxes too."""
    pts = [ref.states]
    for clause in instance.prop.clauses:
        if clause.kind != "constraint":
            for bound in (clause.lower, clause.upper):
                p = ref.states.mean(0).clone()
                v = torch.tensor(bound, dtype=torch.float64)
                ok = torch.isfinite(v)
                p[list(clause.dims)] = torch.where(ok, v, p[list(clause.dims)])
                pts.append(p.reshape(1, -1))
    return _scale(torch.cat(pts))


def _limits(table: TrainTable, m: int) -> tuple[torch.Tensor, torch.Tensor] | None:
    if table.output_limits is None:
        return None
    lo, hi = ([float(v)] * m if not isinstance(v, list) else [float(x) for x in v] for v in table.output_limits)
    if len(lo) != m:
        raise ConfigError(f"[train] output_limits give {len(lo)} values per side; the plant takes {m} controls")
    return torch.tensor(lo, dtype=torch.float64), torch.tensor(hi, dtype=torch.float64)


def _fixed_linear(weight: torch.Tensor, bias: torch.Tensor) -> nn.Linear:
    layer = nn.Linear(weight.shape[1], weight.shape[0], dtype=torch.float64)
    with torch.no_grad():
        layer.weight.copy_(weight)
        layer.bias.copy_(bias)
    layer.requires_grad_(False)
    return layer


def new_policy(instance: AbstractInstance, table: TrainTable, ref: Reference, seed: int) -> nn.Sequential:
    """``[scale in, MLP, scale out, (clamp)]`` in float64 (module docstring); the MLP is seeded."""
    n, m = instance.initial.dim, instance.plant.control_dim
    c, s = _state_scale(instance, ref)
    limits = _limits(table, m)
    if ref.controls is not None and ref.controls.shape[0]:
        uc, us = _scale(ref.controls)
    elif limits is not None and bool(torch.isfinite(limits[0]).all() and torch.isfinite(limits[1]).all()):
        uc, us = (limits[0] + limits[1]) / 2, torch.clamp((limits[1] - limits[0]) / 2, min=1e-6)
    else:
        uc, us = torch.zeros(m, dtype=torch.float64), torch.ones(m, dtype=torch.float64)
    gen = torch.Generator().manual_seed(int(seed))
    mlp = MLP(n, table.hidden, m, activation=table.activation, init="glorot", generator=gen).double()
    layers: list[nn.Module] = [_fixed_linear(torch.diag(1 / s), -c / s), mlp, _fixed_linear(torch.diag(us), uc)]
    if limits is not None:
        layers.append(Clamp(limits[0], limits[1]).double())
    return nn.Sequential(*layers)


def repair_policy(instance: AbstractInstance) -> nn.Sequential:
    """A trainable float64 copy of the problem's own controller (its input and output maps stay fixed)."""
    policy = copy.deepcopy(instance.controller).double()
    for p in policy.parameters():
        p.requires_grad_(False)
    inner = list(policy.children())
    nets = [c for c in inner if not isinstance(c, nn.Linear)] or inner
    for module in nets:
        for p in module.parameters():
            p.requires_grad_(True)
    return policy


def imitate(policy: nn.Module, ref: Reference, steps: int, lr: float = 1e-2) -> float:
    """Fit ``policy`` to the reference controls (mean squared error in the controls' scale, Adam, full batch);
    returns the final relative RMS error (``nan`` without reference controls or steps)."""
    if ref.controls is None or not steps or not ref.controls.shape[0]:
        return float("nan")
    _, us = _scale(ref.controls)
    params = [p for p in policy.parameters() if p.requires_grad]
    opt = torch.optim.Adam(params, lr=lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, steps)
    loss = torch.zeros(())
    for _ in range(steps):
        opt.zero_grad(set_to_none=True)
        loss = (((policy(ref.states) - ref.controls) / us) ** 2).mean()
        loss.backward()
        opt.step()
        sched.step()
    return float(loss.detach().sqrt())


def aggregate(ref: Reference, instance: AbstractInstance, policy: nn.Module, starts: torch.Tensor) -> Reference:
    """``ref`` with the states the loop of ``policy`` visits from ``starts`` (``[S, n]``), labelled with the problem's
    controller: one round of dataset aggregation (DAgger, Ross et al. 2011), so that a new imitation also learns what
    the problem's controller does where the imitating one drifts to."""
    more = _visited(with_controller(instance, policy), instance.controller, starts)
    return Reference(torch.cat([ref.states, more.states]), torch.cat([ref.controls, more.controls]))
