"""The suite's report: our verdict and time per instance next to the published ARCH-COMP 2026 results.

[write_report][reachopt.workflows.arch_comp.report.write_report] writes a Markdown page with the table, one
figure per instance and the reason behind every ``unknown``; the published figures come from
``reachopt/data/arch-comp/published.toml`` (their source is named there).
"""

from __future__ import annotations

import os
import platform
import tomllib
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from .runner import Outcome, versions

__all__ = ["PREAMBLE", "load_average", "published", "run_conditions", "summary_rows", "write_report"]

PREAMBLE = """# ARCH-COMP AINNCS suite

Every instance of the ARCH-COMP AINNCS benchmarks (neural-network control systems) runs from the command line:

```bash
reachopt arch-comp list
reachopt arch-comp run tora-reach-tanh --json out.json --plot out.png --time-limit 600
reachopt arch-comp run all --report docs/arch-comp.md      # this page
```

Each instance is a TOML problem file shipped in `reachopt/data/arch-comp/instances/`, with its network in
`reachopt/data/arch-comp/networks/` (sources in `reachopt/data/arch-comp/SOURCE.md`); the format, and how to run
your own problem with `reachopt verify`, are in [Problem files](how-to/problem-files.md).

**Verdicts are never wrong.** Falsified: a start state in X_0 whose trajectory, re-simulated with scipy's
`solve_ivp` (DOP853) at two tolerances (1e-10 and 1e-12), violates the property by more than 1e-6 in both runs.
Verified: sound reachable sets of every cell of a partition of X_0 (split automatically where a cell fails)
satisfy the property, on the sample-time boxes and, where the property holds at all times, on the enclosures
between samples. For a continuous-time plant the sets come from validated Taylor integration between control
steps (the Taylor polynomial as part of the loop's graph, the remainder an interval over an interval Picard
enclosure; [reachopt.integration][]) and CROWN over the closed loop unrolled over several periods
([reachopt.engine.sampled_chain][]); the substep enclosures between samples come from the same computation. Each
instance's settings (Taylor order and substeps, unrolled periods, initial grid of X_0) are in its `[verify]` table.
Unknown otherwise, with the reason. The search order is: a quick falsification (corners,
centre and 1000 samples of X_0), then reachability with splitting, then, if time is left, an intensive
falsification (4000 samples, gradient search through the simulation, CasADi/IPOPT worst-case search for
discrete-time plants) with a budget of 20 s.

**Conventions** (the problem files state them): ACC feeds the network its raw inputs (the `.mat` network, as NNV
and JuliaReach do; the benchmark's ONNX export subtracts 1 from every input). VCAS normalises its inputs with
`VCAS/Specifications.txt` (means 0, 0, 20; ranges 16000, 5000, 40), as JuliaReach and CORA do, not with the
`.nnet` headers; the advisory is tracked soundly (every advisory whose score can be maximal over a box is
followed, branches with the same advisory are merged), the compliance test is JuliaReach's (rates in ft/min, a
continuing advisory). Output offsets and scales (TORA -10, unicycle -20, heterogeneous TORA x 11) are output maps
of the controller; the unicycle's disturbance w is a fifth, constant state. The plants' equations, and where they
depart from the benchmark's `dynamics*.m` (QUAD), are in [reachopt.systems.arch_comp][].

Times are the analysis only (falsification and reachability), after a one-time process warm-up (first graph
capture, first CROWN pass and, for continuous-time plants, first `solve_ivp` call), as the competition's JuliaReach
scripts run a warm-up first; loading the problem file (with its checks: one evaluation of the plant, the capture of
a continuous-time plant's right-hand side or of a discrete-time loop) is excluded.

## Checking a verdict from the JSON alone

`--json` (of `reachopt arch-comp run` and of `reachopt verify`) writes, besides `boxes` and `enclosures` (hulls over
all cells of X_0, which need not prove anything: for `nav-robust` their hull crosses the obstacle), the key
`cell_sets`, the proof of a verified verdict: one entry per leaf cell of the final partition of X_0 (after
splitting),

```text
"cell_sets": [
  {"x0": [lo, hi],                       the cell
   "boxes": [[lo, hi], ...],             K + 1 boxes: the cell's states at t = k h, k = 0 .. K
   "enclosures": [[lo, hi], ...],        K boxes: its states for t in [k h, (k + 1) h]; [] for discrete time
   "enclosure_pieces": [[[lo, hi], ...], ...]},   optional, per period: boxes covering its pieces
  ...
]
```

with each `lo`, `hi` a list of n numbers; `cell_sets` is `[]` for a falsified or unknown verdict (the sets that
were computed are then in `partial_sets`). Each box is a sound box of the cell's reachable set, the box around its
pieces (VCAS's advisory branches, a period's substep enclosures or, for Taylor-model sets, their time pieces).
Where that box does not prove the property but the pieces do (a path that passes an obstacle's corner within one
period), `box_pieces` / `enclosure_pieces` give, per time, a few boxes covering the pieces (consecutive pieces
merged while they still prove it), each inside that time's box. Numbers are written in Python's shortest
round-trip form: read as the binary64 value each rounds to (Python's `float`, any correctly rounding reader), they
are exactly the boxes computed. The file and the problem file prove the verdict, in exact arithmetic:

1. **Cover**: the union of the cells' `x0` boxes contains X_0 (the `[initial]` numbers, read as binary64).
2. **Per cell**: `x0` lies in `boxes[0]`, and every clause holds on each box it concerns: `boxes[k]` (or every
   box of `box_pieces[k]`, where given) for every sample time `k h` in the clause's window (`at = "final"`: `k =
   K` only) and, for a continuous-time plant and a clause with `continuous = true` (the default), `enclosures[k]`
   (or every box of `enclosure_pieces[k]`) for every period whose open interior `(k h, (k + 1) h)` meets the
   window. Times compare as the decimals written in the problem file (sample 20 of
   period 0.05 is at t = 1). On a box: `inside` holds when `L <= lo` and `hi <= U` on each named coordinate,
   `avoid` when `hi < L` or `lo > U` on some named coordinate, `constraint` when the interval extension of
   `g = lhs - rhs` over the box has a lower bound `>= 0` (`> 0` for a strict constraint).

`tests/test_cell_sets_proof.py` is such a checker, written without reachopt's code (`tomllib`, `json` and
`fractions.Fraction`; the cover by recursive splitting of X_0 at the cells' faces): it re-proves `nav-robust`,
`single-pendulum`, `acc`, `double-pendulum-less-robust` and `vcas-middle-19.5` from their files, and rejects a file
with a cell removed, a box one ulp across the property, the hulls in place of the cells, or a piece moved into the
obstacle or out of its box.
"""

