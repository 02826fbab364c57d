"""Certificates of run directories: certify a trained run with its recorded settings, and re-check one.

``certificate.json`` holds the verdict, every box, the settings needed to recompute it (verifier, partition,
invariant-search cells), the policy's hash and the versions. Only a sound verifier certifies (inner methods such
as ``sampling`` and ``nlp`` are refused), always with the library's tolerance
([DEFAULT_TOLERANCE][reachopt.certify.rules.DEFAULT_TOLERANCE]).
[check_certificate][reachopt.workflows.certify_run.check_certificate] recomputes all of it from the run directory,
trusting nothing in the file, and lists every difference (``reachopt.workflows.certificate_check``; the fields and
the unchecked metadata are listed in ``reachopt.workflows.certificate_fields``).
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

from ..certify import DEFAULT_TOLERANCE, certify
from ..certify.cells import CELLS_PER_TASK
from ..certify.rules import require_sound
from ..errors import CertificateError, ConfigError
from ..parallel import AbstractExecutor
from ..specs import ReachAvoid
from ..training.runs import CERTIFICATE, Run, load_run
from .certificate_check import check_certificate
from .certificate_fields import derive_spec, first_record, run_identity

__all__ = ["REFINE_MODES", "certify_run", "check_certificate", "derive_spec"]

REFINE_MODES = (False, True, "auto")
"""Values of ``certify_run``'s ``refine``: never, always, or only where the grid certificate fails but no sampled
trajectory violates the spec."""


def certify_run(run: Run | str | Path, spec: str | None = None, verifier: str = "crown", write: bool = True,
                partition: int | tuple[int, ...] | None = None,
                invariant_partition: int | tuple[int, ...] | None = None,
                invariant_depth: int = 0, refine: bool | str = False, time_limit: float | None = 60.0,
                verifier_options: dict[str, Any] | None = None, progress: bool = False,
                executor: AbstractExecutor | None = None, cells_per_task: int = CELLS_PER_TASK) -> dict[str, Any]:
    """Certify a run directory's policy; writes ``certificate.json`` there when ``write``.

    ``verifier`` must be sound (``sampling`` and ``nlp`` give inner bounds: they can falsify, never prove); the
    tolerance is the library's ([DEFAULT_TOLERANCE][reachopt.certify.rules.DEFAULT_TOLERANCE]), the one ``check``
    recomputes with.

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
    ``verifier_options`` (e.g. ``{"unroll": 6}``) go to the verifier and are recorded.

    Raises:
        ConfigError: an inner verifier (the message lists the sound ones), a bad ``refine`` or spec kind.
        UnknownVerifierError: an unknown verifier name.
        CertificateError: ``certificate.json`` cannot be written (the message names the file).
    """
    if refine not in REFINE_MODES:
        raise ConfigError(f"refine must be one of {REFINE_MODES}, got {refine!r}")
    require_sound(verifier)  # before any work, refinement included
    run = run if isinstance(run, Run) else load_run(run)
    if refine != "auto" and refine:
        return _finish(run, _certify_refined(run, spec, verifier, time_limit, verifier_options, progress, executor,
                                             cells_per_task), write)
    if partition is None:
        partition = run.experiment.train.partition
    partition = tuple(partition) if isinstance(partition, list) else partition
    if invariant_partition is None:
        invariant_partition = run.experiment.loss.get("cert_partition")  # the cells the policy was trained for
    if isinstance(invariant_partition, list):
        invariant_partition = tuple(invariant_partition)
    cert = certify(run.loop, run.initial_set, derive_spec(run, spec), verifier, partition, DEFAULT_TOLERANCE,
                   invariant_partition=invariant_partition, invariant_depth=invariant_depth,
                   verifier_options=verifier_options, executor=executor, progress=progress,
                   cells_per_task=cells_per_task)
    if refine == "auto" and _refinable(cert):
        first = first_record(cert, partition)
        cert = _certify_refined(run, spec, verifier, time_limit, verifier_options, progress, executor, cells_per_task)
        cert["refine"]["first"] = first
        cert["seconds"] += first["seconds"]
    return _finish(run, cert, write)


def _refinable(cert: dict[str, Any]) -> bool:
    """Whether refining ``X_0`` could verify what a grid certificate did not: a reach-avoid spec whose sampled
    trajectories all satisfy it (a violating sample would be a counterexample that no refinement removes)."""
    return (cert["spec_kind"] == ReachAvoid.kind and not cert["verified"]
            and bool(cert.get("sampled", {}).get("satisfied")))


def _finish(run: Run, cert: dict[str, Any], write: bool) -> dict[str, Any]:
    """Add the run's identity to a certificate and write it atomically when ``write``.

    Raises:
        CertificateError: the file cannot be written (disk full, no permission); the temporary file is removed.
    """
    cert = {"verified": cert.pop("verified"), **cert, **run_identity(run)}
    if write:
        path = run.path / CERTIFICATE
        tmp = path.with_suffix(".json.tmp")
        try:
            tmp.write_text(json.dumps(cert, indent=1))
            tmp.replace(path)
        except BaseException as exc:
            tmp.unlink(missing_ok=True)
            if isinstance(exc, OSError):
                raise CertificateError(f"cannot write certificate {path}: {exc.strerror or exc}") from exc
            raise
    return cert


def _certify_refined(run: Run, spec: str | None, verifier: str, time_limit: float | None,
                     verifier_options: dict[str, Any] | None, progress: bool, executor: AbstractExecutor | None,
                     cells_per_task: int) -> dict[str, Any]:
    """Refine ``X_0`` into cells, then certify over exactly those cells (what ``check`` recomputes)."""
    from ..certify.refine import RefineOptions, refine

    target = derive_spec(run, spec)
    if not isinstance(target, ReachAvoid):
        raise ConfigError("--refine supports reach-avoid specs (use --invariant-partition for invariance)")
    start = time.perf_counter()
    found = refine(run.loop, run.initial_set, target, verifier, verifier_options, DEFAULT_TOLERANCE,
                   RefineOptions(time_limit=time_limit, progress=progress, cells_per_task=cells_per_task),
                   executor=executor)
    cert = certify(run.loop, run.initial_set, target, verifier, None, DEFAULT_TOLERANCE, cells=found.cells,
                   verifier_options=verifier_options, executor=executor, cells_per_task=cells_per_task)
    cert["refine"] = {**found.summary(), "time_limit": time_limit, "heuristic": RefineOptions().heuristic}
    if found.counterexample is not None:
        cert["counterexample"] = found.counterexample
        cert["verified"] = False
    cert["seconds"] = time.perf_counter() - start
    return cert
