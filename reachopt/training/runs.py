"""The run-directory contract, and [`load_run`][reachopt.training.runs.load_run] to re-check a trained policy.

A run directory holds:

* ``config.json`` -- the experiment (as data) and the seed;
* ``checkpoint.pt`` -- policy, optimiser, epoch, experiment, trainer and RNG state (atomic);
* ``metrics.jsonl`` -- one JSON object per epoch: ``epoch``, ``loss``, ``terms`` (each weighted loss term by its
  name in [`TERMS`][reachopt.training.losses.TERMS]), ``lr``, ...;
* ``certificate.json`` -- float64 certification ([`reachopt.certify`][reachopt.certify]);
* ``reach.png``, ``loss.png`` -- the figures ([`reachopt.run_plots`][reachopt.plotting.runs]).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from ..graph.closed_loop import ClosedLoop
from ..sets import Box

__all__ = ["CERTIFICATE", "CHECKPOINT", "CONFIG", "LOSS_PLOT", "METRICS", "REACH_PLOT", "Run", "load_run"]

CHECKPOINT = "checkpoint.pt"
CONFIG = "config.json"
METRICS = "metrics.jsonl"
CERTIFICATE = "certificate.json"
REACH_PLOT = "reach.png"
LOSS_PLOT = "loss.png"


@dataclass
class Run:
    """A trained run, rebuilt from its directory.

    Attributes:
        path: the run directory.
        experiment: the [`Experiment`][reachopt.training.experiments.base.Experiment] it ran.
        loop: the trained closed loop (float64: ready for certification).
        initial_set: ``X_0`` (float64).
        horizon: ``T``.
        spec: the experiment's spec object.
        epoch: epochs completed.
        seed: the initialisation seed.
        policy_sha256: [`policy_hash`][reachopt.training.checkpoint.policy_hash] of the checkpoint's policy state_dict.
    """

    path: Path
    experiment: Any
    loop: ClosedLoop
    initial_set: Box
    horizon: int
    spec: Any
    epoch: int
    seed: int
    policy_sha256: str

    def metrics(self) -> list[dict[str, Any]]:
        """The per-epoch metrics of ``metrics.jsonl``."""
        p = self.path / METRICS
        return [json.loads(line) for line in p.read_text().splitlines() if line.strip()] if p.exists() else []

    def certificate(self) -> dict[str, Any] | None:
        """``certificate.json`` as a dict, or ``None`` if not written yet."""
        p = self.path / CERTIFICATE
        return json.loads(p.read_text()) if p.exists() else None


def load_run(path: str | Path, dtype: torch.dtype = torch.float64) -> Run:
    """Load a run directory written by ``reachopt train``.

    Raises:
        CheckpointError: no checkpoint, a corrupt one, or one whose experiment or policy cannot be rebuilt.
    """
    from ..errors import ReachoptError
    from .checkpoint import CheckpointError, load_checkpoint, policy_hash
    from .experiments import Experiment

    path = Path(path)
    file = path / CHECKPOINT
    state = load_checkpoint(file)
    try:
        experiment = Experiment.from_dict(state["experiment"])
        loop = experiment.build_loop(seed=int(state["seed"]), dtype=torch.float32)
        loop.controller.load_state_dict(state["policy"])
    except (ReachoptError, KeyError, TypeError, ValueError, RuntimeError, IndexError) as exc:
        raise CheckpointError(f"checkpoint {file} holds an experiment or policy that cannot be rebuilt "
                              f"({type(exc).__name__}: {(str(exc).splitlines() or [''])[0][:200]})") from exc
    loop = loop.to(dtype)
    return Run(path, experiment, loop, experiment.build_initial_set(dtype), experiment.horizon,
               experiment.build_spec(), int(state["epoch"]), int(state["seed"]), policy_hash(state["policy"]))
