"""Where the wall time of ``reachopt verify FILE.toml`` goes, stage by stage, for a few shipped instances.

    python benchmarks/bench_verify_startup.py [--instance vcas-middle-25.5] [--runs 2] [--time-limit 60]
                                              [--root /tmp/base] [--root .]

Each run is a fresh process that does what ``reachopt verify`` does, with a ``time.perf_counter`` checkpoint after
each stage: interpreter start (until the first line of the child runs), ``import torch``, the command line's
imports (``reachopt.cli.main`` and every subcommand's module, as ``build_parser`` imports them), loading the
problem file, the first graph capture of the loop (zero where loading already captured it), the process warm-up
(``warm_up``: ``run_instance``'s time outside ``Outcome.seconds``), the analysis (falsification, verification and
the rest of ``Outcome.seconds``), writing the ``--json`` document, and the interpreter's exit. A second process
per run runs the real command line (``reachopt.cli.main.main(["verify", FILE, "--json", OUT])``): the total a
user waits. With several ``--root`` (checkouts of the package, e.g. ``git worktree add /tmp/base HEAD`` for the
previous commit), the runs of each alternate, so that a loaded machine slows all alike; the load average is
printed before every run.
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
INSTANCES = ("vcas-middle-25.5", "double-pendulum-more-robust", "single-pendulum")
STAGES = ("interpreter", "import torch", "cli imports", "load problem", "first capture", "warm-up", "falsify",
          "verify", "rest of analysis", "json", "exit")

CHILD = """
import time, json, sys
t_start = time.time()
marks = [("start", time.perf_counter())]
def mark(name):
    marks.append((name, time.perf_counter()))
import torch
mark("import torch")
from reachopt.cli.main import build_parser
build_parser()
mark("cli imports")
import argparse, tempfile, os
from reachopt.cli.arch_comp import write_outputs
from reachopt.workflows.arch_comp import INSTANCES, load_problem
from reachopt.workflows.arch_comp.runner import run_instance
inst = load_problem(INSTANCES[{name!r}])
mark("load problem")
loop = getattr(inst, "loop", None)
if loop is not None:
    loop.enclosure_graph if inst.continuous else loop.graph
mark("first capture")
out = run_instance(inst, {limit!r}, 1)
mark("analysis")
with tempfile.TemporaryDirectory() as tmp:
    write_outputs([out], argparse.Namespace(json=os.path.join(tmp, "out.json"), plot=None, threads=1))
mark("json")
fals = out.falsification.seconds if out.falsification else 0.0
ver = out.verification.seconds if out.verification else 0.0
print(json.dumps({{"t_start": t_start, "marks": marks, "verdict": out.verdict, "seconds": out.seconds,
                  "falsify": fals, "verify": ver}}))
sys.stdout.flush()
"""

CLI = ("import sys\nimport torch\nfrom reachopt.cli.main import main\n"
       "sys.exit(main(['verify', sys.argv[1], '--json', sys.argv[2], '--time-limit', sys.argv[3]]))")


def _env(root: Path) -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": str(root)}


def staged(root: Path, name: str, limit: float) -> dict[str, float]:
    """Seconds of each of :data:`STAGES` in one fresh process of ``root``'s package, plus the verdict."""
    t0 = time.time()
    code = CHILD.format(name=name, limit=limit)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=_env(root), cwd=root)
    t_end = time.time()
    if out.returncode != 0:
        raise SystemExit(f"{root}: the child failed on {name}:\n{out.stderr[-3000:]}")
    data = json.loads(out.stdout.strip().splitlines()[-1])
    marks = dict(data["marks"])
    names = [m for m, _ in data["marks"]]
    step = {b: marks[b] - marks[a] for a, b in itertools.pairwise(names)}
    rest = data["seconds"] - data["falsify"] - data["verify"]
    res = {"interpreter": data["t_start"] - t0, "import torch": step["import torch"], "cli imports":
           step["cli imports"], "load problem": step["load problem"], "first capture": step["first capture"],
           "warm-up": step["analysis"] - data["seconds"], "falsify": data["falsify"], "verify": data["verify"],
           "rest of analysis": rest, "json": step["json"]}
    res["exit"] = (t_end - t0) - sum(res.values())
    res["total"] = t_end - t0
    res["analysis (Outcome.seconds)"] = data["seconds"]
    res["verdict"] = data["verdict"]
    return res


def cli_total(root: Path, name: str, limit: float) -> float:
    """Wall seconds of ``reachopt verify FILE --json OUT`` for the shipped instance ``name`` (a fresh process)."""
    path = root / "reachopt" / "data" / "arch-comp" / "instances" / f"{name}.toml"
    code = CLI
    with tempfile.TemporaryDirectory() as tmp:
        t = time.perf_counter()
        out = subprocess.run([sys.executable, "-c", code, str(path), str(Path(tmp) / "out.json"), str(limit)],
                             capture_output=True, text=True, env=_env(root), cwd=root)
        total = time.perf_counter() - t
    if out.returncode != 0:
        raise SystemExit(f"{root}: reachopt verify {name} failed:\n{out.stderr[-3000:]}")
    return total


def _loadavg() -> str:
    return Path("/proc/loadavg").read_text().strip() if Path("/proc/loadavg").exists() else "n/a"


def main() -> None:
    """Command line entry point."""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--instance", action="append", help=f"a shipped instance (default: {', '.join(INSTANCES)})")
    parser.add_argument("--runs", type=int, default=2)
    parser.add_argument("--time-limit", type=float, default=60.0)
    parser.add_argument("--root", action="append", type=Path, help="a checkout of the package (default: this one)")
    args = parser.parse_args()
    roots = [r.resolve() for r in (args.root or [HERE.parent])]
    variants = [(r, False) for r in roots]
    label = {v: str(v[0])[-14:] for v in variants}
    names = args.instance or list(INSTANCES)
    print(f"{os.cpu_count()} cores; load average before: {_loadavg()}")
    results: dict[tuple, list[dict]] = {(n, v): [] for n in names for v in variants}
    for i in range(args.runs):
        for name in names:
            for v in variants:
                load = _loadavg()
                res = staged(v[0], name, args.time_limit)
                res["cli total"] = cli_total(v[0], name, args.time_limit)
                results[(name, v)].append(res)
                print(f"run {i + 1} {name} [{label[v]}]: staged {res['total']:.2f} s, cli {res['cli total']:.2f} s, "
                      f"{res['verdict']} (load average {load})", flush=True)
    for name in names:
        print(f"\n{name}: median seconds over {args.runs} run(s)")
        print(f"{'stage':28s}" + "".join(f"{label[v]:>20s}" for v in variants))
        for stage in (*STAGES, "total", "cli total", "analysis (Outcome.seconds)"):
            row = [sorted(x[stage] for x in results[(name, v)])[len(results[(name, v)]) // 2] for v in variants]
            print(f"{stage:28s}" + "".join(f"{val:20.3f}" for val in row))
    print(f"\nload average after: {_loadavg()}")


if __name__ == "__main__":
    main()
