"""Float64 certification of trained policies, certificates as JSON, and their independent re-check.

Rules (boxes from iterated one-step bounds of the chosen verifier, CROWN by default):

* reach-avoid: every ``R_t`` (``t = 0..T``) is disjoint from every obstacle and some ``R_t`` lies
  inside the goal (the first such ``t`` is reported);
* invariance: a box ``S`` that is forward invariant, entered by some ``R_t``, with ``R_0..R_t`` and
  ``S`` clear of the obstacles. ``S`` (optionally split into cells) is invariant when each cell is
  either *at rest* (the policy provably outputs exactly 0 there and the system's rest input leaves
  states unchanged, :mod:`reachopt.rest`) or has ``bound(cell) ⊆ S``. Candidates: the late ``R_t``
  (``t >= t_inv``), the hulls ``R_t ∪ .. ∪ R_T``, each enlarged by a few factors, then grown by
  ``S <- hull(S, images)``.

Tolerance: the bounds are computed in float64 without directed rounding. Every computed box is
inflated outward by ``tolerance`` (default 1e-9, far above float64 rounding of these computations)
before it is compared, so each check holds with at least that margin. The rest rule needs the
dead-zone input inside ``[-w + tolerance, w - tolerance]``.
"""

from __future__ import annotations

import json
import platform
import time
from pathlib import Path
from typing import Any

import torch

from .reach import reach, simulate
from .runs import CERTIFICATE, Run, load_run
from .sets import Box
from .specs import Invariance, ReachAvoid

__all__ = [
    "DEFAULT_TOLERANCE",
    "certify",
    "certify_run",
    "check_certificate",
    "check_invariant_boxes",
    "derive_spec",
    "find_invariant_set",
]

DEFAULT_TOLERANCE = 1e-9
"""Outward inflation of every computed box before a check (float64)."""

CERT_ABS_PAD = 1e-3
"""Absolute padding (per side) of candidate invariant boxes, so that a coordinate of zero width can be contained."""

_ENLARGE = (0.0, 0.02, 0.1, 0.3, 1.0)
_GROW_ROUNDS = 4
_REFINE_CANDIDATES = 3
_REFINE_STEPS = (0.1, 0.03, 0.01)
_REFINE_EVALS = 400
_MAX_CELLS = 20_000
_INFO = ("containment_margin", "cells", "rest_cells", "frozen_cells", "rest_margin")


def _versions() -> dict[str, str]:
    from . import __version__

    return {"reachopt": __version__, "torch": torch.__version__, "python": platform.python_version()}


def _inflate(lower: torch.Tensor, upper: torch.Tensor, tol: float) -> tuple[torch.Tensor, torch.Tensor]:
    return lower - tol, upper + tol


def _inside(inner_lo, inner_up, outer_lo, outer_up) -> torch.Tensor:
    return ((inner_lo >= outer_lo) & (inner_up <= outer_up)).all(-1)


def _cells(lower: torch.Tensor, upper: torch.Tensor, partition) -> tuple[torch.Tensor, torch.Tensor]:
    """Grid cells of each candidate ``[N, n]`` -> ``[N, P, n]`` (covering each candidate exactly)."""
    if partition is None:
        return lower[:, None], upper[:, None]
    parts = [Box(lo, up, validate=False).split(partition) for lo, up in zip(lower, upper, strict=True)]
    return torch.stack([c.lower for c in parts]), torch.stack([c.upper for c in parts])


