"""The [`Experiment`][reachopt.training.experiments.base.Experiment] record: everything a training run needs, as plain
(JSON-ready) data."""

from __future__ import annotations

import copy
from dataclasses import asdict, dataclass, field
from typing import Any

import torch

from ...errors import ConfigError
from ...graph.closed_loop import ClosedLoop
from ...policies.networks import MLP, Affine
from ...sets import Box
from ...specs import Invariance, ReachAvoid, spec_from_dict
from ...systems import PRESETS
from ..losses import Objective, check_loss_config

__all__ = ["Experiment", "TrainSettings"]


@dataclass
class TrainSettings:
    """Optimiser and loop settings of Algorithm 1.

    Attributes:
        epochs: number of epochs.
        lr: Adam learning rate.
        grad_clip: max gradient norm (``None``: no clipping).
        lr_milestones, lr_factors: multiply the learning rate by ``lr_factors[i]`` (cumulative from the
            initial value) from epoch ``lr_milestones[i]`` on.
        patience: stop after this many epochs without a loss improvement of ``min_delta`` (``None``: never).
        min_delta: improvement that resets the patience counter.
        check_every: evaluate the spec on the training boxes every this many epochs (0: never).
        stop_when_certified: stop at the first check where the training boxes satisfy the spec.
        checkpoint_every: write the checkpoint every this many epochs (and always at the end).
        partition: cells per dimension of ``X_0`` trained together (``None``: one box).
        fast: bound the tube with the fast CROWN path (planned steps outside autograd, the gradient of the
            whole tube at once; the same bounds and gradients as the reference, see
            [`reachopt.bounds.fast`][reachopt.bounds.fast]). ``False`` trains with the reference
            [`crown_bounds`][reachopt.bounds.crown.crown_bounds] under autograd (and never compiles).
            Continuous-time plants and ``unroll > 1`` bound step by step (their enclosures and unrolled chains
            are not planned).
        compile: run the fast path's steps through compiled kernels (a one-off compile of under a minute, kept
            in an on-disk cache that later runs load in seconds; then several times faster per epoch);
            ``None`` compiles for runs of 2000 epochs or more (when ``fast``).
        unroll: bound each ``R_t`` over the ``unroll``-step unrolled loop from ``R_{t-unroll}``
            ([reachopt.bounds.unrolled][]); ``1`` is the paper's one-step CROWN. Unrolled bounds run eager
            (``compile`` applies to one-step bounds only).
    """

    epochs: int = 1000
    lr: float = 1e-3
    grad_clip: float | None = None
    lr_milestones: tuple[int, ...] = ()
    lr_factors: tuple[float, ...] = ()
    patience: int | None = None
    min_delta: float = 0.0
    check_every: int = 0
    stop_when_certified: bool = False
    checkpoint_every: int = 100
    partition: int | tuple[int, ...] | None = None
    fast: bool = True
    compile: bool | None = None
    unroll: int = 1

    def __post_init__(self) -> None:
        if self.compile and not self.fast:
            raise ConfigError("compile=True runs the fast CROWN path's kernels: it needs fast=True")
        if self.compile and self.unroll != 1:
            raise ConfigError(f"compile=True compiles one-step bounds; unroll={self.unroll} runs eager (drop compile)")

    def use_compile(self) -> bool:
        """Whether this run compiles its one-step bounds (see ``compile``; never with ``unroll > 1``)."""
        if not self.fast or self.unroll != 1:
            return False
        return self.compile if self.compile is not None else self.epochs >= 2000

    def lr_at(self, epoch: int) -> float:
        """Learning rate used in ``epoch`` (step schedule)."""
        factor = 1.0
        for m, f in zip(self.lr_milestones, self.lr_factors, strict=True):
            if epoch >= m:
                factor = f
        return self.lr * factor


