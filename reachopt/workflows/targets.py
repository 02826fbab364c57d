"""Problems to compare verifiers on, by name or by value: a run directory, an experiment, a reach preset, a tuple."""

from __future__ import annotations

import copy
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from ..errors import ConfigError, UnknownNameError
from ..names import canonical, unknown_name
from ..sets import Box

__all__ = ["resolve_target"]


@dataclass
class _Problem:
    name: str
    loop: Any
    initial_set: Box
    horizon: int
    spec: Any = None


def resolve_target(target: Any, horizon: int | None = None, seed: int = 0) -> tuple[Any, Box, int, Any, str]:
    """``(loop, X_0, horizon, spec, name)`` in float64 from a target.

    ``target`` is a ``(loop, X_0, horizon)`` or ``(loop, X_0)`` tuple, a run directory
    ([`reachopt.runs.load_run`][reachopt.training.runs.load_run]), an experiment name
    ([`reachopt.experiments`][reachopt.training.experiments], policy freshly
    initialised from ``seed``) or a reach preset name
    ([`reachopt.presets.REACH_PROBLEMS`][reachopt.workflows.reach_problems.REACH_PROBLEMS]).
    """
    p = _resolve(target, seed)
    if horizon is not None:
        p.horizon = int(horizon)
    if p.horizon < 0:
        raise ConfigError(f"horizon must be >= 0, got {p.horizon}")
    loop = p.loop
    if any(t.is_floating_point() and t.dtype != torch.float64 for t in [*loop.parameters(), *loop.buffers()]):
        loop = copy.deepcopy(loop).to(torch.float64)  # never change the caller's loop in place
    return loop, p.initial_set.detach().to(torch.float64), p.horizon, p.spec, p.name


def _resolve(target: Any, seed: int) -> _Problem:
    if isinstance(target, tuple | list):
        if len(target) not in (2, 3):
            raise ConfigError("a target tuple is (loop, X_0) or (loop, X_0, horizon)")
        loop, x0 = target[0], target[1]
        if not isinstance(x0, Box):
            raise TypeError(f"X_0 must be a reachopt Box, got {type(x0).__name__}")
        return _Problem("custom", loop, x0, int(target[2]) if len(target) == 3 else 1)
    if not isinstance(target, str | Path):
        raise TypeError(f"target must be a (loop, X_0, horizon) tuple, an experiment name or a run directory, "
                        f"got {type(target).__name__}")
    path = Path(target)
    if path.is_dir():
        from ..training.runs import load_run

        run = load_run(path, dtype=torch.float64)
        return _Problem(str(path), run.loop, run.initial_set, int(run.horizon), run.spec)
    name = str(target)
    from ..training.experiments import EXPERIMENTS
    from .reach_problems import REACH_PROBLEMS

    if name in EXPERIMENTS:
        exp = EXPERIMENTS[name]
        return _Problem(exp.name, exp.build_loop(seed=seed, dtype=torch.float64),
                        exp.build_initial_set(torch.float64), exp.horizon, exp.build_spec())
    if name in REACH_PROBLEMS:
        prob = REACH_PROBLEMS[name]
        loop, x0 = prob.build(seed=seed, dtype=torch.float64)
        return _Problem(canonical(name), loop, x0, prob.horizon)
    error = unknown_name("target", name, [*EXPERIMENTS, *REACH_PROBLEMS])
    raise UnknownNameError(f"{error} (a target is a run directory, an experiment or a reach preset)")