def check_invariant_boxes(loop, lower: torch.Tensor, upper: torch.Tensor, verifier: Any = "crown",
                          tolerance: float = DEFAULT_TOLERANCE,
                          partition: int | tuple[int, ...] | None = None, depth: int = 0) -> dict[str, Any]:
    """Check candidate boxes ``S`` (rows of ``lower, upper``, ``[N, n]``) for forward invariance.

    ``S`` is split into ``partition`` cells (one cell by default). For each cell ``C``, coordinate by
    coordinate, the image is either ``C``'s own interval, when the policy provably rests on a control
    that leaves that coordinate unchanged (:mod:`reachopt.rest`; all coordinates when it rests on every
    control), or the verifier's one-step bound inflated by ``tolerance``. ``S`` is invariant when every
    cell's image lies in ``S``. A cell that fails is bisected along its widest side (relative to ``S``)
    and its halves are checked instead, up to ``depth`` times; the halves cover it exactly.

    Returns tensors per candidate: ``ok``, ``containment_margin`` (over the bounded coordinates of the
    final cells; ``inf`` if none), ``cells`` (number of final cells), ``rest_cells`` (cells at rest on
    every control), ``frozen_cells`` (cells with a frozen coordinate), ``rest_margin`` (smallest
    dead-zone margin a frozen coordinate relies on; ``inf`` if none), the hull of the images
    ``image_lower, image_upper``; and ``rest_rule`` (``None`` if the rest rule applies, else why not).
    """
    c_lo, c_up = _cells(lower, upper, partition)
    N, P, n = c_lo.shape
    cells_lo, cells_up = c_lo.reshape(N * P, n), c_up.reshape(N * P, n)
    owner = torch.arange(N).repeat_interleave(P)
    inf = float("inf")
    acc = {"gap": torch.full((N,), inf, dtype=lower.dtype), "rest_m": torch.full((N,), inf, dtype=lower.dtype),
           "cells": torch.zeros(N, dtype=torch.long), "rest": torch.zeros(N, dtype=torch.long),
           "frozen": torch.zeros(N, dtype=torch.long), "img_lo": lower.clone(), "img_up": upper.clone()}
    ok = torch.ones(N, dtype=torch.bool)
    rule = None
    for level in range(depth + 1):
        r = _cell_check(loop, cells_lo, cells_up, lower[owner], upper[owner], verifier, tolerance)
        rule = r["rest_rule"]
        last = level == depth or bool(r["ok"].all()) or len(cells_lo) > _MAX_CELLS
        final = torch.ones_like(r["ok"]) if last else r["ok"]
        _accumulate(acc, owner[final], {k: v[final] for k, v in r.items() if k != "rest_rule"})
        if last:
            ok[owner[~r["ok"]]] = False
            break
        bad = ~r["ok"]
        rel = (cells_up[bad] - cells_lo[bad]) / (upper[owner[bad]] - lower[owner[bad]]).clamp(min=1e-300)
        dim = rel.argmax(-1)
        lo_b, up_b = cells_lo[bad], cells_up[bad]
        rows = torch.arange(len(dim))
        mid = lo_b[rows, dim] + (up_b[rows, dim] - lo_b[rows, dim]) / 2
        left_up, right_lo = up_b.clone(), lo_b.clone()
        left_up[rows, dim], right_lo[rows, dim] = mid, mid
        cells_lo = torch.cat([lo_b, right_lo])
        cells_up = torch.cat([left_up, up_b])
        owner = torch.cat([owner[bad], owner[bad]])
    return {"ok": ok, "containment_margin": acc["gap"], "cells": acc["cells"], "rest_cells": acc["rest"],
            "frozen_cells": acc["frozen"], "rest_margin": acc["rest_m"], "image_lower": acc["img_lo"],
            "image_upper": acc["img_up"], "rest_rule": rule}


