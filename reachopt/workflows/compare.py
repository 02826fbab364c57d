"""Cross-check verifiers on one problem: widths, volumes, times, and the soundness / ordering checks.

[`compare`][reachopt.workflows.compare.compare] runs every requested verifier on the same closed loop, ``X_0`` and
horizon, in float64, and
checks what must hold:

* **inner inside sound** -- every inner bound (``sampling``, ``nlp``: states really reached) lies inside every
  sound tube, at every step;
* **ordering** -- ``milp ⊆ lp ⊆ crown ⊆ ibp`` and ``alpha-crown ⊆ crown``. These are theorems about one-step
  bounds over the *same* box, so they are checked one step at a time over common boxes (the input box of step
  ``t`` is ``R_{t-1}`` of a reference sound tube: crown's when it ran). On the iterated tubes the pairs that stay
  ordered by monotonicity are checked too (anything ⊆ ``ibp``, ``milp`` and ``milp-unrolled`` ⊆ anything); the
  other pairs can legitimately cross after a few steps and are listed as notes only.

Bound ``a`` lies inside bound ``b`` within tolerance when ``a.lower >= b.lower - tol`` and
``a.upper <= b.upper + tol`` with ``tol = atol + rtol * max(|b|)`` per coordinate (defaults ``1e-6`` each).
Any violation is a SOUNDNESS FAILURE: the report says so loudly, a
[`SoundnessWarning`][reachopt.workflows.compare.SoundnessWarning] is issued, and the case (the pickled closed loop, its
policy ``state_dict``, the system's class name, ``X_0``, horizon, verifiers) is saved to a file that
``reachopt replay FILE`` reruns ([`replay`][reachopt.workflows.compare.replay]). Replay files are pickles: load only
files you trust.
"""

from __future__ import annotations

import datetime as _dt
import logging
import time
import warnings
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import torch

from ..errors import ReachoptError, VerifierRejectedError
from ..parallel import AbstractExecutor, SerialExecutor
from ..sets import Box
from .targets import resolve_target

__all__ = ["Check", "CompareResult", "CompareRow", "SoundnessWarning", "VerifierRun", "compare", "load_case",
           "replay", "resolve_target", "run_verifier"]

DEFAULT_VERIFIERS = ("ibp", "crown", "alpha-crown", "lp", "milp", "sdp", "nlp", "sampling")
ONE_STEP_ORDER = (("milp", "lp"), ("lp", "crown"), ("crown", "ibp"), ("alpha-crown", "crown"))
"""``(tighter, looser)`` pairs ordered on the same input box."""
CASE_FORMAT = "reachopt-compare-case"
LOG = logging.getLogger(__name__)
"""``reachopt.workflows.compare``: with ``verbose``, each verifier's time and the report go here (level INFO); the
library never prints, ``reachopt compare`` prints the report."""


@dataclass
class CompareRow:
    """One verifier at one step: the box, widths, volume, time and status."""

    verifier: str
    step: int
    lower: list[float]
    upper: list[float]
    widths: list[float]
    volume: float
    time: float
    status: str
    sound: bool


@dataclass
class Check:
    """One containment check: ``inner`` inside ``outer`` at ``step``; ``excess`` is the worst violation."""

    kind: str  # "inner-in-sound" | "order-one-step" | "order-tube" | "order-tube-note"
    inner: str
    outer: str
    step: int
    ok: bool
    excess: float
    tol: float

    @property
    def failure(self) -> bool:
        """A violation that counts as a soundness failure (notes never do)."""
        return not self.ok and self.kind != "order-tube-note"

    def describe(self) -> str:
        """One line for reports."""
        rel = {"inner-in-sound": "inner bound inside sound bound", "order-one-step": "one-step ordering",
               "order-tube": "tube ordering", "order-tube-note": "tube ordering (note: not guaranteed)"}[self.kind]
        verdict = "ok" if self.ok else f"VIOLATED by {self.excess:.3g} (tol {self.tol:.1g})"
        return f"step {self.step}: {self.inner} ⊆ {self.outer} [{rel}]: {verdict}"


