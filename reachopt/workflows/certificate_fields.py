"""The fields of a run directory's ``certificate.json``, and how ``reachopt check`` compares them.

Every field is either recomputed by ``reachopt check`` from the run directory and compared, or listed in
[UNCHECKED_METADATA][reachopt.workflows.certificate_fields.UNCHECKED_METADATA] (how long it took, on which
executor and package versions: facts about the machine that wrote it, which no recomputation can confirm and no
proof depends on). ``check`` prints that list; any other field that is missing, unknown, or differs from its
recomputation is a problem naming the field.

[compare_fields][reachopt.workflows.certificate_fields.compare_fields] walks a certificate and its recomputation
side by side: integers, booleans, strings and ``null`` must be equal, floats must agree to
[CHECK_RTOL][reachopt.certify.rules.CHECK_RTOL] of their field's scale, lists must have the same length and
objects the same keys.
"""

from __future__ import annotations

import json
from typing import Any

from ..certify.rules import numbers_agree
from ..errors import ConfigError
from ..specs import Invariance, ReachAvoid

__all__ = ["UNCHECKED_METADATA", "as_json", "compare_fields", "derive_spec", "first_record", "run_identity",
           "unchecked_in"]

UNCHECKED_METADATA: dict[str, str] = {
    "seconds": "wall time of the certification",
    "settings": "how it ran: the executor, cells per task and each task's seconds (they change no bound)",
    "versions": "package versions of the machine that wrote it",
    "refine.rounds": "rounds of the refinement search (a search statistic; the cells it found are recomputed)",
    "refine.seconds": "wall time of the refinement search",
    "refine.history": "per-round statistics of the refinement search (cells, proven share, seconds)",
    "refine.time_limit": "the refinement search's time budget",
    "refine.heuristic": "how the refinement search chose splits (the cells it found are recomputed)",
    "refine.first.seconds": "wall time of the first, grid certificate that the refinement followed",
}
"""Fields (dotted paths) that ``reachopt check`` does not recompute, with why; every other field is checked."""


