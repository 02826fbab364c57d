"""Certificates of run directories: certify a trained run with its recorded settings, and re-check one.

``certificate.json`` holds the verdict, every box, the settings needed to recompute it (verifier, partition,
invariant-search cells), the policy's hash and the versions.
[check_certificate][reachopt.workflows.certify_run.check_certificate] recomputes all of it from the run directory
and lists any difference.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import torch

from ..certify import DEFAULT_TOLERANCE, certify, check_invariant_boxes
from ..certify.cells import CELLS_PER_TASK
from ..errors import CertificateError, ConfigError
from ..parallel import AbstractExecutor
from ..reach.cells import covers
from ..sets import Box
from ..specs import Invariance, ReachAvoid
from ..training.runs import CERTIFICATE, Run, load_run
from ..verifiers.provenance import check_provenance

__all__ = ["REFINE_MODES", "certify_run", "check_certificate", "derive_spec"]

REFINE_MODES = (False, True, "auto")
"""Values of ``certify_run``'s ``refine``: never, always, or only where the grid certificate fails but no sampled
trajectory violates the spec."""


def derive_spec(run: Run, kind: str | None = None) -> ReachAvoid | Invariance:
    """The run's spec, or the other kind built from its goal, obstacles and horizon.

    An invariance spec derived from reach-avoid searches from ``t_inv = T // 2``.
    """
    spec = run.spec
    if kind is None or kind == spec.kind:
        return spec
    if kind == ReachAvoid.kind:
        return ReachAvoid(spec.goal, spec.obstacles, spec.horizon)
    if kind == Invariance.kind:
        return Invariance(spec.horizon // 2, spec.horizon, spec.goal, spec.obstacles)
    raise ConfigError(f"unknown spec kind {kind!r}; choose 'reach-avoid' or 'invariance'")


def certify_run(run: Run | str | Path, spec: str | None = None, verifier: str = "crown",
                tolerance: float = DEFAULT_TOLERANCE, write: bool = True,
                partition: int | tuple[int, ...] | None = None,
                invariant_partition: int | tuple[int, ...] | None = None,
                invariant_depth: int = 0, refine: bool | str = False, time_limit: float | None = 60.0,
                verifier_options: dict[str, Any] | None = None, cells: Box | None = None,
                progress: bool = False, executor: AbstractExecutor | None = None,
                cells_per_task: int = CELLS_PER_TASK) -> dict[str, Any]:
    """Certify a run directory's policy; writes ``certificate.json`` there when ``write``.

    ``partition`` splits ``X_0`` into a grid of cells bounded separately (default: the training
    partition); ``invariant_partition`` splits candidate invariant boxes into cells (default: the
    experiment's ``cert_partition`` loss option, else none), bisected up to ``invariant_depth`` times where
    they fail. The certificate records them and ``check`` recomputes with the same cells. ``executor`` runs
    the ``X_0`` cells' tasks of ``cells_per_task`` cells each (serial by default; see [reachopt.parallel][]).

    ``refine`` (reach-avoid) searches the cells itself ([refine][reachopt.certify.refine.refine], within
    ``time_limit`` seconds, starting from ``X_0`` whole, with a ``progress`` bar); the certificate lists the
    cells used, the search's summary under ``"refine"`` and, when falsified, the counterexample trajectories.
    ``refine="auto"`` (what ``reachopt train`` does) certifies over the partition first and refines only when that
    certificate of a reach-avoid spec is not verified although every sampled trajectory satisfies the spec (the
    bounds, not the policy, are what failed); the refined certificate then records the first one's partition and
    margins under ``"refine"["first"]``.
    ``cells`` certifies over given cells (how ``check`` recomputes a refined certificate).
    ``verifier_options`` (e.g. ``{"unroll": 6}``) go to the verifier and are recorded.
    """
    if refine not in REFINE_MODES:
        raise ConfigError(f"refine must be one of {REFINE_MODES}, got {refine!r}")
    run = run if isinstance(run, Run) else load_run(run)
    if refine != "auto" and refine:
        return _finish(run, _certify_refined(run, spec, verifier, tolerance, time_limit, verifier_options, progress,
                                             executor, cells_per_task), write)
    if partition is None and cells is None:
        partition = run.experiment.train.partition
    partition = tuple(partition) if isinstance(partition, list) else partition
    if invariant_partition is None:
        invariant_partition = run.experiment.loss.get("cert_partition")  # the cells the policy was trained for
    if isinstance(invariant_partition, list):
        invariant_partition = tuple(invariant_partition)
    cert = certify(run.loop, run.initial_set, derive_spec(run, spec), verifier, partition, tolerance,
                   invariant_partition=invariant_partition, invariant_depth=invariant_depth, cells=cells,
                   verifier_options=verifier_options, executor=executor, progress=progress,
                   cells_per_task=cells_per_task)
    if refine == "auto" and cells is None and _refinable(cert):
        first = {"partition": partition, "verified": False, "seconds": cert["seconds"],
                 "goal_margin": max(cert["goal_margin_per_step"] or [], default=None),
                 "obstacle_margin": min(cert["obstacle_margin_per_step"], default=None)}
        cert = _certify_refined(run, spec, verifier, tolerance, time_limit, verifier_options, progress, executor,
                                cells_per_task)
        cert["refine"]["first"] = first
        cert["seconds"] += first["seconds"]
    return _finish(run, cert, write)


def _refinable(cert: dict[str, Any]) -> bool:
    """Whether refining ``X_0`` could verify what a grid certificate did not: a reach-avoid spec whose sampled
    trajectories all satisfy it (a violating sample would be a counterexample that no refinement removes)."""
    return (cert["spec_kind"] == ReachAvoid.kind and not cert["verified"]
            and bool(cert.get("sampled", {}).get("satisfied")))


def _finish(run: Run, cert: dict[str, Any], write: bool) -> dict[str, Any]:
    """Add the run's identity to a certificate and write it atomically when ``write``."""
    cert = {"verified": cert.pop("verified"), **cert, "experiment": run.experiment.name,
            "system": run.experiment.system,
            "system_kwargs": run.experiment.system_kwargs, "policy_sha256": run.policy_sha256, "epoch": run.epoch}
    if write:
        path = run.path / CERTIFICATE
        tmp = path.with_suffix(".json.tmp")
        tmp.write_text(json.dumps(cert, indent=1))
        tmp.replace(path)
    return cert


def _certify_refined(run: Run, spec: str | None, verifier: str, tolerance: float, time_limit: float | None,
                     verifier_options: dict[str, Any] | None, progress: bool, executor: AbstractExecutor | None,
                     cells_per_task: int) -> dict[str, Any]:
    """Refine ``X_0`` into cells, then certify over exactly those cells (what ``check`` recomputes)."""
    from ..certify.refine import RefineOptions, refine

    target = derive_spec(run, spec)
    if not isinstance(target, ReachAvoid):
        raise ConfigError("--refine supports reach-avoid specs (use --invariant-partition for invariance)")
    start = time.perf_counter()
    found = refine(run.loop, run.initial_set, target, verifier, verifier_options, tolerance,
                   RefineOptions(time_limit=time_limit, progress=progress, cells_per_task=cells_per_task),
                   executor=executor)
    cert = certify(run.loop, run.initial_set, target, verifier, None, tolerance, cells=found.cells,
                   verifier_options=verifier_options, executor=executor, cells_per_task=cells_per_task)
    cert["refine"] = {**found.summary(), "time_limit": time_limit, "heuristic": RefineOptions().heuristic}
    if found.counterexample is not None:
        cert["counterexample"] = found.counterexample
        cert["verified"] = False
    cert["seconds"] = time.perf_counter() - start
    return cert


def _close(a, b, tol: float) -> bool:
    try:
        ta, tb = torch.tensor(a, dtype=torch.float64), torch.tensor(b, dtype=torch.float64)
    except (TypeError, ValueError):
        return False
    return ta.shape == tb.shape and bool(torch.allclose(ta, tb, rtol=1e-9, atol=tol))


def check_certificate(path: str | Path, run_dir: str | Path | None = None) -> list[str]:
    """Recompute a certificate from its run directory; returns the problems found (empty: it checks out).

    Checks the policy hash, system, ``X_0``, spec and verifier against the run, recomputes the boxes
    (for ``lp``, ``sdp`` and ``milp`` that re-solves and recomputes every safe bound) and the verdict, compares
    which bound each side came from ([`check_provenance`][reachopt.verifiers.provenance.check_provenance]), and
    re-verifies a claimed invariant set ``S`` directly (``bound(S) ⊆ S`` and entry).

    Raises:
        CertificateError: the certificate file cannot be read or is not a JSON object.
        CheckpointError: the run directory holds no readable checkpoint.
    """
    path = Path(path)
    try:
        cert = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise CertificateError(f"cannot read certificate {path}: {exc}") from exc
    if not isinstance(cert, dict):
        raise CertificateError(f"certificate {path} is not a JSON object")
    run = load_run(run_dir if run_dir is not None else path.parent)
    problems = []
    expected = {"policy_sha256": run.policy_sha256, "system": run.experiment.system,
                "experiment": run.experiment.name, "horizon": run.horizon}
    for key, value in expected.items():
        if cert.get(key) != value:
            problems.append(f"{key}: certificate says {cert.get(key)!r}, run has {value!r}")
    try:
        spec = derive_spec(run, cert.get("spec_kind"))
    except ValueError as exc:
        return [*problems, str(exc)]
    if cert.get("spec") != json.loads(json.dumps(spec.to_dict())):
        problems.append("spec differs from the run's spec")
    if not _close(cert.get("initial_set"), run.initial_set.tolist(), 0.0):
        problems.append("initial_set differs from the run's X_0")
    tol = cert.get("tolerance")
    if not isinstance(tol, int | float) or not tol >= 0:
        return [*problems, f"tolerance {tol!r} is not a number >= 0"]
    search = cert.get("invariant_search") or {}
    if not isinstance(search, dict):
        return [*problems, f"invariant_search {search!r} is not an object"]
    fresh, trouble = _recompute(run, cert, search, float(tol))
    if trouble:
        return [*problems, trouble]
    for key in ("verified", "goal_step", "statuses", "verifier", "partition"):
        if cert.get(key) != json.loads(json.dumps(fresh.get(key))):  # as stored in JSON (tuples -> lists)
            problems.append(f"{key}: certificate says {cert.get(key)!r}, recomputed {fresh.get(key)!r}")
    if not _close(cert.get("boxes"), fresh["boxes"], 1e-9):
        problems.append("boxes differ from the recomputed reach tube")
    problems += check_provenance(cert.get("bound_provenance"), fresh.get("bound_provenance", []), float(tol))
    if "cells" in cert and not _close(cert["cells"], fresh.get("cells"), 0.0):
        problems.append("cells differ from the recomputed partition of X_0")
    if cert.get("counterexample") is not None:
        problems += _check_counterexample(run, cert["counterexample"])
    if spec.kind == Invariance.kind:
        problems += _check_invariant(run, cert, fresh, spec, float(tol))
    return problems


def _recompute(run: Run, cert: dict[str, Any], search: dict[str, Any], tol: float) -> tuple[dict | None, str | None]:
    """The certificate recomputed with its own settings (grid or listed cells, verifier options), or a problem."""
    cells, trouble = _claimed_cells(cert, run)
    if trouble:
        return None, trouble
    options = cert.get("verifier_options") or {}
    if not isinstance(options, dict):
        return None, f"verifier_options {options!r} is not an object"
    try:
        return certify_run(run, cert.get("spec_kind"), cert.get("verifier", "crown"), tol, write=False,
                           partition=cert.get("partition"), invariant_partition=search.get("partition"),
                           invariant_depth=int(search.get("depth") or 0), verifier_options=options, cells=cells), None
    except (TypeError, ConfigError) as exc:  # verifier options the verifier does not take
        return None, f"cannot recompute with verifier_options {options!r}: {exc}"


def _check_counterexample(run: Run, cex: Any) -> list[str]:
    """Re-simulate a claimed counterexample: its starts lie in X_0 and give the recorded trajectories."""
    try:
        starts = torch.tensor(cex["initial_states"], dtype=torch.float64)
        recorded = torch.tensor(cex["trajectories"], dtype=torch.float64)
    except Exception as exc:  # any malformed record is a failed check
        return [f"counterexample is malformed: {exc}"]
    x0 = run.initial_set.to(torch.float64)
    if starts.dim() != 2 or not bool(x0.contains(starts).all()):
        return ["counterexample starts outside X_0"]
    loop, states = run.loop.to(torch.float64), [starts]
    with torch.no_grad():
        for _ in range(run.horizon):
            states.append(loop(states[-1]))
    if not _close(recorded.tolist(), torch.stack(states, 1).tolist(), 1e-9):
        return ["counterexample trajectories differ from a re-simulation of their initial states"]
    return []


def _claimed_cells(cert: dict[str, Any], run: Run) -> tuple[Box | None, str | None]:
    """The certificate's X_0 cells when they replace a grid partition (checked to cover X_0), or a problem."""
    claimed = cert.get("cells")
    if claimed is None or cert.get("partition") is not None:
        return None, None
    n = run.initial_set.dim
    try:
        t = torch.tensor(claimed, dtype=torch.float64)
        if t.dim() != 3 or t.shape[1:] != (2, n):
            raise ValueError(f"expected [[lower, upper], ...] with {n} entries each, got shape {tuple(t.shape)}")
        cells = Box(t[:, 0], t[:, 1], dtype=torch.float64)
    except Exception as exc:  # any malformed list is a failed check
        return None, f"cells are malformed: {exc}"
    x0 = run.initial_set.to(torch.float64)
    if not x0.contains(cells) or not covers(x0, cells):
        return None, "cells do not cover X_0 exactly (or leave it)"
    return cells, None


def _check_invariant(run: Run, cert, fresh, spec, tol: float) -> list[str]:
    claimed = cert.get("invariant_set")
    if claimed is None:
        return [] if fresh.get("invariant_set") is None else ["certificate omits the invariant set found on recheck"]
    try:
        s = Box(claimed["lower"], claimed["upper"], dtype=torch.float64)
        t = int(claimed["t"])
        part = claimed.get("partition")
        part = tuple(part) if isinstance(part, list) else part
        depth = int(claimed.get("depth", 0))
    except Exception as exc:  # any malformed field is a failed check
        return [f"invariant_set is malformed: {exc}"]
    loop = run.loop.to(torch.float64)
    res = check_invariant_boxes(loop, s.lower[None], s.upper[None], fresh["verifier"], tol, part, depth)
    problems = []
    if not bool(res["ok"][0]):
        problems.append(f"claimed invariant set S fails the invariance check on recheck ({claimed.get('rule')})")
    boxes = fresh["boxes"]
    if not 0 <= t < len(boxes) or not s.contains(Box(torch.tensor(boxes[t][0]) - tol, torch.tensor(boxes[t][1]) + tol,
                                                     validate=False)):
        problems.append(f"R_{t} is not inside the claimed invariant set")
    return problems