@dataclass
class CompareResult:
    """Rows per step and verifier, skipped verifiers with reasons, the checks and any saved failure case."""

    problem: dict[str, Any]
    rows: list[CompareRow]
    skipped: dict[str, str]
    checks: list[Check]
    atol: float
    rtol: float
    counterexamples: list[Any] = field(default_factory=list)
    case_file: str | None = None

    @property
    def failures(self) -> list[Check]:
        """Checks that failed (soundness failures)."""
        return [c for c in self.checks if c.failure]

    @property
    def notes(self) -> list[Check]:
        """Iterated-tube order crossings of pairs that are not guaranteed ordered after one step."""
        return [c for c in self.checks if c.kind == "order-tube-note" and not c.ok]

    @property
    def ok(self) -> bool:
        """No soundness failure."""
        return not self.failures

    def verifiers(self) -> list[str]:
        """Names of the verifiers that ran, in order."""
        out: list[str] = []
        for r in self.rows:
            if r.verifier not in out:
                out.append(r.verifier)
        return out

    def widths(self, verifier: str) -> torch.Tensor:
        """Widths ``[T + 1, n]`` of one verifier."""
        return torch.tensor([r.widths for r in self.rows if r.verifier == verifier], dtype=torch.float64)

    def table(self) -> str:
        """A text table: per step and verifier, widths, volume, time and status."""
        n = len(self.rows[0].widths) if self.rows else 0
        names = self.problem.get("state_names") or [f"x{i}" for i in range(n)]
        head = f"{'step':>4}  {'verifier':<13}" + "".join(f"{'w(' + s + ')':>12}" for s in names)
        head += f"{'volume':>12}{'time[s]':>10}  status"
        lines = [head]
        for r in sorted(self.rows, key=lambda r: (r.step, self.verifiers().index(r.verifier))):
            lines.append(f"{r.step:>4}  {r.verifier:<13}" + "".join(f"{w:12.5g}" for w in r.widths)
                         + f"{r.volume:12.5g}{r.time:10.4f}  {r.status}")
        return "\n".join(lines)

    def report(self) -> str:
        """Table, skipped verifiers, checks summary and failures (loud)."""
        out = [f"compare: {self.problem.get('name', '?')}, horizon {self.problem.get('horizon')}, float64; "
               f"containment tolerance atol {self.atol:g} + rtol {self.rtol:g} * |bound|", self.table()]
        for name, reason in self.skipped.items():
            out.append(f"skipped {name}: {reason}")
        out.append(f"checks: {len(self.checks) - len(self.failures) - len(self.notes)} passed, "
                   f"{len(self.failures)} failed, {len(self.notes)} notes")
        out += [f"note: {c.describe()}" for c in self.notes]
        for c in self.counterexamples:
            out.append(f"counterexample ({c.kind} {c.region}, step {c.step}): x0 = {c.x0.tolist()}")
        if self.failures:
            bar = "!" * 72
            out += [bar, f"SOUNDNESS FAILURE: {len(self.failures)} check(s) violated"]
            out += [f"  {c.describe()}" for c in self.failures]
            if self.case_file:
                out.append(f"  case saved to {self.case_file} (rerun: reachopt replay {self.case_file})")
            out.append(bar)
        return "\n".join(out)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dictionary."""
        return {"problem": self.problem, "atol": self.atol, "rtol": self.rtol,
                "rows": [asdict(r) for r in self.rows], "skipped": self.skipped,
                "checks": [asdict(c) | {"failure": c.failure} for c in self.checks],
                "failures": len(self.failures), "case_file": self.case_file,
                "counterexamples": [{"kind": c.kind, "region": c.region, "step": c.step, "x0": c.x0.tolist()}
                                    for c in self.counterexamples]}


# ============================================================================ running
def _instantiate(spec: Any, options: dict[str, dict[str, Any]]) -> tuple[str, Any]:
    from ..engine.registry import get_verifier

    if isinstance(spec, str):
        return spec, get_verifier(spec, **options.get(spec, {}))
    return getattr(spec, "name", type(spec).__name__), get_verifier(spec)


def _run_one(verifier: Any, loop, x0: Box, horizon: int, spec: Any) -> tuple[list[Box], list[float], list[str],
                                                                             list[Any]]:
    from ..engine.tube import reach

    if getattr(verifier, "name", "") == "nlp" and spec is not None:
        from ..verifiers.nlp import worst_case

        v = verifier
        res = worst_case(loop, x0, horizon, starts=v.starts, seed=v.seed, seed_samples=v.seed_samples,
                         max_iter=v.ipopt["ipopt.max_iter"], tol=v.ipopt["ipopt.tol"], spec=spec)
        tube, cex = res.tube, res.counterexamples
    elif hasattr(verifier, "tube"):
        tube, cex = verifier.tube(loop, x0, horizon), []
    else:
        with torch.no_grad():
            tube, cex = reach(loop, x0, horizon, method=verifier), []
    return [b.detach() for b in tube], list(tube.times), list(tube.statuses), cex


def _tol(outer: Box, atol: float, rtol: float) -> torch.Tensor:
    scale = torch.maximum(outer.lower.abs(), outer.upper.abs())
    return atol + rtol * scale


def _check(kind: str, a: str, b: str, step: int, inner: Box, outer: Box, atol: float, rtol: float) -> Check:
    tol = _tol(outer, atol, rtol)
    excess = torch.maximum(outer.lower - inner.lower, inner.upper - outer.upper)
    bad = excess - tol
    return Check(kind, a, b, step, bool((bad <= 0).all()), float(excess.max()), float(tol.max()))


def _sound(verifier: Any) -> bool:
    return bool(getattr(getattr(verifier, "capabilities", None), "sound", True))


def compare(
    target: Any,
    verifiers: Sequence[Any] = DEFAULT_VERIFIERS,
    horizon: int | None = None,
    options: dict[str, dict[str, Any]] | None = None,
    atol: float = 1e-6,
    rtol: float = 1e-6,
    seed: int = 0,
    case_dir: str | Path | None = ".",
    one_step_order: bool = True,
    verbose: bool = False,
    executor: AbstractExecutor | None = None,
) -> CompareResult:
    """Run ``verifiers`` on one problem in float64 and check soundness and ordering.

    Args:
        target: ``(loop, X_0, horizon)``, a run directory, an experiment name or a reach preset name.
        verifiers: registered names (or verifier objects); unknown or rejecting ones are reported as skipped.
        horizon: overrides the target's horizon.
        options: constructor options per verifier name, e.g. ``{"nlp": {"starts": 2}}``.
        atol, rtol: containment tolerance ``atol + rtol * |bound|``.
        seed: policy seed for experiment / preset names.
        case_dir: where a failing case is saved (``None``: never saved).
        one_step_order: also check the ordering one step at a time over common boxes.
        verbose: log each verifier's time and then the report to [`LOG`][reachopt.workflows.compare.LOG] at
            INFO level (the library never prints; the text is ``result.report()``). A soundness failure is
            always issued as a [`SoundnessWarning`][reachopt.workflows.compare.SoundnessWarning].
        executor: runs the verifiers, one unit each (serial by default; see [reachopt.parallel][]); the
            checks are made here once all have finished.

    Returns:
        [`CompareResult`][reachopt.workflows.compare.CompareResult].
    """
    loop, x0, T, spec, name = resolve_target(target, horizon, seed)
    options = options or {}
    units = (executor or SerialExecutor()).map(_verifier_unit, list(verifiers), shared=(options, loop, x0, T, spec),
                                               progress=executor is not None, label="verifiers",
                                               tally=lambda r: "skipped" if isinstance(r, tuple) else "ran")
    tubes, instances, rows, skipped, counterexamples = _gather([u.value for u in units], verbose)
    checks = _tube_checks(tubes, instances, T, atol, rtol)
    if one_step_order:
        checks += _one_step_checks(loop, tubes, instances, atol, rtol)
    problem = {"name": name, "horizon": T, "state_dim": loop.state_dim, "x0": x0.tolist(),
               "state_names": list(loop.system.state_names or ()), "system": type(loop.system).__name__,
               "verifiers": [v if isinstance(v, str) else getattr(v, "name", repr(v)) for v in verifiers]}
    result = CompareResult(problem, rows, skipped, checks, atol, rtol, counterexamples)
    if result.failures and case_dir is not None:
        result.case_file = str(save_case(loop, x0, T, verifiers, options, result, case_dir))
    if verbose:
        LOG.info("%s", result.report())
    if result.failures:
        warnings.warn("SOUNDNESS FAILURE in compare:\n" + result.report(), SoundnessWarning, stacklevel=2)
    return result


class SoundnessWarning(UserWarning):
    """A verifier's bound was violated by a reached state or by the ordering theorems (a bug to report)."""


