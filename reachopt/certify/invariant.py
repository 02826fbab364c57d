"""Forward-invariant boxes: the cell-by-cell invariance check and the search for a certified box ``S``.

A box ``S`` (optionally split into cells) is invariant when each cell is either *at rest* (the policy provably
outputs exactly 0 there and the system's rest input leaves states unchanged, [reachopt.certify.rest][]) or has
``bound(cell) ⊆ S``. Candidates: the late ``R_t`` (``t >= t_inv``), the hulls ``R_t ∪ .. ∪ R_T``, each enlarged
by a few factors, then grown by ``S <- hull(S, images)``; the most promising are refined face by face.
"""

from __future__ import annotations

from typing import Any

import torch

from ..engine.registry import get_verifier
from ..sets import Box
from ..specs import Invariance
from .rest import deadzone_input_bounds, frozen_coordinates, tighten_by_step_signs
from .rules import CERT_ABS_PAD, DEFAULT_TOLERANCE, inflate, inside

__all__ = ["check_invariant_boxes", "find_invariant_set"]

_ENLARGE = (0.0, 0.02, 0.1, 0.3, 1.0)
_GROW_ROUNDS = 4
_REFINE_CANDIDATES = 3
_REFINE_STEPS = (0.1, 0.03, 0.01)
_REFINE_EVALS = 400
_MAX_CELLS = 20_000
_INFO = ("containment_margin", "cells", "rest_cells", "frozen_cells", "rest_margin")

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
    that leaves that coordinate unchanged ([`reachopt.rest`][reachopt.certify.rest]; all coordinates when it rests on
    every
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
    step = get_verifier(verifier, rigorous=True).stepper(loop, c_lo.dtype, c_lo.device)
    K, m = c_lo.shape[0], loop.system.control_dim
    with torch.no_grad():
        img = step(Box(c_lo, c_up, validate=False)).box
        dz = deadzone_input_bounds(loop, c_lo, c_up)
    rule = dz if isinstance(dz, str) else None
    i_lo, i_up = inflate(img.lower, img.upper, tolerance)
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
    """Search a forward-invariant box ``S``
    ([`check_invariant_boxes`][reachopt.certify.invariant.check_invariant_boxes]) entered by some ``R_t``.

    Candidates: the late ``R_t`` (``t >= t_inv``) and the hulls ``R_t ∪ .. ∪ R_T``, each enlarged by a
    few factors, then grown by ``S <- hull(S, images)``. If none passes, the most promising few are
    refined by a pattern search that moves one face outward at a time (for loops whose invariant boxes
    are not centred on the tube, e.g. a unicycle at rest beyond a diagonal stop line).

    ``partition`` and ``depth`` are the cells and bisections of
    [`check_invariant_boxes`][reachopt.certify.invariant.check_invariant_boxes] (the
    refinement and the final candidates use ``depth``; the broad search uses none).

    Returns ``{"t", "lower", "upper", "source", "rule", "cells", "rest_cells", "frozen_cells",
    "containment_margin", "rest_margin", "partition", "depth"}`` for the smallest such ``S`` (by volume
    over the positional dims), or ``None``.
    """
    lower = torch.stack([b.lower for b in tube]).detach()
    upper = torch.stack([b.upper for b in tube]).detach()
    search = _candidates(lower, upper, spec.t_inv, tolerance)
    last = search.grow(loop, verifier, tolerance, partition)
    r_lo, r_up = inflate(lower, upper, tolerance)
    if not bool(search.found.any()):  # refine the most promising candidates by moving their faces outward
        search.refine(loop, last, r_lo, r_up, verifier, tolerance, partition, depth)
    best = search.smallest_entered(r_lo, r_up, list(loop.system.positional_dims))
    if best is None:
        return None
    i, t = best
    info = search.info
    rest_cells, frozen_cells, cells = (int(info[k][i]) for k in ("rest_cells", "frozen_cells", "cells"))
    return {"t": t, "lower": search.lower[i].tolist(), "upper": search.upper[i].tolist(), "source": search.sources[i],
            "rule": _rule_name(rest_cells, frozen_cells, cells), "partition": partition, "depth": depth,
            "cells": cells, "rest_cells": rest_cells, "frozen_cells": frozen_cells,
            "containment_margin": _finite(info["containment_margin"][i]),
            "rest_margin": _finite(info["rest_margin"][i])}


def _candidates(lower: torch.Tensor, upper: torch.Tensor, t_inv: int, tolerance: float) -> _Search:
    """The late ``R_t`` and the hulls ``R_t .. R_T`` (``t >= t_inv``), each enlarged by a few factors."""
    T = lower.shape[0] - 1
    cands, sources = [], []
    for t in range(t_inv, T + 1):
        hull = (lower[t:].amin(0), upper[t:].amax(0), f"hull R_{t}..R_{T}")
        for lo, up, name in [(lower[t], upper[t], f"R_{t}"), hull]:
            for f in _ENLARGE:
                for a in (0.0, CERT_ABS_PAD):
                    pad = f * (up - lo) / 2 + a + 2 * tolerance
                    cands.append((lo - pad, up + pad))
                    sources.append(f"{name} enlarged {f:g}" + (f" + {a:g}" if a else ""))
    return _Search(torch.stack([c[0] for c in cands]), torch.stack([c[1] for c in cands]), sources)


class _Search:
    """Candidate boxes ``S`` (rows of ``lower``, ``upper``), which have passed, and their check results."""

    def __init__(self, lower: torch.Tensor, upper: torch.Tensor, sources: list[str]) -> None:
        self.lower, self.upper, self.sources = lower, upper, sources
        self.found = torch.zeros(len(sources), dtype=torch.bool)
        self.info: dict[str, torch.Tensor] = {}

    def grow(self, loop, verifier, tolerance, partition) -> dict[str, Any]:
        """Check every candidate; grow the failing ones by ``S <- hull(S, images)`` a few rounds."""
        for rnd in range(_GROW_ROUNDS + 1):
            res = check_invariant_boxes(loop, self.lower, self.upper, verifier, tolerance, partition)
            ok = res["ok"] & ~self.found
            for key in _INFO:
                self.info[key] = torch.where(ok, res[key], self.info[key]) if key in self.info else res[key]
            self.found |= ok
            if rnd == _GROW_ROUNDS or bool(self.found.all()):
                return res
            grow = ~self.found[:, None]
            self.lower = torch.where(grow, torch.minimum(self.lower, res["image_lower"]), self.lower)
            self.upper = torch.where(grow, torch.maximum(self.upper, res["image_upper"]), self.upper)
            self.sources = [s if self.found[i] or "grown" in s else s + " grown" for i, s in enumerate(self.sources)]
        return res

    def refine(self, loop, res, r_lo, r_up, verifier, tolerance, partition, depth) -> None:
        """Refine the best-scoring candidates that some ``R_t`` enters, until one passes."""
        entered_any = inside(r_lo[None], r_up[None], self.lower[:, None], self.upper[:, None]).any(-1)
        margin = res["containment_margin"]
        score = torch.where(entered_any, margin, torch.full_like(margin, -float("inf")))
        for i in score.argsort(descending=True)[:_REFINE_CANDIDATES].tolist():
            if not bool(entered_any[i]):
                return
            out = _refine(loop, self.lower[i], self.upper[i], verifier, tolerance, partition, depth)
            if out is not None:
                self.lower[i], self.upper[i] = out[0], out[1]
                for key in _INFO:
                    self.info[key][i] = out[2][key][0]
                self.found[i] = True
                self.sources[i] += " refined"
                return

    def smallest_entered(self, r_lo, r_up, dims: list[int]) -> tuple[int, int] | None:
        """``(candidate, first t with R_t inside)`` of the passing candidate of least positional volume."""
        best = None
        for i in self.found.nonzero().flatten().tolist():
            entered = inside(r_lo, r_up, self.lower[i], self.upper[i]).nonzero()
            if not len(entered):
                continue
            vol = float((self.upper[i] - self.lower[i])[dims].prod())
            if best is None or vol < best[0]:
                best = (vol, i, int(entered[0]))
        return None if best is None else best[1:]


def _refine(loop, lo: torch.Tensor, up: torch.Tensor, verifier: Any, tolerance: float, partition, depth: int
            ) -> tuple[torch.Tensor, torch.Tensor, dict[str, Any]] | None:
    """Pattern search: move one face of ``S`` outward at a time while the worst containment margin improves.

    Faces only move outward, so every ``R_t`` inside ``S`` stays inside. Returns ``(lower, upper, result)``
    once [`check_invariant_boxes`][reachopt.certify.invariant.check_invariant_boxes] passes, else ``None``.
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