def _cell_check(loop, c_lo, c_up, s_lo, s_up, verifier, tolerance) -> dict[str, Any]:
    """Per cell ``[K, n]`` (with the box ``S`` each belongs to): its image and whether it lies in ``S``."""
    from .rest import deadzone_input_bounds, frozen_coordinates, tighten_by_step_signs
    from .verifiers.registry import get_verifier

    step = get_verifier(verifier).stepper(loop, c_lo.dtype, c_lo.device)
    K, m = c_lo.shape[0], loop.system.control_dim
    with torch.no_grad():
        img = step(Box(c_lo, c_up, validate=False)).box
        dz = deadzone_input_bounds(loop, c_lo, c_up)
    rule = dz if isinstance(dz, str) else None
    i_lo, i_up = _inflate(img.lower, img.upper, tolerance)
    if rule is None:
        (z_lo, z_up), widths = dz
        margins = widths - torch.maximum(z_up, -z_lo)
        i_lo, i_up = tighten_by_step_signs(loop, c_lo, c_up, i_lo, i_up, z_lo, z_up, widths, tolerance)
    else:
        margins = torch.full((K, m), -float("inf"), dtype=c_lo.dtype)
    resting = margins >= tolerance  # [K, m]
    frozen = frozen_coordinates(loop, resting)  # [K, n]
    i_lo = torch.where(frozen, c_lo, i_lo)  # a frozen coordinate keeps the cell's interval
    i_up = torch.where(frozen, c_up, i_up)
    gap = torch.minimum(i_lo - s_lo, s_up - i_up)
    gap = torch.where(frozen, torch.full_like(gap, float("inf")), gap).amin(-1)
    channels = loop.system.rest_channels()
    used = torch.stack([resting.all(-1) | (resting[:, j] & bool(channels.get(j))) for j in range(resting.shape[1])],
                       -1)  # the rest margins a frozen coordinate relies on
    rest_m = torch.where(used, margins, torch.full_like(margins, float("inf"))).amin(-1)
    return {"ok": gap >= 0, "gap": gap, "rest": resting.all(-1), "frozen": frozen.any(-1), "rest_m": rest_m,
            "img_lo": i_lo, "img_up": i_up, "rest_rule": rule}


def _accumulate(acc: dict[str, torch.Tensor], owner: torch.Tensor, r: dict[str, torch.Tensor]) -> None:
    acc["gap"].scatter_reduce_(0, owner, r["gap"], "amin")
    acc["rest_m"].scatter_reduce_(0, owner, r["rest_m"], "amin")
    acc["cells"].index_add_(0, owner, torch.ones_like(owner))
    acc["rest"].index_add_(0, owner, r["rest"].long())
    acc["frozen"].index_add_(0, owner, r["frozen"].long())
    n = r["img_lo"].shape[-1]
    acc["img_lo"].scatter_reduce_(0, owner[:, None].expand(-1, n), r["img_lo"], "amin")
    acc["img_up"].scatter_reduce_(0, owner[:, None].expand(-1, n), r["img_up"], "amax")


def _rule_name(rest_cells: int, frozen_cells: int, cells: int) -> str:
    if frozen_cells == 0:
        return "bound(S) ⊆ S"
    if rest_cells == cells:
        return "at rest"
    return "cells at rest (on some controls) or bound(cell) ⊆ S"