_LETTER = {"verified": "V", "falsified": "F", "unknown": "U"}
UNKNOWN_TIME = ("For an unknown instance, the time is the whole search spent without a verdict (falsification and "
                "reachability with splitting, up to the time limit), not a time to a verdict.")


def load_average() -> tuple[float, float, float] | None:
    """The machine's load average over 1, 5 and 15 minutes (``None`` where the platform has none)."""
    try:
        return os.getloadavg()
    except (AttributeError, OSError):
        return None


def run_conditions(time_limit: float, load_before: tuple[float, float, float] | None,
                   command: str | None = None) -> list[str]:
    """Report lines on how the times were taken: the command, the time limit, the load average before and after."""
    after = load_average()

    def fmt(load: tuple[float, float, float] | None) -> str:
        return "n/a" if load is None else ", ".join(f"{x:.2f}" for x in load)

    lines = [f"Produced by `{command}`." if command else "",
             f"Time limit per instance: {time_limit:g} s. Load average (1, 5, 15 min) of this machine, which other "
             f"jobs share: {fmt(load_before)} before the run, {fmt(after)} after it; the times are wall-clock "
             "under that load."]
    return [line for line in lines if line]


def published() -> dict[str, dict[str, Any]]:
    """The published ARCH-COMP 2026 verdict and times per instance name."""
    from . import DATA

    with (DATA / "published.toml").open("rb") as fh:
        return tomllib.load(fh)


def _fmt(t: Any) -> str:
    return "" if t is None else f"{float(t):.3g}"


def summary_rows(outcomes: Sequence[Outcome]) -> list[dict[str, Any]]:
    """Per outcome: name, our verdict letter and time, the published verdict, CORA and best times, agreement."""
    pub = published()
    rows = []
    for out in outcomes:
        ref = pub.get(out.instance.name, {})
        ours = _LETTER[out.verdict]
        theirs = ref.get("verdict", "")
        best = ref.get("best")
        if ours == "U":
            agree = "no verdict"
        elif theirs in ("V", "F"):
            agree = "same" if ours == theirs else "DIFFERENT"
        else:
            agree = "(published: unknown)"
        rows.append({"instance": out.instance.name, "ours": ours, "seconds": out.seconds, "published": theirs,
                     "cora": ref.get("cora"), "cora_verdict": ref.get("cora_verdict", theirs), "best": best,
                     "best_tool": ref.get("best_tool", ""), "agreement": agree,
                     "ratio": (out.seconds / best) if (best and ours == theirs) else None,
                     "note": ref.get("note", ""), "reason": out.reason,
                     "plant": type(getattr(out.instance, "plant", None)).__name__ if hasattr(out.instance, "plant")
                     else ""})
    return rows


