"""``reachopt check``: an independent recomputation of a run's ``certificate.json`` that trusts nothing in the file.

[recheck][reachopt.workflows.certificate_check.recheck] rebuilds the closed loop from the run directory and
recomputes the whole certificate with the library's own rules and tolerance
([DEFAULT_TOLERANCE][reachopt.certify.rules.DEFAULT_TOLERANCE]; a file stating another one is rejected). From the
file it takes only the choices a run cannot tell (its *settings*): the spec kind, a sound verifier and its options,
the ``X_0`` grid or the listed cells (checked to cover ``X_0`` exactly), the invariant search's cells and depth, the
grid a refinement started from, and the initial states of a counterexample (checked to lie in ``X_0``). Everything
else is recomputed and compared field by field
([compare_fields][reachopt.workflows.certificate_fields.compare_fields]): the run's identity, the spec, every box,
status, margin and sampled statistic, the provenance of each bound, the enclosures between samples, the invariant
set (also re-verified directly), the refinement's verdict and cell counts, the counterexample's trajectories (by
re-simulation) and the reason they violate the spec. A field missing or unknown is a problem; so is a setting whose
recomputation does not reproduce the results. Only the fields of
[UNCHECKED_METADATA][reachopt.workflows.certificate_fields.UNCHECKED_METADATA] are not checked, and the report
lists those present. (``settings.cells_per_task``, metadata, only batches the recomputation's cells as the
certificate's were batched.)
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from ..certify.cells import CELLS_PER_TASK
from ..certify.invariant import check_invariant_boxes
from ..certify.loop import certify
from ..certify.refine import CellScorer, trajectory_violation
from ..certify.rules import DEFAULT_TOLERANCE, require_sound
from ..errors import CertificateError, ConfigError, ReachoptError
from ..reach.cells import covers
from ..sets import Box
from ..specs import Invariance, ReachAvoid
from ..training.runs import Run, load_run
from .certificate_fields import (
    UNCHECKED_METADATA,
    as_json,
    compare_fields,
    derive_spec,
    first_record,
    run_identity,
    unchecked_in,
)

__all__ = ["CheckReport", "Settings", "check_certificate", "parse_settings", "recheck"]

IDENTITY = ("experiment", "system", "system_kwargs", "policy_sha256", "epoch")
"""Fields naming the run, compared with the run directory."""

DERIVED = ("spec", "spec_kind", "horizon", "initial_set", "dtype")
"""Fields fixed by the run and the spec kind."""


@dataclass
class CheckReport:
    """What [recheck][reachopt.workflows.certificate_check.recheck] found.

    Attributes:
        path: the certificate file.
        problems: one line per problem, each starting with the field it is about (empty: it checks out).
        unchecked: the unchecked metadata fields present in the file (not recomputed; see
            [UNCHECKED_METADATA][reachopt.workflows.certificate_fields.UNCHECKED_METADATA]).
    """

    path: Path
    problems: list[str]
    unchecked: list[str]

    @property
    def ok(self) -> bool:
        """Whether the certificate checks out."""
        return not self.problems


@dataclass
class Settings:
    """The choices recorded in a certificate that its recomputation uses (validated, never trusted for results)."""

    spec_kind: str
    verifier: str
    verifier_options: dict[str, Any]
    partition: Any = None
    cells: list[Any] | None = None
    invariant_partition: Any = None
    invariant_depth: int = 0
    refine: bool = False
    first: bool = False
    first_partition: Any = None
    counterexample: list[Any] | None = None
    cells_per_task: int = CELLS_PER_TASK

    def names(self) -> list[str]:
        """The certificate fields these settings come from."""
        return ["spec_kind", "verifier", "verifier_options", "partition",
                *(["cells"] if self.cells is not None else []),
                *(["invariant_search"] if self.spec_kind == Invariance.kind else []),
                *(["refine"] if self.first else [])]


def check_certificate(path: str | Path, run_dir: str | Path | None = None) -> list[str]:
    """Recompute a certificate from its run directory; returns the problems found (empty: it checks out).

    Each problem starts with the field it is about. The check trusts nothing in the file (see
    ``reachopt.workflows.certificate_check.recheck``, which also lists the unchecked metadata fields present).

    Raises:
        CertificateError: the certificate file cannot be read or is not a JSON object.
        CheckpointError: the run directory holds no readable checkpoint.
    """
    return recheck(path, run_dir).problems


def recheck(path: str | Path, run_dir: str | Path | None = None) -> CheckReport:
    """Recompute a certificate from its run directory (default: the certificate's folder) and compare every field.

    Raises:
        CertificateError: the certificate file cannot be read or is not a JSON object.
        CheckpointError: the run directory holds no readable checkpoint.
    """
    path = Path(path)
    try:
        cert = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise CertificateError(f"cannot read certificate {path}: {exc}") from exc
    if not isinstance(cert, dict):
        raise CertificateError(f"certificate {path} is not a JSON object")
    run = load_run(run_dir if run_dir is not None else path.parent)
    problems = _tolerance(cert)
    settings, trouble = parse_settings(cert, run)
    skip = set(UNCHECKED_METADATA) | {"tolerance"}
    if settings is None:  # nothing to recompute with: compare what the run alone fixes
        fixed = _fixed(run, cert)
        problems += trouble + compare_fields({k: cert[k] for k in fixed if k in cert}, fixed, skip)
        return CheckReport(path, problems, unchecked_in(cert))
    try:
        fresh = _recompute(run, settings)
    except (ReachoptError, TypeError, ValueError) as exc:  # options the verifier does not take, a rejected problem
        problems.append(f"verifier, verifier_options: cannot recompute with verifier {settings.verifier!r} and "
                        f"options {settings.verifier_options!r}: {exc}")
        return CheckReport(path, problems, unchecked_in(cert))
    if settings.partition is not None and "cells" not in cert and fresh.get("cells"):
        skip.add("cells")  # a grid's cells are listed: name the grid they come from
        problems.append(f"cells: missing from the certificate; its partition {list(_tuple(settings.partition))} "
                        f"splits X_0 into {len(fresh['cells'])} cells, which a certificate lists")
    differing: list[str] = []
    problems += compare_fields(cert, fresh, skip, differing=differing) + _settings_summary(settings, differing)
    problems += _check_invariant(run, cert, fresh, settings)
    return CheckReport(path, problems, unchecked_in(cert))


def _tuple(grid: Any) -> tuple[int, ...]:
    return grid if isinstance(grid, tuple) else (grid,)


def _tolerance(cert: dict[str, Any]) -> list[str]:
    """The library's tolerance is the only one: a file stating another (or none) is rejected."""
    if "tolerance" not in cert:
        return [f"tolerance: missing from the certificate (the library's tolerance is {DEFAULT_TOLERANCE!r})"]
    tol = cert["tolerance"]
    if isinstance(tol, bool) or not isinstance(tol, int | float) or float(tol) != DEFAULT_TOLERANCE:
        return [f"tolerance: certificate says {tol!r}; certificates use the library's tolerance "
                f"{DEFAULT_TOLERANCE!r} (DEFAULT_TOLERANCE), which check never reads from the file"]
    return []


def _fixed(run: Run, cert: dict[str, Any]) -> dict[str, Any]:
    """The fields the run directory fixes (and the spec, when the spec kind is valid), as JSON."""
    out: dict[str, Any] = {**run_identity(run), "horizon": run.horizon, "initial_set": run.initial_set.tolist(),
                           "dtype": "float64"}
    try:
        spec = derive_spec(run, cert.get("spec_kind"))
        out.update(spec=spec.to_dict(), spec_kind=spec.kind)
    except (ConfigError, TypeError):
        pass
    return as_json(out)


def _settings_summary(s: Settings, differing: list[str]) -> list[str]:
    """When recomputed results differ, the settings they were recomputed with are implicated too."""
    plain = set(IDENTITY) | set(DERIVED) | set(s.names())
    tops = [t for t in differing if t not in plain]
    if not tops:
        return []
    used = f"spec_kind={s.spec_kind!r}, verifier={s.verifier!r}, verifier_options={s.verifier_options!r}, " \
           f"partition={s.partition!r}"
    return [f"{', '.join(s.names())}: recomputing with the certificate's settings ({used}) does not reproduce "
            f"its {', '.join(tops)}"]


# ----------------------------------------------------------------------------- settings
def parse_settings(cert: dict[str, Any], run: Run) -> tuple[Settings | None, list[str]]:
    """The certificate's settings, validated (``None`` and the problems when they cannot be used)."""
    problems: list[str] = []
    kind = cert.get("spec_kind", run.spec.kind)
    try:
        kind = derive_spec(run, kind).kind
    except (ConfigError, TypeError) as exc:
        problems.append(f"spec_kind: {exc}")
    stated = cert.get("spec").get("kind") if isinstance(cert.get("spec"), dict) else None
    if stated is not None and stated != kind:
        problems.append(f"spec_kind: certificate says {kind!r}, but its spec is of kind {stated!r}")
    verifier = cert.get("verifier")
    try:
        if not isinstance(verifier, str):
            raise ConfigError(f"{verifier!r} is not a verifier name")
        require_sound(verifier)
    except ReachoptError as exc:  # unknown or inner (sampling, nlp)
        problems.append(f"verifier: {exc}")
    options = cert.get("verifier_options", {})
    if not isinstance(options, dict):
        problems.append(f"verifier_options: {options!r} is not an object")
    elif "unroll" in options:
        _count(options["unroll"], "verifier_options.unroll", problems, least=1)
    n = run.initial_set.dim
    partition = _grid(cert.get("partition"), "partition", n, problems)
    s = Settings(kind, verifier, options, partition)  # type: ignore[arg-type]
    if partition is None and "cells" in cert:
        s.cells = _cells(cert["cells"], run, problems)
    if kind == Invariance.kind:
        search = cert.get("invariant_search", {})
        if not isinstance(search, dict):
            problems.append(f"invariant_search: {search!r} is not an object")
            search = {}
        s.invariant_partition = _grid(search.get("partition"), "invariant_search.partition", n, problems)
        s.invariant_depth = _count(search.get("depth", 0), "invariant_search.depth", problems)
    _refine_settings(cert, s, n, problems)
    if "counterexample" in cert:
        s.counterexample = _starts(cert["counterexample"], run, problems)
    grouping = cert.get("settings", {}).get("cells_per_task") if isinstance(cert.get("settings"), dict) else None
    if isinstance(grouping, int) and not isinstance(grouping, bool) and grouping > 0:
        s.cells_per_task = grouping  # metadata, used only to batch the cells as the certificate did
    return (None, problems) if problems else (s, [])


def _refine_settings(cert: dict[str, Any], s: Settings, n: int, problems: list[str]) -> None:
    """A refined certificate has a ``refine`` record to recompute, and only it lists cells without a grid."""
    ref = cert.get("refine")
    s.refine = ref is not None
    if ref is None and s.cells is not None:
        problems.append("cells, partition, refine: the certificate lists cells without a partition but has no refine "
                        "record (cells without a grid come from a refinement, which records its search)")
    if ref is not None and not isinstance(ref, dict):
        problems.append(f"refine: {ref!r} is not an object")
        return
    if ref is not None and s.cells is None and s.partition is None:
        problems.append("cells: missing from the certificate, whose refine record says X_0 was split into cells")
    if s.refine and s.spec_kind != ReachAvoid.kind:
        problems.append(f"refine, spec_kind: a refinement certifies a reach-avoid spec, not {s.spec_kind!r}")
    ref = ref or {}
    if "first" in ref:
        if not isinstance(ref["first"], dict):
            problems.append(f"refine.first: {ref['first']!r} is not an object")
            return
        s.first, s.first_partition = True, _grid(ref["first"].get("partition"), "refine.first.partition", n, problems)
    if ref.get("status") == "falsified" and "counterexample" not in cert:
        problems.append("counterexample: missing from the certificate, whose refine.status says 'falsified'")


def _count(value: Any, field: str, problems: list[str], least: int = 0) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < least:
        problems.append(f"{field}: {value!r} is not an integer >= {least}")
        return least
    return value


def _grid(value: Any, field: str, n: int, problems: list[str]) -> Any:
    """A grid of cells: ``None``, a positive int, or ``n`` positive ints (as a tuple)."""
    if value is None:
        return None
    ints = value if isinstance(value, list) else [value]
    if not ints or any(isinstance(k, bool) or not isinstance(k, int) or k < 1 for k in ints) or \
            (isinstance(value, list) and len(value) != n):
        problems.append(f"{field}: {value!r} is not a positive cell count or {n} of them")
        return None
    return tuple(value) if isinstance(value, list) else value


def _cells(claimed: Any, run: Run, problems: list[str]) -> list[Any] | None:
    """Listed cells replacing a grid: well formed, inside ``X_0`` and covering it exactly."""
    n = run.initial_set.dim
    try:
        t = torch.tensor(claimed, dtype=torch.float64)
        if t.dim() != 3 or t.shape[1:] != (2, n):
            raise ValueError(f"expected [[lower, upper], ...] with {n} entries each, got shape {tuple(t.shape)}")
        cells = Box(t[:, 0], t[:, 1], dtype=torch.float64)
    except Exception as exc:  # any malformed list is a failed check
        problems.append(f"cells: malformed: {exc}")
        return None
    x0 = run.initial_set.to(torch.float64)
    if not x0.contains(cells) or not covers(x0, cells):
        problems.append("cells: they do not cover X_0 exactly (or leave it)")
        return None
    return t.tolist()


def _starts(cex: Any, run: Run, problems: list[str]) -> list[Any] | None:
    """A counterexample's initial states: a list of states inside ``X_0``."""
    try:
        starts = torch.tensor(cex["initial_states"], dtype=torch.float64)
        if starts.dim() != 2 or starts.shape[1] != run.initial_set.dim:
            raise ValueError(f"initial_states of shape {tuple(starts.shape)}")
    except Exception as exc:  # any malformed record is a failed check
        problems.append(f"counterexample: malformed: {exc}")
        return None
    if not bool(run.initial_set.to(torch.float64).contains(starts).all()):
        problems.append("counterexample: initial_states lie outside X_0")
        return None
    return starts.tolist()


# ----------------------------------------------------------------------------- recomputation
def _recompute(run: Run, s: Settings) -> dict[str, Any]:
    """The certificate recomputed from the run with settings ``s``, laid out as ``certify_run`` writes it (JSON)."""
    spec = derive_spec(run, s.spec_kind)
    cells = None if s.cells is None else _box(s.cells)
    cert = certify(run.loop, run.initial_set, spec, s.verifier, s.partition, DEFAULT_TOLERANCE,
                   invariant_partition=s.invariant_partition, invariant_depth=s.invariant_depth, cells=cells,
                   verifier_options=s.verifier_options, cells_per_task=s.cells_per_task)
    cert = {"verified": cert.pop("verified"), **cert}
    if s.counterexample is not None:
        cert["counterexample"] = _resimulate(run, spec, s.counterexample)
        if cert["counterexample"]["reason"] is not None:
            cert["verified"] = False
    if s.refine:
        cert["refine"] = _refine_record(run, spec, s, cert)
    return as_json({**cert, **run_identity(run)})


def _box(cells: list[Any]) -> Box:
    t = torch.tensor(cells, dtype=torch.float64)
    return Box(t[:, 0], t[:, 1], dtype=torch.float64)


def _resimulate(run: Run, spec: ReachAvoid | Invariance, starts: list[Any]) -> dict[str, Any]:
    """Trajectories from the counterexample's initial states, and why they violate the spec (``None``: they don't)."""
    loop, states = run.loop.to(torch.float64), [torch.tensor(starts, dtype=torch.float64)]
    with torch.no_grad():
        for _ in range(spec.horizon):
            states.append(loop(states[-1]))
    traj = torch.stack(states)  # [T+1, N, n]
    found = trajectory_violation(spec, traj, {}) if isinstance(spec, ReachAvoid) else None
    return {"reason": None if found is None else found["reason"], "initial_states": starts,
            "trajectories": traj.transpose(0, 1).tolist()}


def _refine_record(run: Run, spec: ReachAvoid, s: Settings, cert: dict[str, Any]) -> dict[str, Any]:
    """The recomputable part of ``refine``: each cell scored as the search scores it, the verdict, the first try."""
    cells = _box(cert["cells"]) if cert.get("cells") else Box(run.initial_set.lower[None], run.initial_set.upper[None])
    options = dict(s.verifier_options)
    scorer = CellScorer(run.loop.to(torch.float64), spec, s.verifier, options, DEFAULT_TOLERANCE,
                     cells_per_task=s.cells_per_task)
    clear, goal, _ = scorer.margins(cells)
    goal_step, margin = scorer.combine(clear, goal)
    proven = int((margin >= 0).sum())
    falsified = (cert.get("counterexample") or {}).get("reason") is not None
    record: dict[str, Any] = {"status": "falsified" if falsified else "verified" if proven == margin.numel()
                              else "unknown", "cells": int(margin.numel()), "proven": proven, "goal_step": goal_step}
    if s.first:
        grid = certify(run.loop, run.initial_set, spec, s.verifier, s.first_partition, DEFAULT_TOLERANCE, samples=0,
                       verifier_options=s.verifier_options, cells_per_task=s.cells_per_task)
        record["first"] = first_record(grid, s.first_partition)
    return record


def _check_invariant(run: Run, cert: dict[str, Any], fresh: dict[str, Any], s: Settings) -> list[str]:
    """Re-verify a claimed invariant set ``S`` directly: ``bound(S) ⊆ S`` (by its cells) and ``R_t ⊆ S``."""
    claimed = cert.get("invariant_set")
    if s.spec_kind != Invariance.kind or not isinstance(claimed, dict):
        return []
    try:
        box = Box(claimed["lower"], claimed["upper"], dtype=torch.float64)
        t = int(claimed["t"])
        part = claimed.get("partition")
        part = tuple(part) if isinstance(part, list) else part
        depth = int(claimed.get("depth", 0))
        res = check_invariant_boxes(run.loop.to(torch.float64), box.lower[None], box.upper[None], s.verifier,
                                    DEFAULT_TOLERANCE, part, depth)
    except Exception as exc:  # any malformed field is a failed check
        return [f"invariant_set: malformed: {exc}"]
    problems = []
    if not bool(res["ok"][0]):
        problems.append(f"invariant_set: the claimed S fails the invariance check on recheck ({claimed.get('rule')})")
    boxes, tol = fresh["boxes"], DEFAULT_TOLERANCE
    if not 0 <= t < len(boxes) or not box.contains(Box(torch.tensor(boxes[t][0]) - tol, torch.tensor(boxes[t][1]) + tol,
                                                       validate=False)):
        problems.append(f"invariant_set: R_{t} is not inside the claimed invariant set")
    return problems