def derive_spec(run: Any, kind: str | None = None) -> ReachAvoid | Invariance:
    """The run's spec, or the other kind built from its goal, obstacles and horizon.

    An invariance spec derived from reach-avoid searches from ``t_inv = T // 2``.

    Raises:
        ConfigError: ``kind`` is neither ``"reach-avoid"`` nor ``"invariance"``.
    """
    spec = run.spec
    if kind is None or kind == spec.kind:
        return spec
    if kind == ReachAvoid.kind:
        return ReachAvoid(spec.goal, spec.obstacles, spec.horizon)
    if kind == Invariance.kind:
        return Invariance(spec.horizon // 2, spec.horizon, spec.goal, spec.obstacles)
    raise ConfigError(f"unknown spec kind {kind!r}; choose 'reach-avoid' or 'invariance'")


def run_identity(run: Any) -> dict[str, Any]:
    """The fields naming the run a certificate is about: experiment, system and its arguments, policy hash, epoch."""
    return {"experiment": run.experiment.name, "system": run.experiment.system,
            "system_kwargs": run.experiment.system_kwargs, "policy_sha256": run.policy_sha256, "epoch": run.epoch}


def first_record(cert: dict[str, Any], partition: Any) -> dict[str, Any]:
    """``refine["first"]``: the grid certificate that ``refine="auto"`` tried before refining (partition, verdict,
    seconds, best goal margin, worst obstacle margin)."""
    return {"partition": partition, "verified": bool(cert["verified"]), "seconds": cert.get("seconds"),
            "goal_margin": max(cert.get("goal_margin_per_step") or [], default=None),
            "obstacle_margin": min(cert["obstacle_margin_per_step"], default=None)}


def unchecked_in(cert: dict[str, Any]) -> list[str]:
    """The [UNCHECKED_METADATA][reachopt.workflows.certificate_fields.UNCHECKED_METADATA] fields present in
    ``cert``."""
    found = []
    for path in UNCHECKED_METADATA:
        node: Any = cert
        for key in path.split("."):
            node = node.get(key, _ABSENT) if isinstance(node, dict) else _ABSENT
        if node is not _ABSENT:
            found.append(path)
    return found


_ABSENT = object()


def as_json(value: Any) -> Any:
    """``value`` as it reads back from a JSON file (tuples become lists, keys strings)."""
    return json.loads(json.dumps(value))


def _short(value: Any, width: int = 70) -> str:
    text = json.dumps(value)
    return text if len(text) <= width else text[: width - 3] + "..."


def _group(path: str) -> str:
    """The field a number belongs to for its scale: the path without list positions."""
    out, depth = [], 0
    for ch in path:
        depth += ch == "["
        if depth == 0:
            out.append(ch)
        depth -= ch == "]"
    return "".join(out)


def _is_number(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


class _Walk:
    """One side-by-side walk of a certificate and its recomputation, collecting ``(top field, message)``."""

    def __init__(self, fresh: Any, skip: set[str]) -> None:
        self.skip, self.found, self.scales = skip, [], {}
        self.differing: dict[str, None] = {}  # top-level fields with a value that differs (not missing or unknown)
        self._scale("", fresh)

    def _scale(self, path: str, v: Any) -> None:
        if isinstance(v, dict):
            for k, x in v.items():
                self._scale(f"{path}.{k}" if path else k, x)
        elif isinstance(v, list):
            for i, x in enumerate(v):
                self._scale(f"{path}[{i}]", x)
        elif isinstance(v, float) and abs(v) < float("inf"):
            g = _group(path)
            self.scales[g] = max(self.scales.get(g, 0.0), abs(v))

    def add(self, path: str, message: str, differs: bool = True) -> None:
        top = path.split(".")[0].split("[")[0]
        self.found.append((top, f"{path}: {message}"))
        if differs:
            self.differing.setdefault(top)

    def walk(self, path: str, a: Any, b: Any) -> None:
        if isinstance(b, dict):
            self._object(path, a, b)
        elif isinstance(b, list):
            if not isinstance(a, list) or len(a) != len(b):
                what = f"{len(a)} entries" if isinstance(a, list) else _short(a)
                self.add(path, f"certificate has {what}, recomputed {len(b)} entries")
                return
            for i, (x, y) in enumerate(zip(a, b, strict=True)):
                self.walk(f"{path}[{i}]", x, y)
        elif not self._leaf_agrees(path, a, b):
            self.add(path, f"certificate says {_short(a)}, recomputed {_short(b)}")

    def _object(self, path: str, a: Any, b: dict) -> None:
        if not isinstance(a, dict):
            self.add(path, f"certificate says {_short(a)}, recomputed an object {_short(b)}")
            return
        for k, y in b.items():
            p = f"{path}.{k}" if path else k
            if p in self.skip:
                continue
            if k not in a:
                self.add(p, f"missing from the certificate (recomputed {_short(y)})", differs=p != k)
            else:
                self.walk(p, a[k], y)
        for k in a:
            p = f"{path}.{k}" if path else k
            if k not in b and p not in self.skip:
                self.add(p, "unknown field (the recomputed certificate has no such field)", differs=p != k)

    def _leaf_agrees(self, path: str, a: Any, b: Any) -> bool:
        if isinstance(b, bool) or b is None or isinstance(b, str):
            return type(a) is type(b) and a == b
        if not _is_number(a):
            return False
        if isinstance(b, int):  # counts, steps, epochs: exactly, and as integers
            return isinstance(a, int) and a == b
        return numbers_agree(float(a), float(b), self.scales.get(_group(path), 0.0))


def compare_fields(claimed: dict[str, Any], fresh: dict[str, Any], skip: set[str] | None = None,
                   per_field: int = 3, differing: list[str] | None = None) -> list[str]:
    """Problems where ``claimed`` (a certificate as read) differs from ``fresh`` (its recomputation, as JSON).

    Each message starts with the dotted path of the field (``boxes[3][1][0]: certificate says ..., recomputed
    ...``); at most ``per_field`` messages per top-level field, then a count of the rest. ``skip``: paths not
    compared on either side (default: [UNCHECKED_METADATA][reachopt.workflows.certificate_fields.UNCHECKED_METADATA]).
    ``differing``, when given, receives the top-level fields present on both sides whose values differ.
    """
    w = _Walk(fresh, set(UNCHECKED_METADATA) if skip is None else skip)
    w.walk("", claimed, fresh)
    if differing is not None:
        differing.extend(w.differing)
    shown: dict[str, int] = {}
    problems = []
    for top, message in w.found:
        shown[top] = shown.get(top, 0) + 1
        if shown[top] <= per_field:
            problems.append(message)
    problems += [f"{top}: {n - per_field} more difference(s)" for top, n in shown.items() if n > per_field]
    return problems