def _table(rows: list[dict[str, Any]]) -> list[str]:
    lines = ["| instance | ARCH-COMP 2026 | ours | our time [s] | CORA [s] | best [s] (tool) | ours / best |",
             "|---|---|---|---|---|---|---|"]
    for r in rows:
        cora = _fmt(r["cora"]) + (f" ({r['cora_verdict']})" if r["cora_verdict"] != r["published"] else "")
        best = f"{_fmt(r['best'])} ({r['best_tool']})" if r["best"] else "none"
        ratio = f"{r['ratio']:.2g}x" if r["ratio"] is not None else ""
        lines.append(f"| `{r['instance']}` | {r['published']} | **{r['ours']}** | {r['seconds']:.3g} | {cora} | "
                     f"{best} | {ratio} |")
    return lines


def _counts(rows: list[dict[str, Any]]) -> list[str]:
    decided = [r for r in rows if r["published"] in ("V", "F")]
    same = sum(r["agreement"] == "same" for r in decided)
    wrong = [r["instance"] for r in rows if r["agreement"] == "DIFFERENT"]
    within = sum(r["ratio"] is not None and r["ratio"] <= 10 for r in decided)
    faster = sum(r["ratio"] is not None and r["cora"] and r["seconds"] < r["cora"] for r in decided)
    out = [f"- Same verdict as ARCH-COMP 2026 on **{same} of {len(decided)}** instances that have a published V or "
           f"F; the others are unknown here, none is different."
           if not wrong else f"- DIFFERENT verdicts on {', '.join(wrong)}: this must not happen; investigate.",
           f"- Within 10x of the best published time: {within} of {len(decided)}; faster than CORA's published "
           f"time: {faster}."]
    return out


def _unknowns(rows: list[dict[str, Any]]) -> list[str]:
    """One item per distinct reason, naming its instances (plant names in a reason are generalised)."""
    groups: dict[str, list[str]] = {}
    for r in rows:
        if r["ours"] == "U":
            reason = r["reason"].replace(r["plant"], "the plant") if r["plant"] else r["reason"]
            groups.setdefault(reason, []).append(r["instance"])
    lines = [f"- {', '.join(f'`{n}`' for n in names)}: {reason}" for reason, names in groups.items()]
    return lines or ["- none"]


def write_report(outcomes: Sequence[Outcome], path: str | Path, images: str | Path | None = None,
                 preamble: str = "", conditions: Sequence[str] = ()) -> Path:
    """Write the Markdown report to ``path`` and one figure per instance into ``images`` (default:
    ``images/arch-comp`` next to the report); returns the report's path. ``conditions``: paragraphs on how the
    times were taken ([run_conditions][reachopt.workflows.arch_comp.report.run_conditions]), after the machine's
    description."""
    from .figures import plot_outcome

    path = Path(path)
    images = Path(images) if images is not None else path.parent / "images" / "arch-comp"
    images.mkdir(parents=True, exist_ok=True)
    rows = summary_rows(outcomes)
    v = versions()
    lines = [preamble.rstrip(), "", "## Results", "",
             f"Measured on this machine: {platform.machine()}, {os.cpu_count()} cores, Python {v['python']}, "
             f"torch {v['torch']}, reachopt {v['reachopt']}, 1 torch thread. The published times were measured on "
             "the competition's machine, a different one: compare orders of magnitude.", ""]
    for paragraph in conditions:
        lines += [paragraph, ""]
    notes = [f"- `{r['instance']}`: {r['note']}." for r in rows if r["note"]]
    lines += [*_table(rows), "", *_counts(rows), "", UNKNOWN_TIME, "", "Notes on the published results:", "",
              *notes, "", "### Why an instance is unknown here", "", *_unknowns(rows)]
    lines += ["", "## Figures", ""]
    for out in outcomes:
        fig = images / f"{out.instance.name}.png"
        plot_outcome(out, fig)
        rel = os.path.relpath(fig, path.parent).replace(os.sep, "/")
        lines += [f"### {out.instance.name}", "", out.instance.description + ".", "",
                  f"![{out.instance.name}]({rel})", ""]
    path.write_text("\n".join(lines).lstrip() + "\n")
    return path