def find_invariant_set(loop, tube: list[Box], spec: Invariance, verifier: Any = "crown",
                       tolerance: float = DEFAULT_TOLERANCE, partition: int | tuple[int, ...] | None = None,
                       depth: int = 0) -> dict[str, Any] | None:
    """Search a forward-invariant box ``S`` (:func:`check_invariant_boxes`) entered by some ``R_t``.

    Candidates: the late ``R_t`` (``t >= t_inv``) and the hulls ``R_t ∪ .. ∪ R_T``, each enlarged by a
    few factors, then grown by ``S <- hull(S, images)``. If none passes, the most promising few are
    refined by a pattern search that moves one face outward at a time (for loops whose invariant boxes
    are not centred on the tube, e.g. a unicycle at rest beyond a diagonal stop line).

    ``partition`` and ``depth`` are the cells and bisections of :func:`check_invariant_boxes` (the
    refinement and the final candidates use ``depth``; the broad search uses none).

    Returns ``{"t", "lower", "upper", "source", "rule", "cells", "rest_cells", "frozen_cells",
    "containment_margin", "rest_margin", "partition", "depth"}`` for the smallest such ``S`` (by volume
    over the positional dims), or ``None``.
    """
    lower = torch.stack([b.lower for b in tube]).detach()
    upper = torch.stack([b.upper for b in tube]).detach()
    T = lower.shape[0] - 1
    cands, sources = [], []
    for t in range(spec.t_inv, T + 1):
        hull = (lower[t:].amin(0), upper[t:].amax(0), f"hull R_{t}..R_{T}")
        for lo, up, name in [(lower[t], upper[t], f"R_{t}"), hull]:
            for f in _ENLARGE:
                for a in (0.0, CERT_ABS_PAD):
                    pad = f * (up - lo) / 2 + a + 2 * tolerance
                    cands.append((lo - pad, up + pad))
                    sources.append(f"{name} enlarged {f:g}" + (f" + {a:g}" if a else ""))
    s_lo = torch.stack([c[0] for c in cands])
    s_up = torch.stack([c[1] for c in cands])
    found = torch.zeros(len(cands), dtype=torch.bool)
    info: dict[str, torch.Tensor] = {}
    for rnd in range(_GROW_ROUNDS + 1):
        res = check_invariant_boxes(loop, s_lo, s_up, verifier, tolerance, partition)
        ok = res["ok"] & ~found
        for key in _INFO:
            info[key] = torch.where(ok, res[key], info[key]) if key in info else res[key]
        found |= ok
        if rnd == _GROW_ROUNDS or bool(found.all()):
            break
        grow = ~found
        s_lo = torch.where(grow[:, None], torch.minimum(s_lo, res["image_lower"]), s_lo)
        s_up = torch.where(grow[:, None], torch.maximum(s_up, res["image_upper"]), s_up)
        sources = [s if found[i] or "grown" in s else s + " grown" for i, s in enumerate(sources)]
    r_lo, r_up = _inflate(lower, upper, tolerance)
    if not bool(found.any()):  # refine the most promising candidates by moving their faces outward
        entered_any = _inside(r_lo[None], r_up[None], s_lo[:, None], s_up[:, None]).any(-1)
        score = torch.where(entered_any, res["containment_margin"], torch.full_like(res["containment_margin"],
                                                                                    -float("inf")))
        for i in score.argsort(descending=True)[:_REFINE_CANDIDATES].tolist():
            if not bool(entered_any[i]):
                break
            out = _refine(loop, s_lo[i], s_up[i], verifier, tolerance, partition, depth)
            if out is not None:
                s_lo[i], s_up[i] = out[0], out[1]
                for key in _INFO:
                    info[key][i] = out[2][key][0]
                found[i] = True
                sources[i] += " refined"
                break
    best = None
    dims = list(loop.system.positional_dims)
    for i in found.nonzero().flatten().tolist():
        entered = _inside(r_lo, r_up, s_lo[i], s_up[i]).nonzero()
        if not len(entered):
            continue
        vol = float((s_up[i] - s_lo[i])[dims].prod())
        if best is None or vol < best[0]:
            best = (vol, i, int(entered[0]))
    if best is None:
        return None
    _, i, t = best
    rest_cells, frozen_cells, cells = (int(info[k][i]) for k in ("rest_cells", "frozen_cells", "cells"))
    return {"t": t, "lower": s_lo[i].tolist(), "upper": s_up[i].tolist(), "source": sources[i],
            "rule": _rule_name(rest_cells, frozen_cells, cells), "partition": partition, "depth": depth,
            "cells": cells,
            "rest_cells": rest_cells, "frozen_cells": frozen_cells,
            "containment_margin": _finite(info["containment_margin"][i]),
            "rest_margin": _finite(info["rest_margin"][i])}


def _refine(loop, lo: torch.Tensor, up: torch.Tensor, verifier: Any, tolerance: float, partition, depth: int
            ) -> tuple[torch.Tensor, torch.Tensor, dict[str, Any]] | None:
    """Pattern search: move one face of ``S`` outward at a time while the worst containment margin improves.

    Faces only move outward, so every ``R_t`` inside ``S`` stays inside. Returns ``(lower, upper, result)``
    once :func:`check_invariant_boxes` passes, else ``None``.
    """
    n = lo.shape[0]
    res = check_invariant_boxes(loop, lo[None], up[None], verifier, tolerance, partition, depth)
    score = float(res["containment_margin"][0])
    evals = 1
    for frac in _REFINE_STEPS:
        while evals < _REFINE_EVALS:
            if bool(res["ok"][0]):
                return lo, up, res
            step = frac * (up - lo).clamp(min=CERT_ABS_PAD)
            t_lo, t_up = lo.repeat(2 * n, 1), up.repeat(2 * n, 1)
            idx = torch.arange(n)
            t_lo[idx, idx] -= step
            t_up[n + idx, idx] += step
            trial = check_invariant_boxes(loop, t_lo, t_up, verifier, tolerance, partition, depth)
            evals += 2 * n
            margins = torch.where(trial["ok"], torch.full_like(trial["containment_margin"], float("inf")),
                                  trial["containment_margin"])
            k = int(margins.argmax())
            if not float(margins[k]) > score:
                break
            lo, up, score = t_lo[k], t_up[k], float(margins[k])
            res = {key: (v[k : k + 1] if isinstance(v, torch.Tensor) else v) for key, v in trial.items()}
    return (lo, up, res) if bool(res["ok"][0]) else None