@dataclass
class VerifierRun:
    """One verifier's tube on the compared problem (a unit of work: independent of the other verifiers)."""

    name: str
    verifier: Any
    boxes: list[Box]
    times: list[float]
    statuses: list[str]
    counterexamples: list[Any]
    seconds: float

    def rows(self) -> list[CompareRow]:
        """One [`CompareRow`][reachopt.workflows.compare.CompareRow] per step."""
        sound = _sound(self.verifier)
        return [CompareRow(self.name, t, box.lower.tolist(), box.upper.tolist(), box.width.tolist(),
                           float(box.volume()), self.times[t - 1] if t else 0.0,
                           self.statuses[t - 1] if t else "X_0", sound) for t, box in enumerate(self.boxes)]


def _gather(runs: list, verbose: bool) -> tuple[dict, dict, list[CompareRow], dict[str, str], list[Any]]:
    """Tubes, verifier instances, rows, skipped verifiers and counterexamples of the verifiers' runs, in order."""
    tubes: dict[str, list[Box]] = {}
    instances: dict[str, Any] = {}
    rows: list[CompareRow] = []
    skipped: dict[str, str] = {}
    counterexamples: list[Any] = []
    for run in runs:
        if isinstance(run, tuple):
            skipped[run[0]] = run[1]
            continue
        counterexamples += run.counterexamples
        tubes[run.name], instances[run.name] = run.boxes, run.verifier
        rows += run.rows()
        if verbose:
            LOG.info("  %s: %.3f s", run.name, run.seconds)
    return tubes, instances, rows, skipped, counterexamples


