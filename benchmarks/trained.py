"""Trained (or repaired) controllers for the ARCH-COMP plants, verified from their exported ONNX files.

Run: ``python benchmarks/trained.py [--only nav tora] [--train-time 1800] [--verify-time 300] [--runs runs/trained]
[--report docs/trained.md] [--json trained.json] [--trajectories 10000] [--check-time 120] [--include earlier.json]``.

For each plant (one instance per ARCH-COMP plant other than VCAS): ``reachopt train --problem`` (``repair`` where the
benchmark controller is falsified) until ``verify`` proves it or ``--train-time`` runs out; then the controller is
exported (``reachopt export RUN --onnx --problem``) and the exported problem file is verified by the same verdict
logic as ``reachopt verify`` (falsify, verify with splitting, ``--verify-time`` seconds). Every verified verdict is
re-checked outside the library's reach code: ``--trajectories`` starts in ``X_0`` simulated with scipy's
``solve_ivp`` (DOP853, rtol = atol = 1e-10; the controller held over each period, all starts integrated as one
system), whose states must satisfy the property and lie in the verification's boxes. The benchmark controllers'
verdicts and times are read from ``docs/arch-comp.md`` (its own benchmark run).
"""

from __future__ import annotations

import argparse
import json
import math
import re
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parent.parent
PLANTS = [  # (plant, instance, mode), run in this order
    ("ACC", "acc", "train"), ("TORA", "tora-remain", "train"), ("single pendulum", "single-pendulum", "train"),
    ("NAV", "nav-standard", "train"), ("airplane", "airplane", "repair"),
    ("double pendulum", "double-pendulum-more-robust", "repair"), ("unicycle", "unicycle", "train"),
    ("attitude control", "attitude-control", "train"), ("quadrotor", "quad", "train"),
    ("cartpole", "cartpole", "train"), ("docking", "docking", "train"),
]


def benchmark_results() -> dict[str, tuple[str, str]]:
    """``instance -> (verdict, seconds)`` of the benchmark controllers, from ``docs/arch-comp.md``'s table."""
    rows = re.findall(r"^\| `([^`]+)` \| (\w) \| \*\*(\w)\*\* \| ([^|]+) \|", (ROOT / "docs/arch-comp.md").read_text(),
                      re.MULTILINE)
    return {name: (ours, secs.strip()) for name, _pub, ours, secs in rows}


def scipy_check(inst, outcome, count: int, seed: int = 0) -> dict[str, int]:
    """Simulate ``count`` starts with ``solve_ivp``: property violations, and states outside the outcome's boxes."""
    from scipy.integrate import solve_ivp

    n = inst.initial.dim
    gen = torch.Generator().manual_seed(seed)
    x = (inst.initial.lower + torch.rand(count, n, generator=gen, dtype=torch.float64)
         * (inst.initial.upper - inst.initial.lower)).numpy()
    samples, dense, times = [x.copy()], [], []
    frac = np.arange(1, 9) / 9
    for k in range(inst.steps):
        with torch.no_grad():
            u = inst.controller(torch.as_tensor(x))
        if not inst.continuous:
            with torch.no_grad():
                x = inst.plant.step(torch.as_tensor(x), u).numpy()
            samples.append(x.copy())
            continue

        def f(_t, y, u=u):
            with torch.no_grad():
                return inst.plant.rhs(torch.as_tensor(y.reshape(count, n)), u).numpy().reshape(-1)

        t0 = k * inst.period
        sol = solve_ivp(f, (t0, t0 + inst.period), x.reshape(-1), method="DOP853", rtol=1e-10, atol=1e-10,
                        dense_output=True)
        ts = t0 + frac * inst.period
        dense.append(sol.sol(ts).T.reshape(len(ts), count, n))
        times.append(ts)
        x = sol.y[:, -1].reshape(count, n)
        samples.append(x.copy())
    s = torch.as_tensor(np.stack(samples))
    dt = torch.as_tensor(np.concatenate(times)) if times else None
    dx = torch.as_tensor(np.concatenate(dense)) if dense else None
    margins = inst.prop.trajectory_margins(s, inst.period, dt, dx)
    boxes = outcome.boxes()
    escapes = 0
    for k, (lo, hi) in enumerate(boxes):
        out = (s[k] < torch.tensor(lo) - 1e-9) | (s[k] > torch.tensor(hi) + 1e-9)
        escapes += int(out.any(-1).sum())
    return {"trajectories": count, "violations": int((margins < 0).sum()), "escapes": escapes}