@dataclass
class Experiment:
    """A named training problem: system, policy, ``X_0``, horizon, spec, loss and training settings.

    Attributes:
        name: registry name.
        description: one paragraph: what it reproduces and which source (paper or notebook) it follows.
        system: preset system name (``reachopt.systems.PRESETS``).
        system_kwargs: constructor arguments of the system.
        policy: ``{"kind": "mlp"|"affine", "hidden": [...], "activation": ..., "init": ..., "output_limits": ...}``.
        initial_set: ``[lower, upper]`` of ``X_0``.
        spec: spec as a dict ([`reachopt.specs.spec_from_dict`][reachopt.specs.spec_from_dict]).
        loss: ``weights`` (term name -> weight) and loss options
            ([`Objective.from_config`][reachopt.training.losses.Objective.from_config]), checked on construction.
        train: training settings.
        reference: the source's published figures, for the results table.
        init_from: name of the experiment whose trained policy this one fine-tunes (training then needs
            that run's directory: ``reachopt train NAME --init-from DIR``); ``None`` starts from scratch.
    """

    name: str
    description: str
    system: str
    system_kwargs: dict[str, Any]
    policy: dict[str, Any]
    initial_set: tuple[list[float], list[float]]
    spec: dict[str, Any]
    loss: dict[str, Any]
    train: TrainSettings = field(default_factory=TrainSettings)
    reference: dict[str, Any] = field(default_factory=dict)
    init_from: str | None = None

    def __post_init__(self) -> None:
        check_loss_config(self.loss)  # an unknown term or option: the error names the closest registered one

    @property
    def horizon(self) -> int:
        """Steps ``T``."""
        return int(self.spec["horizon"])

    def build_spec(self) -> ReachAvoid | Invariance:
        """The spec object."""
        return spec_from_dict(self.spec)

    def build_initial_set(self, dtype: torch.dtype = torch.float32) -> Box:
        """``X_0`` as a box."""
        return Box(self.initial_set[0], self.initial_set[1], dtype=dtype)

    def build_loop(self, seed: int = 0, dtype: torch.dtype = torch.float32) -> ClosedLoop:
        """The closed loop with a freshly initialised policy (seeded)."""
        system = PRESETS[self.system](**self.system_kwargs)  # UnknownNameError naming the closest presets
        gen = torch.Generator().manual_seed(int(seed))
        p = dict(self.policy)
        kind = p.pop("kind", "mlp")
        limits = p.pop("output_limits", None)
        if limits is not None:
            limits = (limits[0], limits[1])
        if kind == "mlp":
            policy = MLP(system.state_dim, p.pop("hidden"), system.control_dim, output_limits=limits,
                         generator=gen, **p)
        elif kind == "affine":
            policy = Affine(system.state_dim, system.control_dim, output_limits=limits, generator=gen, **p)
        else:
            raise ValueError(f"unknown policy kind {kind!r}; choose 'mlp' or 'affine'")
        return ClosedLoop(system, policy).to(dtype)

    def build_objective(self) -> Objective:
        """The weighted loss for this experiment's spec (``X_0`` in float64 for the reference volume)."""
        return Objective.from_config(self.loss, self.build_spec(), initial_set=self.build_initial_set(torch.float64))

    def with_overrides(self, **train_overrides: Any) -> Experiment:
        """A copy with some training settings replaced (``None`` values ignored)."""
        exp = copy.deepcopy(self)
        for k, v in train_overrides.items():
            if v is not None:
                if not hasattr(exp.train, k):
                    raise ValueError(f"unknown training setting {k!r}")
                setattr(exp.train, k, v)
        exp.train.__post_init__()
        return exp

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready description (round-trips through
        [`from_dict`][reachopt.training.experiments.base.Experiment.from_dict])."""
        d = asdict(self)
        d["initial_set"] = [list(self.initial_set[0]), list(self.initial_set[1])]
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Experiment:
        """Inverse of [`to_dict`][reachopt.training.experiments.base.Experiment.to_dict]."""
        d = copy.deepcopy(d)
        t = d.pop("train", {})
        for key in ("lr_milestones", "lr_factors"):
            if key in t:
                t[key] = tuple(t[key])
        if isinstance(t.get("partition"), list):
            t["partition"] = tuple(t["partition"])
        d["initial_set"] = (list(d["initial_set"][0]), list(d["initial_set"][1]))
        return cls(train=TrainSettings(**t), **d)