def _verifier_unit(shared: tuple, v: Any) -> VerifierRun | tuple[str, str]:
    """One verifier as a unit of work: ``shared`` is ``(options, loop, X_0, horizon, spec)``."""
    return run_verifier(v, *shared)


def run_verifier(v: Any, options: dict[str, dict[str, Any]], loop, x0: Box, horizon: int,
                 spec: Any) -> VerifierRun | tuple[str, str]:
    """Run one verifier on the problem: its [`VerifierRun`][reachopt.workflows.compare.VerifierRun], or ``(name,
    reason)`` when it is skipped."""
    try:
        vname, verifier = _instantiate(v, options)
    except (VerifierRejectedError, ImportError) as exc:
        return str(v), str(exc)
    reason = _reason(verifier, loop, x0)
    if reason is not None:
        return vname, reason
    start = time.perf_counter()
    try:
        boxes, times, statuses, cex = _run_one(verifier, loop, x0, horizon, spec)
    except (VerifierRejectedError, ImportError) as exc:
        return vname, str(exc)
    except ReachoptError as exc:
        return vname, f"error: {type(exc).__name__}: {exc}"
    return VerifierRun(vname, verifier, boxes, times, statuses, cex, time.perf_counter() - start)


def _reason(verifier: Any, loop, x0: Box) -> str | None:
    accepts = getattr(verifier, "accepts", None)
    if accepts is None:
        return None
    try:
        return accepts(loop, x0)
    except ReachoptError as exc:
        return f"{type(exc).__name__}: {exc}"