def run_plant(plant: str, name: str, mode: str, args) -> dict:
    """Train or repair, export, verify the export, re-check with scipy."""
    from reachopt.io.onnx_export import export_onnx
    from reachopt.workflows.arch_comp import load_problem, run_instance
    from reachopt.workflows.arch_comp.problem_export import write_problem
    from reachopt.workflows.problem_training import train_problem

    run_dir = Path(args.runs) / name
    start = time.perf_counter()
    result = train_problem(name, run_dir, repair=mode == "repair", overwrite=True, progress=False,
                           time_limit=args.train_time, verify_time=args.check_time)
    row = {"plant": plant, "instance": name, "mode": mode, "trained": result.stopped, "epochs": result.epochs,
           "train_seconds": result.seconds, "wall_seconds": time.perf_counter() - start,
           "closeness": result.closeness, "last_check": result.verification, "start": result.start,
           "imitation_error": result.imitation_error, "imitation_rounds": result.imitation_rounds,
           "train_settings": result.instance.settings.get("train")}
    if result.stopped != "verified":
        return row
    onnx = export_onnx(result.policy, run_dir / f"{name}.onnx", result.instance.initial.dim)
    split = result.instance.settings.get("verify", {}).get("split")
    problem = write_problem(result.instance.source, run_dir / f"{name}.toml", onnx, name=f"{name}-trained",
                            verify={"split": split} if split is not None else None)
    exported = load_problem(problem)
    outcome = run_instance(exported, time_limit=args.verify_time)
    row.update({"verdict": outcome.verdict, "verify_seconds": outcome.seconds, "reason": outcome.reason})
    if outcome.verdict == "verified" and args.trajectories:
        row["scipy"] = scipy_check(exported, outcome, args.trajectories)
    return row


def _start(row: dict) -> str:
    """How the row's controller started (rows of runs before this column: by mode; every ARCH-COMP problem has a
    controller, which ``init = "auto"`` imitates)."""
    start = row.get("start") or ("repair" if row["mode"] == "repair" else "imitation")
    err, rounds = row.get("imitation_error"), row.get("imitation_rounds")
    if start != "imitation" or err is None:
        return start
    return f"imitation ({err:.2g}, {rounds} DAgger)" if rounds else f"imitation ({err:.2g})"


def _runs(rows: list[dict]) -> dict[tuple[str, str], list[str]]:
    """``(command, load) -> instances`` of the rows (a page may merge runs with ``--include``)."""
    out: dict[tuple[str, str], list[str]] = {}
    for r in rows:
        out.setdefault((r.get("command", "?"), str(r.get("load", "?"))), []).append(r["instance"])
    return out