def _finite(x: torch.Tensor) -> float | None:
    return float(x) if bool(torch.isfinite(x)) else None


def _avoid(spec, lower: torch.Tensor, upper: torch.Tensor, tol: float) -> tuple[bool, list[float]]:
    ra = ReachAvoid(None, spec.obstacles, max(lower.shape[0] - 1, 0))
    res = ra.evaluate((lower, upper), tol=tol)
    return res.satisfied, res.details["obstacle_margin_per_step"]


def certify(loop, initial_set: Box, spec: ReachAvoid | Invariance, verifier: Any = "crown",
            partition: int | tuple[int, ...] | None = None, tolerance: float = DEFAULT_TOLERANCE,
            samples: int = 10_000, invariant_partition: int | tuple[int, ...] | None = None,
            invariant_depth: int = 0) -> dict[str, Any]:
    """Certify ``spec`` for the closed loop from ``initial_set`` in float64; returns the certificate dict.

    ``partition`` splits ``X_0`` into cells for the reach tube; ``invariant_partition`` splits each
    candidate invariant box into cells, which are bisected up to ``invariant_depth`` times where they
    fail (:func:`check_invariant_boxes`).

    ``samples`` trajectories (plus the corners of ``X_0``) are also simulated as a sanity check
    (reported under ``"sampled"``; they prove nothing).
    """
    from .verifiers.registry import get_verifier

    loop = loop.to(torch.float64)
    x0 = initial_set.detach().to(torch.float64)
    v = get_verifier(verifier)
    vname = getattr(v, "name", str(verifier))
    start = time.perf_counter()
    with torch.no_grad():
        tube = reach(loop, x0, spec.horizon, method=v, partition=partition)
    lower = torch.stack([b.lower for b in tube])
    upper = torch.stack([b.upper for b in tube])
    i_lo, i_up = _inflate(lower, upper, tolerance)
    cert: dict[str, Any] = {"spec": spec.to_dict(), "spec_kind": spec.kind, "verifier": vname, "dtype": "float64",
                            "tolerance": tolerance, "horizon": spec.horizon, "partition": partition,
                            "initial_set": x0.tolist(), "boxes": [b.tolist() for b in tube],
                            "statuses": list(tube.statuses)}
    states = simulate(loop, x0, spec.horizon, samples, generator=torch.Generator().manual_seed(0),
                      include_corners=x0.dim <= 12)
    escaped = sum(int((~tube[t].contains(states[t], tol=tolerance)).sum()) for t in range(len(tube)))
    if isinstance(spec, ReachAvoid):
        res = spec.evaluate((i_lo, i_up), tol=0.0)
        sampled = spec.evaluate_trajectories(states)
        cert.update(verified=res.satisfied, goal_step=res.step,
                    obstacle_margin_per_step=res.details["obstacle_margin_per_step"],
                    goal_margin_per_step=res.details["goal_margin_per_step"])
    else:
        inv = find_invariant_set(loop, list(tube), spec, v, tolerance, invariant_partition, invariant_depth)
        ok = inv is not None
        avoid_ok, margins = _avoid(spec, i_lo, i_up, 0.0)
        if ok:
            s_lo, s_up = torch.tensor(inv["lower"]), torch.tensor(inv["upper"])
            avoid_ok, margins = _avoid(spec, i_lo[: inv["t"] + 1], i_up[: inv["t"] + 1], 0.0)
            s_clear, _ = _avoid(spec, s_lo[None], s_up[None], 0.0)
            inv["clear_of_obstacles"] = s_clear
            inv["inside_goal"] = None if spec.goal is None else bool(spec.goal.inside_margin(s_lo, s_up) >= 0)
            avoid_ok = avoid_ok and s_clear
        sampled = spec.evaluate_trajectories(states, None if inv is None else Box(inv["lower"], inv["upper"],
                                                                                   dtype=torch.float64))
        cert.update(verified=bool(ok and avoid_ok), invariant_set=inv, obstacle_margin_per_step=margins,
                    invariant_search={"partition": invariant_partition, "depth": invariant_depth})
    cert["sampled"] = {"n": int(states.shape[1]), "satisfied": sampled.satisfied, "step": sampled.step,
                       "outside_boxes": escaped, **sampled.details}
    cert["seconds"] = time.perf_counter() - start
    cert["versions"] = _versions()
    return cert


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
    raise ValueError(f"unknown spec kind {kind!r}; choose 'reach-avoid' or 'invariance'")