def _tube_checks(tubes: dict[str, list[Box]], inst: dict[str, Any], horizon: int, atol: float,
                 rtol: float) -> list[Check]:
    sound = [n for n in tubes if _sound(inst[n])]
    inner = [n for n in tubes if not _sound(inst[n])]
    checks: list[Check] = []
    ordered = set(ONE_STEP_ORDER)
    for t in range(1, horizon + 1):
        for a in inner:
            for b in sound:
                checks.append(_check("inner-in-sound", a, b, t, tubes[a][t], tubes[b][t], atol, rtol))
        for a in sound:
            for b in sound:
                if a == b:
                    continue
                if b == "ibp" or a in ("milp", "milp-unrolled"):
                    checks.append(_check("order-tube", a, b, t, tubes[a][t], tubes[b][t], atol, rtol))
                elif (a, b) in ordered:
                    checks.append(_check("order-tube-note", a, b, t, tubes[a][t], tubes[b][t], atol, rtol))
    return checks


def _one_step_checks(loop, tubes: dict[str, list[Box]], inst: dict[str, Any], atol: float,
                     rtol: float) -> list[Check]:
    pairs = [(a, b) for a, b in ONE_STEP_ORDER if a in tubes and b in tubes]
    if not pairs:
        return []
    ref = "crown" if "crown" in tubes else next(n for n in tubes if _sound(inst[n]))
    involved = sorted({n for p in pairs for n in p})
    checks: list[Check] = []
    for t in range(1, len(tubes[ref])):
        box = tubes[ref][t - 1]
        one = {}
        for n in involved:
            with torch.no_grad():
                one[n] = inst[n].bounds(loop, box).box.detach()
        for a, b in pairs:
            checks.append(_check("order-one-step", a, b, t, one[a], one[b], atol, rtol))
    return checks


# ============================================================================ cases
def save_case(loop, x0: Box, horizon: int, verifiers: Sequence[Any], options: dict[str, Any],
              result: CompareResult | None, directory: str | Path) -> Path:
    """Save a compare case (pickled loop, policy ``state_dict``, ``X_0``, horizon, verifiers) for replay."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    stamp = _dt.datetime.now().strftime("%Y%m%d-%H%M%S-%f")
    path = directory / f"soundness-failure-{stamp}.pt"
    case = {
        "format": CASE_FORMAT,
        "version": 1,
        "loop": loop,
        "system_class": f"{type(loop.system).__module__}.{type(loop.system).__qualname__}",
        "policy_state_dict": {k: v.detach().clone() for k, v in loop.controller.state_dict().items()},
        "x0": x0.tolist(),
        "horizon": int(horizon),
        "verifiers": list(verifiers),
        "options": options,
        "failures": [asdict(c) for c in (result.failures if result else [])],
    }
    try:
        torch.save(case, path)
    except Exception as exc:  # pickling user code (a lambda step function) can fail in many ways
        raise ReachoptError(f"could not save the failing case to {path}: the loop is not picklable ({exc}); "
                            "define the step function at module level to make it replayable") from exc
    return path


def load_case(path: str | Path) -> dict[str, Any]:
    """Load a case saved by [`save_case`][reachopt.workflows.compare.save_case] (a pickle: only load files you
    trust)."""
    path = Path(path)
    if not path.is_file():
        raise ReachoptError(f"replay file {path} does not exist")
    try:
        case = torch.load(path, weights_only=False)
    except Exception as exc:
        raise ReachoptError(f"could not read replay file {path}: {exc}") from exc
    if not isinstance(case, dict) or case.get("format") != CASE_FORMAT:
        raise ReachoptError(f"{path} is not a reachopt compare case (format {CASE_FORMAT!r})")
    loop = case["loop"]
    loop.controller.load_state_dict(case["policy_state_dict"])
    return case


def replay(path: str | Path, case_dir: str | Path | None = None, verbose: bool = False) -> CompareResult:
    """Rerun the comparison saved in ``path``; returns the new result (failures persist or not; its ``report()``
    says which). ``verbose`` as in [`compare`][reachopt.workflows.compare.compare]."""
    case = load_case(path)
    x0 = Box(case["x0"][0], case["x0"][1], dtype=torch.float64)
    return compare((case["loop"], x0, case["horizon"]), verifiers=case["verifiers"], options=case["options"],
                   case_dir=case_dir, verbose=verbose)
