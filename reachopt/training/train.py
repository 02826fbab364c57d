"""Verification-in-the-loop training (Algorithm 1): CROWN reach tube -> loss on its boxes -> Adam step.

Every epoch bounds ``R_1..R_T`` with differentiable CROWN (``reach(loop, X_0, T, method="crown")``),
scores them with the experiment's [`Objective`][reachopt.training.losses.Objective] and takes one optimiser step.
With an output directory the run is resumable: atomic checkpoints (policy, optimiser, epoch,
experiment, trainer state, RNG state) and one JSON line of metrics per epoch; resuming replays
nothing and gives the same parameters as an uninterrupted run.
"""

from __future__ import annotations

import copy
import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from ..engine.tube import reach
from ..errors import ConfigError
from ..graph.closed_loop import ClosedLoop
from ..specs import Invariance, ReachAvoid, stack_boxes
from .checkpoint import load_checkpoint, save_checkpoint
from .experiments import Experiment
from .files import MetricsLog, atomic_write_text
from .run_control import Interrupt, open_run, truncate_metrics
from .runs import CERTIFICATE, CHECKPOINT, CONFIG, LOSS_PLOT, METRICS, REACH_PLOT

__all__ = ["TrainResult", "train"]


@dataclass
class TrainResult:
    """Outcome of [`train`][reachopt.training.train.train].

    Attributes:
        loop: the trained closed loop.
        experiment: the experiment as run (with overrides).
        epochs: epochs completed in total (including those before a resume).
        stopped: ``"completed"``, ``"early-stopped"``, ``"certified"`` (spec check passed) or ``"interrupted"``.
        final_loss: loss of the last epoch run (resuming a run with nothing left to run: the loss recorded for
            its last epoch); ``best_loss``: lowest loss seen.
        seconds: wall time of this call's epochs; ``epochs_per_second`` of this call.
        history: metrics of the epochs run in this call (dicts as written to ``metrics.jsonl``).
    """

    loop: ClosedLoop
    experiment: Experiment
    epochs: int
    stopped: str
    final_loss: float
    best_loss: float
    seconds: float
    epochs_per_second: float
    history: list[dict[str, Any]] = field(default_factory=list)


def _state(loop, optimizer, epoch, experiment, seed, trainer) -> dict[str, Any]:
    return {"epoch": epoch, "policy": loop.controller.state_dict(), "optimizer": optimizer.state_dict(),
            "experiment": experiment.to_dict(), "seed": seed, "rng": torch.get_rng_state(), "trainer": dict(trainer)}


def _spec_check(experiment: Experiment, spec, loop, lower: torch.Tensor, upper: torch.Tensor,
                enclosures=None) -> tuple[bool, float]:
    """The periodic spec check: ``(satisfied, margin)``.

    Reach-avoid: the spec on the training boxes (for a continuous-time plant also the avoidance part on the
    between-sample ``enclosures``, as certification checks it). Invariance: the float64 certification rule itself
    ([`reachopt.certify.find_invariant_set`][reachopt.certify.invariant.find_invariant_set] on a float64 copy of the
    loop, avoidance included), so
    a run that stops when certified stops with parameters that ``reachopt certify`` verifies.
    """
    if not isinstance(spec, Invariance):
        result = spec.evaluate((lower, upper))
        if enclosures and spec.obstacles:
            between = ReachAvoid(None, spec.obstacles, len(enclosures) - 1).evaluate(stack_boxes(enclosures))
            return result.satisfied and between.satisfied, min(result.margin, between.margin)
        return result.satisfied, result.margin
    from ..certify.loop import certify

    loop64 = copy.deepcopy(loop).to(torch.float64)
    parts = experiment.loss.get("cert_partition")
    cert = certify(loop64, experiment.build_initial_set(torch.float64), spec, partition=experiment.train.partition,
                   samples=0, invariant_partition=None if parts is None else tuple(parts))
    inv = cert["invariant_set"]
    if inv is None:
        return False, float("-inf")
    margins = [m for m in (inv["containment_margin"], inv["rest_margin"]) if m is not None]
    return bool(cert["verified"]), float(min(margins)) if margins else 0.0