def certify_run(run: Run | str | Path, spec: str | None = None, verifier: str = "crown",
                tolerance: float = DEFAULT_TOLERANCE, write: bool = True,
                partition: int | tuple[int, ...] | None = None,
                invariant_partition: int | tuple[int, ...] | None = None,
                invariant_depth: int = 0) -> dict[str, Any]:
    """Certify a run directory's policy; writes ``certificate.json`` there when ``write``.

    ``partition`` splits ``X_0`` into a grid of cells bounded separately (default: the training
    partition); ``invariant_partition`` splits candidate invariant boxes into cells (default: the
    experiment's ``cert_partition`` loss option, else none), bisected up to ``invariant_depth`` times where
    they fail. The certificate records them and ``check`` recomputes with the same cells.
    """
    run = run if isinstance(run, Run) else load_run(run)
    if partition is None:
        partition = run.experiment.train.partition
    partition = tuple(partition) if isinstance(partition, list) else partition
    if invariant_partition is None:
        invariant_partition = run.experiment.loss.get("cert_partition")  # the cells the policy was trained for
    if isinstance(invariant_partition, list):
        invariant_partition = tuple(invariant_partition)
    cert = certify(run.loop, run.initial_set, derive_spec(run, spec), verifier, partition, tolerance,
                   invariant_partition=invariant_partition, invariant_depth=invariant_depth)
    cert = {"verified": cert.pop("verified"), **cert, "experiment": run.experiment.name,
            "system": run.experiment.system,
            "system_kwargs": run.experiment.system_kwargs, "policy_sha256": run.policy_sha256, "epoch": run.epoch}
    if write:
        path = run.path / CERTIFICATE
        tmp = path.with_suffix(".json.tmp")
        tmp.write_text(json.dumps(cert, indent=1))
        tmp.replace(path)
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
    and the verdict, and re-verifies a claimed invariant set ``S`` directly (``bound(S) ⊆ S`` and entry).
    """
    path = Path(path)
    try:
        cert = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        return [f"cannot read certificate {path}: {exc}"]
    if not isinstance(cert, dict):
        return [f"certificate {path} is not a JSON object"]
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
    fresh = certify_run(run, cert.get("spec_kind"), cert.get("verifier", "crown"), float(tol), write=False,
                        partition=cert.get("partition"),
                        invariant_partition=search.get("partition"), invariant_depth=int(search.get("depth") or 0))
    for key in ("verified", "goal_step", "statuses", "verifier", "partition"):
        if cert.get(key) != json.loads(json.dumps(fresh.get(key))):  # as stored in JSON (tuples -> lists)
            problems.append(f"{key}: certificate says {cert.get(key)!r}, recomputed {fresh.get(key)!r}")
    if not _close(cert.get("boxes"), fresh["boxes"], 1e-9):
        problems.append("boxes differ from the recomputed reach tube")
    if spec.kind == Invariance.kind:
        problems += _check_invariant(run, cert, fresh, spec, float(tol))
    return problems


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