def report(rows: list[dict]) -> str:
    """The Markdown page."""
    base = benchmark_results()
    lines = ["# Trained controllers for the ARCH-COMP plants", "",
             "Generated by `python benchmarks/trained.py` (the commands below); do not edit by hand. One instance per "
             "ARCH-COMP plant other than VCAS. For each plant, a "
             "controller trained for the problem file (`reachopt train --problem`), or the benchmark controller "
             "repaired (`reachopt repair`) where it is falsified, exported as ONNX with its maps folded in, and "
             "verified from the exported files alone (`reachopt verify`). Each verified verdict is re-checked by "
             "trajectories simulated with scipy's `solve_ivp` (DOP853, tolerances 1e-10): *violations* of the "
             "property and *escapes* from the verified boxes, both must be 0.", "",
             "2-core machine, 1 torch thread. Benchmark controllers: `docs/arch-comp.md`. Commands (the load "
             "average before each):", "",
             *[f"- `{c}` (load {ld}): {', '.join(f'`{r}`' for r in names)}" for (c, ld), names in _runs(rows).items()],
             "",
             "| plant | instance | benchmark controller | mode | start | trained | epochs | training [s] | exported: "
             "verdict | verification [s] (benchmark's / ours) | scipy check | change (repair) |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        b = base.get(r["instance"], ("?", "?"))
        check = r.get("scipy")
        check_text = (f"{check['violations']} / {check['escapes']} of {check['trajectories']}" if check else "")
        change = r.get("closeness")
        change_text = f"max {change['max']:.3g}, mean {change['mean']:.3g}" if change else ""
        verdict = {"verified": "**V**", "falsified": "F", "unknown": "U"}.get(r.get("verdict", ""), "")
        secs = f"{r['verify_seconds']:.3g}" if "verify_seconds" in r else ""
        if secs and b[0] == "V" and r.get("verdict") == "verified":
            secs += f" ({float(b[1]) / r['verify_seconds']:.2g})"
        lines.append(f"| {r['plant']} | `{r['instance']}` | {b[0]} ({b[1]} s) | {r['mode']} | {_start(r)} | "
                     f"{r['trained']} | "
                     f"{r['epochs']} | {r['train_seconds']:.0f} | {verdict} | {secs} | {check_text} | "
                     f"{change_text} |")
    verified = sum(r.get("verdict") == "verified" for r in rows)
    lines += ["", f"{verified} of {len(rows)} plants have a trained controller verified from its exported files.",
              "", "*start*: `imitation` (a new `[32, 32]` ReLU network first fitted to the benchmark controller on its "
              "simulated states, with the fit's relative RMS error where recorded; `init = \"auto\"`; `k DAgger`: k "
              "rounds of dataset aggregation, the states the imitation visits labelled by the benchmark controller, "
              "added while its simulated trajectories violated the property; the problem's `[train]` table may set "
              "another architecture), `random`, or "
              "`repair` (the benchmark controller itself). *epochs*: epochs run; 1 means the check of the first epoch, "
              "before any optimiser step, verified. *trained*: `verified` (the run stopped at a verified controller: "
              "the first, or with `polish` the fastest to verify of those it checked), `time-limit` or `epochs` (it "
              "did not get there). *verification*: `reachopt verify`'s time on the exported files, and the benchmark "
              "controller's time divided by it. *scipy check*: violations / escapes of "
              "the trajectories.", ""]
    for r in rows:
        if r.get("train_settings"):
            lines.append(f"- `{r['instance']}`: the problem file's `[train]` table: {r['train_settings']}")
    for r in rows:
        split = (r.get("last_check") or {}).get("split")
        if r.get("trained") == "verified" and split:
            lines.append(f"- `{r['instance']}`: verified from the training's grid of X_0, which the exported problem "
                         f"file names (`[verify] split = {split}`)")
    for r in rows:
        if r.get("trained") != "verified" and r.get("last_check"):
            lines.append(f"- `{r['instance']}`: last check: {r['last_check'].get('reason') or 'not verified'}")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    """Run the selected plants, print one line each, write the report and the JSON."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--only", nargs="+", default=None, help="instance name prefixes (default: all plants)")
    p.add_argument("--train-time", type=float, default=1800.0)
    p.add_argument("--verify-time", type=float, default=300.0, help="seconds to verify the exported files")
    p.add_argument("--check-time", type=float, default=120.0, help="seconds per verification check in training")
    p.add_argument("--runs", default="runs/trained")
    p.add_argument("--trajectories", type=int, default=10000)
    p.add_argument("--report", default=None)
    p.add_argument("--json", default=None)
    p.add_argument("--include", nargs="+", default=[], metavar="JSON",
                   help="rows of earlier runs' --json files, for the plants this run does not run (a long benchmark "
                        "in parts)")
    args = p.parse_args(argv)
    args.command = "python benchmarks/trained.py " + " ".join(argv if argv is not None else sys.argv[1:])
    torch.set_num_threads(1)
    from reachopt.workflows.arch_comp.report import load_average

    load = load_average()
    rows, earlier = [], {r["instance"]: r for f in args.include for r in json.loads(Path(f).read_text())}
    for plant, name, mode in PLANTS:
        if args.only is not None and not any(name.startswith(o) for o in args.only):
            if name in earlier:
                rows.append(earlier[name])
            continue
        row = run_plant(plant, name, mode, args)
        row.update({"command": args.command.strip(), "load": f"{load[0]:.2f}" if load else "?"})
        rows.append(row)
        v = row.get("verdict", "-")
        secs = row.get("verify_seconds", math.nan)
        print(f"{name:30s} {mode:6s} {row['trained']:10s} {row['epochs']:5d} epochs {row['train_seconds']:8.1f} s  "
              f"exported: {v} in {secs:.3g} s  scipy: {row.get('scipy')}  change: {row.get('closeness')}", flush=True)
        if args.json:
            Path(args.json).write_text(json.dumps(rows, indent=1, default=str) + "\n")
    if args.report:
        Path(args.report).write_text(report(rows))
        print(f"report: {args.report}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