def _initialise_from(loop, experiment: Experiment, source: str | Path | None) -> dict[str, Any]:
    """Load a finished run's policy into ``loop`` (fine-tuning); returns where it came from."""
    from .checkpoint import policy_hash

    if source is None:
        raise ConfigError(f"{experiment.name} fine-tunes a trained {experiment.init_from} policy: train that "
                         f"experiment first, then pass its run directory (init_from=DIR, --init-from DIR)")
    src = load_checkpoint(Path(source) / CHECKPOINT)
    name = src.get("experiment", {}).get("name")
    if experiment.init_from is not None and name != experiment.init_from:
        raise ConfigError(f"{experiment.name} fine-tunes a {experiment.init_from} run, but {source} holds a "
                         f"{name!r} run")
    target = loop.controller.state_dict()
    params = dict(loop.controller.named_parameters())
    policy = src["policy"]
    wrong = [k for k, v in policy.items() if k not in target or target[k].shape != v.shape]
    missing = [k for k in params if k not in policy]
    if wrong or missing:
        raise ConfigError(f"the policy in {source} does not fit {experiment.name}'s: unexpected or mis-shaped "
                         f"{wrong}, missing parameters {missing}")
    target.update(policy)
    loop.controller.load_state_dict(target)
    return {"path": str(Path(source).resolve()), "experiment": name, "epoch": int(src.get("epoch", 0)),
            "policy_sha256": policy_hash(policy)}


RUN_FILES = (CHECKPOINT, CONFIG, METRICS, CERTIFICATE, REACH_PLOT, LOSS_PLOT)
"""The files of a run directory whose stale temporaries are removed when a run starts or resumes."""


def _last_loss(path: Path, epoch: int) -> float:
    """The loss recorded for ``epoch`` in ``metrics.jsonl`` (``nan`` if absent)."""
    if epoch >= 0 and path.exists():
        for line in reversed(path.read_text().splitlines()):
            try:
                record = json.loads(line)
            except json.JSONDecodeError:
                continue
            if isinstance(record, dict) and record.get("epoch") == epoch:
                return float(record.get("loss", math.nan))
    return math.nan


def train(
    experiment: Experiment,
    out_dir: str | Path | None = None,
    seed: int = 0,
    resume: bool = False,
    progress: bool = True,
    epochs: int | None = None,
    compile: bool | None = None,
    overwrite: bool = False,
    fast: bool | None = None,
    init_from: str | Path | None = None,
    unroll: int | None = None,
) -> TrainResult:
    """Train the experiment's policy (Algorithm 1).

    Args:
        experiment: what to train (see [`reachopt.experiments`][reachopt.training.experiments]).
        out_dir: run directory for the checkpoint, ``config.json`` and ``metrics.jsonl`` (``None``: keep nothing).
        seed: seed of the policy initialisation (and of torch's global generator).
        resume: continue from ``out_dir``'s checkpoint; its experiment and seed are used (``epochs`` may extend it).
        progress: show a tqdm progress bar with the loss and its terms.
        epochs: override ``experiment.train.epochs``.
        compile: override ``experiment.train.compile`` (compiled CROWN kernels; see
            [`TrainSettings`][reachopt.training.experiments.base.TrainSettings]).
        fast: override ``experiment.train.fast`` (the fast CROWN path, on by default; ``False``: the reference).
        unroll: override ``experiment.train.unroll`` (bound each ``R_t`` over the ``unroll``-step unrolled loop;
            ``1``: one-step CROWN).
        overwrite: start afresh even if ``out_dir`` holds a run.
        init_from: run directory whose final policy initialises this one (fine-tuning); its parameters
            must match this policy's, which may add buffers (a dead zone's widths). Required when the
            experiment names an ``init_from`` experiment, and that run must be of it. Ignored on resume.

    Raises:
        CheckpointError: ``resume`` (or ``init_from``) with a missing or corrupt checkpoint.
        ConfigError: a fine-tuning experiment without ``init_from``, or a source run that does not fit.
        RunExistsError: ``out_dir`` already holds a run's checkpoint and neither ``resume`` nor
            ``overwrite`` was given (nothing already computed is ever replaced silently).
        RunWriteError: a file of the run directory could not be written (disk full, ...); the message names it and
            the files already written are intact.

    Temporary files that a killed earlier run left in ``out_dir`` (``checkpoint.pt.*.tmp``, ...) are removed.
    """
    out = Path(out_dir) if out_dir is not None else None
    state = open_run(out, resume, overwrite, RUN_FILES)
    if state is not None:
        experiment, seed = Experiment.from_dict(state["experiment"]), int(state["seed"])
    if fast is False and compile is None:
        compile = False  # the reference path never compiles
    experiment = experiment.with_overrides(epochs=epochs, compile=compile, fast=fast, unroll=unroll)
    torch.manual_seed(int(seed))
    run = _Run(experiment, int(seed), out)
    if state is None and (init_from is not None or experiment.init_from is not None):
        run.trainer["init_from"] = _initialise_from(run.loop, experiment, init_from)
    if state is not None:
        run.restore(state)
    if out is not None:
        run.write_config(resume)
    return run.train(progress)


