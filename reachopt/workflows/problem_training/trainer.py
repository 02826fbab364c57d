"""Train (or repair) the controller of a problem file until ``verify`` proves the problem.

Each epoch bounds the closed loop's tube with differentiable CROWN (``reach(loop, X_0, K, method="crown")``, the
sampled-data tube with its between-sample enclosures for a continuous-time plant), scores it with the problem's
property ([PropertyLoss][reachopt.training.property_loss.PropertyLoss]) and takes one Adam step. Repair adds
``closeness * mean(((u - u_orig) / s_u)^2)`` over reachable states of the original loop. Every ``verify_every``
epochs, and whenever the training sets satisfy the property, the current controller is simulated from samples of
``X_0`` and, if no sample violates the property, verified by the same splitting verifier as ``reachopt verify``
(sound, rounded outward, ``verify_time`` seconds); the run stops at the first verified controller and writes
``verification.json`` (the ``--json`` record of ``reachopt verify``, with its per-cell proof). With ``polish = N`` it
trains ``N`` more epochs, checks every ``verify_every`` of them, and ends with the controller that verified fastest.

The run directory holds ``checkpoint.pt`` (written atomically; also a controller file that ``load_controller``
reads), ``config.json`` (the problem, its sha256 and the settings), ``metrics.jsonl`` and, once verified,
``verification.json``. ``resume`` continues a run of the same problem file; a directory of another problem is an
error.
"""

from __future__ import annotations

import copy
import hashlib
import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import nn

from ...engine.tube import reach
from ...errors import ConfigError, DomainError, IntegrationError
from ...graph.closed_loop import ClosedLoop
from ...training.checkpoint import save_checkpoint
from ...training.files import MetricsLog, atomic_write_text
from ...training.property_loss import PropertyLoss, SetsForLoss, trajectory_loss
from ...training.run_control import Interrupt, open_run, truncate_metrics
from ...training.runs import CHECKPOINT, CONFIG, METRICS
from ..arch_comp import INSTANCES
from ..arch_comp.instance import AbstractInstance
from ..arch_comp.problem import load_problem
from ..arch_comp.sampled import SampledDataInstance
from .checks import check_controller, corners, simulated_margin, simulation_starts, with_controller
from .policy import Reference, aggregate, imitate, new_policy, reference, repair_policy
from .settings import TrainTable

__all__ = ["VERIFICATION", "ProblemTrainResult", "problem_path", "train_problem"]

VERIFICATION = "verification.json"
"""The verified controller's verification record in a run directory."""
_FILES = (CHECKPOINT, CONFIG, METRICS, VERIFICATION)
MAX_TRAIN_CELLS = 64
"""The most cells of ``X_0`` a run splits into when its sets blow up (each epoch bounds all of them)."""


def _counts(partition: int | list[int] | None, n: int) -> list[int]:
    if partition is None:
        return [1] * n
    if isinstance(partition, int):
        return [partition] * n
    if len(partition) != n:
        raise ConfigError(f"[train] partition needs {n} cell counts (one per coordinate), got {partition!r}")
    return [int(c) for c in partition]


@dataclass
class ProblemTrainResult:
    """Outcome of [train_problem][reachopt.workflows.problem_training.trainer.train_problem].

    Attributes:
        instance: the problem with the trained controller in place.
        policy: the trained controller (float64 module: state -> control).
        stopped: ``"verified"``, ``"epochs"`` (ran out of epochs), ``"time-limit"`` or ``"interrupted"``.
        epochs: epochs run in total; seconds: training time in total (verification checks included).
        verification: the last verification check's summary (``None`` if none ran).
        closeness: for repair, ``{"max", "mean"}`` of ``|u - u_orig|`` over the reference states.
        history: the metrics of this call's epochs.
        start: how the controller started: ``"imitation"`` (of the problem's controller), ``"random"`` or
            ``"repair"`` (the problem's controller itself); ``imitation_error``: the imitation's relative RMS error;
            ``imitation_rounds``: the dataset-aggregation rounds it took (``[train] imitation_rounds``).
    """

    instance: AbstractInstance
    policy: nn.Module
    stopped: str
    epochs: int
    seconds: float
    verification: dict[str, Any] | None = None
    closeness: dict[str, float] | None = None
    history: list[dict[str, Any]] = field(default_factory=list)
    start: str = "random"
    imitation_error: float | None = None
    imitation_rounds: int | None = None


def problem_path(problem: str | Path) -> Path:
    """A problem file's path: an existing file, or the name of a shipped ARCH-COMP instance."""
    path = Path(problem)
    if path.suffix == ".toml" or path.exists():
        return path
    return INSTANCES[str(problem)]  # UnknownNameError naming the closest instances


def _digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _load(path: Path, repair: bool) -> SampledDataInstance:
    inst = load_problem(path, need_controller=repair)
    if not isinstance(inst, SampledDataInstance):
        raise ConfigError(f"{path.name}: training needs a plant and one controller; a {inst.kind} problem (VCAS's "
                          "nine advisory networks) cannot be trained")
    return inst


def train_problem(problem: str | Path, out_dir: str | Path | None = None, *, repair: bool = False, seed: int = 0,
                  resume: bool = False, overwrite: bool = False, progress: bool = True,
                  **overrides: Any) -> ProblemTrainResult:
    """Train a new controller for ``problem`` (``repair``: change the problem's own controller as little as needed)
    until it verifies (module docstring).

    Args:
        problem: a problem file, or the name of a shipped ARCH-COMP instance.
        out_dir: the run directory (``None``: keep nothing).
        repair: start from the problem's controller and keep it close on the original loop's reachable states.
        seed: seed of the new network's initialisation. resume / overwrite: as for ``reachopt train``.
        overrides: keys of the ``[train]`` table (``epochs=``, ``time_limit=``, ``verify_time=``, ...).

    Raises:
        ConfigError: a VCAS problem, a property no controller can change, a bad ``[train]`` key, or a run directory
            that holds a run of another problem (nothing is written then).
        RunExistsError: ``out_dir`` holds a run and neither ``resume`` nor ``overwrite`` was given.
    """
    path = problem_path(problem)
    inst = _load(path, repair)
    table = TrainTable.from_table(inst.settings.get("train")).with_overrides(**overrides)
    out = Path(out_dir) if out_dir is not None else None
    state = open_run(out, resume, overwrite, _FILES)
    described = {"problem": str(path.resolve()), "name": inst.name, "sha256": _digest(path),
                 "mode": "repair" if repair else "train"}
    if state is not None:
        _same_problem(out, state["experiment"], described)
        table = TrainTable.from_table(state["experiment"]["train"]).with_overrides(**overrides)
        seed = int(state["seed"])
    run = _ProblemRun(inst, table, repair, seed, out, described)
    if state is not None:
        run.restore(state)
    if out is not None:
        run.write_config(resume)
    return run.train(progress)


def _same_problem(out: Path, held: dict[str, Any], described: dict[str, Any]) -> None:
    for key in ("name", "sha256", "mode"):
        if held.get(key) != described[key]:
            what = {"name": "another problem", "sha256": "another version of the problem file",
                    "mode": f"a {held.get('mode')} run"}[key]
            raise ConfigError(f"{out} holds {what} ({held.get('name')!r}, {held.get('mode')}, from "
                              f"{held.get('problem')}); resume it with that problem, or choose another --out")