class _Run:
    """The state of one training run: loop, optimiser, epoch, trainer bookkeeping, output directory."""

    def __init__(self, experiment: Experiment, seed: int, out: Path | None) -> None:
        self.experiment, self.seed, self.out = experiment, seed, out
        self.settings = experiment.train
        self.loop = experiment.build_loop(seed=seed)
        # the fast path also takes the fused Adam step (one kernel instead of a loop over parameters)
        self.optimizer = torch.optim.Adam(self.loop.controller.parameters(), lr=self.settings.lr,
                                          fused=True if self.settings.fast else None)
        # compile=None (auto) never compiles a continuous-time plant (its integration cannot be compiled)
        self.compiles = self.settings.use_compile() and not (self.settings.compile is None
                                                            and bool(getattr(self.loop, "sampled_data", False)))
        self.trainer: dict[str, Any] = {"best": math.inf, "bad": 0, "stopped": None}
        self.epoch = 0
        self.metrics = None

    def restore(self, state: dict[str, Any]) -> None:
        """Continue from a checkpoint's policy, optimiser, RNG and trainer state."""
        self.loop.controller.load_state_dict(state["policy"])
        self.optimizer.load_state_dict(state["optimizer"])
        torch.set_rng_state(state["rng"])
        self.trainer.update(state["trainer"])
        self.epoch = int(state["epoch"])  # a run that ended on its own keeps its epoch: trainer["stopped"] says so

    def write_config(self, resume: bool) -> None:
        """``config.json``, and ``metrics.jsonl`` emptied (or cut back to the checkpoint's epoch on resume)."""
        self.out.mkdir(parents=True, exist_ok=True)
        config = {"experiment": self.experiment.to_dict(), "seed": self.seed}
        if self.trainer.get("init_from"):
            config["init_from"] = self.trainer["init_from"]
        atomic_write_text(self.out / CONFIG, json.dumps(config, indent=1))
        if resume:
            truncate_metrics(self.out / METRICS, self.epoch)
        else:
            atomic_write_text(self.out / METRICS, "")

    def save(self) -> None:
        """Flush the metrics and write the checkpoint atomically (no-op without an output directory)."""
        if self.out is not None:
            self.metrics.flush()
            save_checkpoint(self.out / CHECKPOINT, _state(self.loop, self.optimizer, self.epoch, self.experiment,
                                                          self.seed, self.trainer), controller=self.loop.controller)

    def step(self, x0, spec, objective) -> tuple[dict[str, Any], bool]:
        """One epoch: bound the tube, score it, check the spec when due, take an optimiser step."""
        settings, tick = self.settings, time.perf_counter()
        lr = settings.lr_at(self.epoch)
        for group in self.optimizer.param_groups:
            group["lr"] = lr
        tube = reach(self.loop, x0, self.experiment.horizon, method="crown", partition=settings.partition,
                     compile=self.compiles, unroll=settings.unroll, fast=settings.fast)
        lower, upper = stack_boxes(list(tube))
        loss, terms = objective(lower, upper, loop=self.loop)
        record: dict[str, Any] = {"epoch": self.epoch, "loss": float(loss.detach()), "terms": terms, "lr": lr}
        certified = False
        if settings.check_every and (self.epoch + 1) % settings.check_every == 0:
            record["satisfied"], record["spec_margin"] = _spec_check(self.experiment, spec, self.loop, lower, upper,
                                                                     tube.enclosures)
            certified = record["satisfied"] and settings.stop_when_certified
        if not certified:  # stop with the parameters whose boxes passed the check
            self.optimizer.zero_grad(set_to_none=True)
            loss.backward()
            clip = settings.grad_clip if settings.grad_clip is not None else math.inf
            record["grad_norm"] = float(torch.nn.utils.clip_grad_norm_(self.loop.controller.parameters(), clip))
            self.optimizer.step()
        record["seconds"] = time.perf_counter() - tick
        return record, certified

    def stop_reason(self, loss: float, certified: bool, interrupted: bool) -> str:
        """Update the patience counter; ``"completed"`` to go on, else why the run stops."""
        if loss < self.trainer["best"] - self.settings.min_delta:
            self.trainer["best"], self.trainer["bad"] = loss, 0
        else:
            self.trainer["bad"] += 1
        if certified:
            return "certified"
        if self.settings.patience is not None and self.trainer["bad"] >= self.settings.patience:
            return "early-stopped"
        return "interrupted" if interrupted else "completed"

    def train(self, progress: bool) -> TrainResult:
        """Run the remaining epochs (Ctrl-C stops between epochs with a checkpoint)."""
        from tqdm import tqdm

        exp, settings = self.experiment, self.settings
        spec, objective, x0 = exp.build_spec(), exp.build_objective(), exp.build_initial_set(torch.float32)
        history: list[dict[str, Any]] = []
        self.metrics = MetricsLog(self.out / METRICS) if self.out is not None else None
        bar = tqdm(total=settings.epochs, initial=self.epoch, disable=not progress, desc=exp.name,
                   dynamic_ncols=True, leave=True)
        stopped, loss, began = self.trainer.get("stopped") or "completed", math.nan, time.perf_counter()
        try:
            with Interrupt() as interrupt:
                while self.epoch < settings.epochs and stopped == "completed":
                    record, certified = self.step(x0, spec, objective)
                    history.append(record)
                    if self.metrics is not None:
                        self.metrics.write(json.dumps(record))
                    self.epoch += 1
                    loss = record["loss"]
                    bar.update(1)
                    bar.set_postfix({"loss": f"{loss:.4g}", **{k: f"{v:.3g}" for k, v in record["terms"].items()}},
                                    refresh=False)
                    stopped = self.stop_reason(loss, certified, interrupt.requested)
                    if stopped == "completed" and self.epoch % settings.checkpoint_every == 0:
                        self.save()
                self.trainer["stopped"] = stopped if stopped in ("early-stopped", "certified") else None
                self.save()
        finally:
            bar.close()
            if self.metrics is not None:
                self.metrics.close()
        seconds = time.perf_counter() - began
        if not history and self.out is not None:  # resumed from the final checkpoint: report its last epoch
            loss = _last_loss(self.out / METRICS, self.epoch - 1)
        return TrainResult(self.loop, exp, self.epoch, stopped, loss, float(self.trainer["best"]), seconds,
                           len(history) / seconds if seconds > 0 else 0.0, history)