class _ProblemRun:
    """The state of one run: instance, policy, optimiser, epoch, bookkeeping, directory."""

    def __init__(self, inst: SampledDataInstance, table: TrainTable, repair: bool, seed: int, out: Path | None,
                 described: dict[str, Any]) -> None:
        self.inst, self.table, self.repair, self.seed, self.out = inst, table, repair, seed, out
        self.described = {**described, "train": table.to_dict()}
        torch.manual_seed(seed)
        self.ref: Reference = reference(inst, table.samples, seed)
        if repair:
            self.policy = repair_policy(inst)
        else:
            self.policy = new_policy(inst, table, self.ref, seed)
        self.loop = ClosedLoop(inst.plant, self.policy).double()
        self.sim = SampledDataInstance(inst.name, inst.description, inst.plant, self.policy, inst.initial,
                                       inst.period, inst.steps, inst.prop, inst.settings, inst.plot)
        scale = self.ref.states.amax(0) - self.ref.states.amin(0)
        self.loss = PropertyLoss(inst.prop, inst.period, inst.steps, inst.continuous, table.margin, table.volume,
                                 torch.where(scale > 1e-6, scale, torch.ones_like(scale)), table.grow)
        self.params = [p for p in self.policy.parameters() if p.requires_grad]
        self.optimizer = torch.optim.Adam(self.params, lr=table.lr)
        self.epoch, self.trainer = 0, {"seconds": 0.0, "stopped": None, "imitation": None, "last_verify": -1,
                                       "verification": None, "horizon": inst.steps,
                                       "partition": _counts(table.partition, inst.initial.dim)}
        self.metrics: MetricsLog | None = None
        self.starts = corners(inst, 64)  # simulated every epoch beside the random starts (and the checks' hard ones)
        self.fixed = self.starts.shape[0]

    def restore(self, state: dict[str, Any]) -> None:
        """Continue from a checkpoint."""
        self.policy.load_state_dict(state["policy"])
        self.optimizer.load_state_dict(state["optimizer"])
        torch.set_rng_state(state["rng"])
        self.trainer.update(state["trainer"])
        self.epoch = int(state["epoch"])

    def write_config(self, resume: bool) -> None:
        """``config.json``; ``metrics.jsonl`` emptied, or cut back to the checkpoint's epoch on resume."""
        self.out.mkdir(parents=True, exist_ok=True)
        atomic_write_text(self.out / CONFIG, json.dumps({"experiment": self.described, "seed": self.seed},
                                                        indent=1))
        if resume:
            truncate_metrics(self.out / METRICS, self.epoch)
        else:
            atomic_write_text(self.out / METRICS, "")
            (self.out / VERIFICATION).unlink(missing_ok=True)

    def save(self) -> None:
        """Flush the metrics and write the checkpoint atomically."""
        if self.out is None:
            return
        if self.metrics is not None:
            self.metrics.flush()
        state = {"epoch": self.epoch, "policy": self.policy.state_dict(), "optimizer": self.optimizer.state_dict(),
                 "experiment": self.described, "seed": self.seed, "rng": torch.get_rng_state(),
                 "trainer": dict(self.trainer)}
        save_checkpoint(self.out / CHECKPOINT, state, controller=self.policy)

    def closeness(self) -> dict[str, float] | None:
        """``max`` and ``mean`` of ``|u - u_orig|`` over the reference states (repair only)."""
        if not self.repair or self.ref.controls is None:
            return None
        with torch.no_grad():
            d = (self.policy(self.ref.states) - self.ref.controls).abs()
        return {"max": float(d.max()), "mean": float(d.mean())}

    def evaluate(self) -> tuple[torch.Tensor, dict[str, Any]]:
        """The tube of the current controller (over the curriculum's horizon) and its loss, with the trajectory and
        closeness terms (no step yet)."""
        horizon, steps = int(self.trainer["horizon"]), self.inst.steps
        loss, terms, worst = self._set_loss(horizon)
        cells = math.prod(self.trainer["partition"])
        record: dict[str, Any] = {"epoch": self.epoch, "horizon": horizon, "cells": cells}
        if worst is None:  # the sets blew up: more cells of X_0 next epoch, or (at the cap) half the horizon
            if not self._more_cells():
                self.trainer["horizon"] = max(1, horizon // 2)
            worst = float("-inf")
        elif worst >= 0 and horizon < steps:
            self.trainer["horizon"] = min(steps, horizon + max(1, steps // 10))
        if self.table.trajectories:
            x0 = torch.cat([self.inst.initial.sample(self.table.trajectory_samples).to(torch.float64),
                            self.starts])
            sim = self.sim.simulate(x0)
            traj, record["simulated_margin"] = trajectory_loss(self.inst.prop, self.inst.period, sim.samples,
                                                               sim.dense_times, sim.dense, self.table.margin)
            loss = loss + self.table.trajectories * traj
            terms["trajectories"] = float(traj.detach())
        if self.repair and self.table.closeness and self.ref.controls is not None:
            scale = (self.ref.controls.amax(0) - self.ref.controls.amin(0)).clamp(min=1e-6)
            close = (((self.policy(self.ref.states) - self.ref.controls) / scale) ** 2).mean()
            loss = loss + self.table.closeness * close
            terms["closeness"] = float(close.detach())
        record.update({"loss": float(loss.detach()), "terms": terms, "margin": worst if horizon == steps else
                       float("-inf")})
        return loss, record

    def _more_cells(self) -> bool:
        """Double the cells of ``X_0`` along the coordinate whose cells are widest (in the plant's units), up to
        ``MAX_TRAIN_CELLS``; whether it did."""
        counts = list(self.trainer["partition"])
        width = (self.inst.initial.upper - self.inst.initial.lower).to(torch.float64)
        per_cell = [float(w) / c if float(w) > 0 else -1.0 for w, c in zip(width, counts, strict=True)]
        total = math.prod(counts)
        if total * 2 > MAX_TRAIN_CELLS or max(per_cell) <= 0:
            return False
        counts[per_cell.index(max(per_cell))] *= 2
        self.trainer["partition"] = counts
        return True

    def _set_loss(self, horizon: int) -> tuple[torch.Tensor, dict[str, float], float | None]:
        """The property loss of the tube to ``horizon``; ``worst`` is ``None`` where the sets are not finite."""
        zero = torch.zeros((), dtype=torch.float64)
        try:
            tube = reach(self.loop, self.inst.initial, horizon, method="crown",
                         partition=tuple(self.trainer["partition"]))
        except (IntegrationError, DomainError):  # no enclosure of the flow, or a divisor's bounds reach 0
            return zero, {}, None
        sets = SetsForLoss.from_tube(tube)
        if not (bool(torch.isfinite(sets.lower).all()) and bool(torch.isfinite(sets.upper).all())):
            return zero, {}, None
        return self.loss(sets)

    def update(self, loss: torch.Tensor, record: dict[str, Any]) -> None:
        """One Adam step on ``loss`` (gradient norm clipped)."""
        self.optimizer.zero_grad(set_to_none=True)
        if loss.requires_grad and math.isfinite(record["loss"]):
            loss.backward()
            record["grad_norm"] = float(torch.nn.utils.clip_grad_norm_(self.params, self.table.grad_clip))
            self.optimizer.step()

    def due(self, record: dict[str, Any]) -> bool:
        """Whether to check the controller now: when its sets pass, or when its simulated trajectories pass and the
        last check is ``verify_every`` epochs back (or there was none)."""
        last = int(self.trainer["last_verify"])
        since = self.epoch - last
        if self.trainer.get("best") is not None:  # polishing a verified controller: every verify_every epochs
            return since >= self.table.verify_every
        if record["margin"] >= 0 and since >= max(1, self.table.verify_every // 4):  # not every epoch: a failed
            return True                                                                # check may take minutes
        simulated = record.get("simulated_margin", 0.0) >= 0
        return simulated and (last < 0 or since >= self.table.verify_every)

    def train(self, progress: bool) -> ProblemTrainResult:
        """Run epochs until verified, out of epochs, out of time or interrupted (Ctrl-C: with a checkpoint)."""
        from tqdm import tqdm

        table, history = self.table, []
        if not self.repair and self.epoch == 0 and self.trainer["imitation"] is None:
            use = table.init == "imitate" or (table.init == "auto" and self.inst.has_controller)
            tick = time.perf_counter()
            self.trainer["imitation"] = self._imitate() if use else float("nan")
            self.trainer["seconds"] += time.perf_counter() - tick  # part of the training time
        self.metrics = MetricsLog(self.out / METRICS) if self.out is not None else None
        bar = tqdm(total=table.epochs, initial=self.epoch, disable=not progress, desc=self.inst.name,
                   dynamic_ncols=True, leave=True)
        stopped = self.trainer.get("stopped") or self._limit(False)  # a resumed run with nothing left to do
        began = time.perf_counter() - float(self.trainer["seconds"])
        try:
            with Interrupt() as interrupt:
                while stopped is None:
                    tick = time.perf_counter()
                    loss, record = self.evaluate()
                    if self.due(record) and self.check(record):  # the controller just bounded, before its step
                        stopped = "verified"
                    if stopped is None:
                        self.update(loss, record)
                    self.epoch += 1
                    record["seconds"] = time.perf_counter() - tick
                    history.append(record)
                    if self.metrics is not None:
                        self.metrics.write(json.dumps(record))
                    bar.update(1)
                    bar.set_postfix({"loss": f"{record['loss']:.4g}", "margin": f"{record['margin']:.3g}"},
                                    refresh=False)
                    self.trainer["seconds"] = time.perf_counter() - began
                    if stopped is None:
                        stopped = self._limit(interrupt.requested)
                    if stopped is None and self.epoch % 25 == 0:
                        self.save()
                stopped = self._keep_best(stopped)
                self.trainer["stopped"] = stopped if stopped == "verified" else None  # more epochs may go on
                self.save()
        finally:
            bar.close()
            if self.metrics is not None:
                self.metrics.close()
        inst = with_controller(self.inst, self.policy)
        split = (self.trainer["verification"] or {}).get("split") if stopped == "verified" else None
        if split is not None:  # the verified controller's problem, as its check verified it
            inst.settings.setdefault("verify", {})["split"] = split
        error = self.trainer["imitation"]
        imitated = error is not None and math.isfinite(error)
        start = "repair" if self.repair else ("imitation" if imitated else "random")
        return ProblemTrainResult(inst, self.policy, stopped, self.epoch, float(self.trainer["seconds"]),
                                  self.trainer["verification"], self.closeness(), history, start,
                                  error if imitated else None,
                                  self.trainer.get("imitation_rounds") if imitated else None)

    def _imitate(self) -> float:
        """Fit the new controller to the problem's, then up to ``imitation_rounds`` rounds of dataset aggregation
        while the imitation's simulated trajectories violate the property (a small imitation error can still
        compound over a long horizon: the unicycle's 50 periods); returns the last relative RMS error."""
        table = self.table
        error = imitate(self.policy, self.ref, table.imitation_steps)
        rounds = 0
        starts = simulation_starts(self.inst)  # those of the checks' simulation
        while rounds < table.imitation_rounds and self.ref.controls is not None:
            margin, _ = simulated_margin(with_controller(self.inst, self.policy))
            if margin >= 0:
                break
            self.ref = aggregate(self.ref, self.inst, self.policy, starts)
            error = imitate(self.policy, self.ref, table.imitation_steps)
            rounds += 1
        self.trainer["imitation_rounds"] = rounds
        return error

    def check(self, record: dict[str, Any]) -> bool:
        """Check the current controller (simulation, then sound verification); keep it if it is the fastest to
        verify so far; whether the run is done (verified, and ``polish`` epochs past the first verified one)."""
        self.trainer["last_verify"] = self.epoch
        check = check_controller(self.inst, self.policy, self.table.verify_time, self._split())
        record["check"] = check.summary
        if check.hard is not None:  # train on the starts the check found closest to violating, from now on
            self.starts = torch.cat([self.starts[: self.fixed], check.hard])
        best = self.trainer.get("best")
        if best is None:
            self.trainer["verification"] = check.summary
        if not check.verified:
            return False
        if best is None or check.summary["seconds"] < best["seconds"]:
            self.trainer["best"] = {"epoch": self.epoch, "seconds": check.summary["seconds"],
                                    "policy": copy.deepcopy(self.policy.state_dict())}
            self.trainer["verification"] = check.summary
            check.write(self.out / VERIFICATION if self.out is not None else None)
        if self.trainer.get("polish_until") is None:
            self.trainer["polish_until"] = self.epoch + self.table.polish
        return self.epoch >= self.trainer["polish_until"]

    def _split(self) -> list[int] | None:
        """The grid of ``X_0`` a check starts verification from: the training's cells when it needed more than
        one and the problem's ``[verify]`` table names no ``split`` (splitting from one cell may need far more
        cells than the grid the controller was trained on: double-pendulum-more-robust, 64 cells against 4096)."""
        counts = [int(c) for c in self.trainer["partition"]]
        if math.prod(counts) <= 1 or "split" in self.inst.settings.get("verify", {}):
            return None
        return counts

    def _keep_best(self, stopped: str | None) -> str | None:
        """At the end of a run that verified some controller: that controller (the fastest to verify)."""
        best = self.trainer.get("best")
        if best is None or stopped == "interrupted":
            return stopped
        self.policy.load_state_dict(best["policy"])
        return "verified"

    def _limit(self, interrupted: bool) -> str | None:
        if interrupted:
            return "interrupted"
        if self.epoch >= self.table.epochs:
            return "epochs"
        if float(self.trainer["seconds"]) >= self.table.time_limit:
            return "time-limit"
        return None
