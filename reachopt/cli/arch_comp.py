"""``reachopt arch-comp``: list and run the ARCH-COMP AINNCS instances.

```bash
reachopt arch-comp list
reachopt arch-comp run tora-reach-tanh --json out.json --plot out.png --time-limit 600
reachopt arch-comp run all --report arch-comp.md
reachopt arch-comp run all --workers 2      # instances as units of work on a local Ray instance
```

A run exits with status 0 whenever it reaches a verdict (``unknown`` included); errors (an unknown instance, a
missing or malformed file) are one line ``reachopt: error: ...`` and status 2.
"""

from __future__ import annotations

import argparse

from .options import add_executor_arguments, executor, positive_float, positive_int

HELP = "list or run the ARCH-COMP AINNCS benchmark instances"


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Options of ``reachopt arch-comp``."""
    sub = p.add_subparsers(dest="action", required=True, parser_class=type(p))
    ls = sub.add_parser("list", help="every instance: plant, period, horizon, property")
    ls.add_argument("-v", "--verbose", action="store_true", help="print each instance's description and X_0")
    run = sub.add_parser("run", help="run one instance, or all")
    run.add_argument("name", help="an instance name (see `reachopt arch-comp list`), or 'all'")
    add_run_options(run)
    run.add_argument("--report", metavar="FILE.md", help="write the comparison report (figures next to it)")
    add_executor_arguments(run)


def add_run_options(p: argparse.ArgumentParser) -> None:
    """``--json``, ``--plot``, ``--time-limit``, ``--threads`` (shared with ``reachopt verify``)."""
    p.add_argument("--json", metavar="OUT.json",
                   help="write the verdict, boxes, the sets of each cell of X_0 (cell_sets: the proof of a verified "
                   "verdict), counterexample, settings")
    p.add_argument("--plot", metavar="OUT.png", help="draw the sets over simulated trajectories")
    p.add_argument("--time-limit", type=positive_float, default=600.0, metavar="S",
                   help="seconds for the analysis of one instance (default 600)")
    p.add_argument("--threads", type=positive_int, default=1, help="torch threads (default 1)")


def print_outcome(outcome) -> None:
    """One line: name, verdict, time, and the reason of an unknown."""
    why = f"  ({outcome.reason})" if outcome.verdict == "unknown" and outcome.reason else ""
    print(f"{outcome.instance.name}: {outcome.verdict} in {outcome.seconds:.3g} s{why}", flush=True)


def write_outputs(outcomes: list, args: argparse.Namespace) -> None:
    """The ``--json`` (one object, or a list for several outcomes) and ``--plot`` files, computed with the run's
    torch threads: at more threads each small reduction waits for the other OpenMP threads to be scheduled (about
    8 ms each on a loaded 2-core machine, 0.6 to 1 s for the JSON of a 20-step problem)."""
    import json
    from pathlib import Path

    from ..workflows.arch_comp.runner import json_safe, torch_threads

    with torch_threads(args.threads):
        if args.json:
            data = [json_safe(o.to_json()) for o in outcomes]
            text = json.dumps(data[0] if len(data) == 1 else data, indent=1, allow_nan=False)
            Path(args.json).write_text(text + "\n")
        if getattr(args, "plot", None):
            from ..workflows.arch_comp.figures import plot_outcome

            plot_outcome(outcomes[0], args.plot)


def _list(args: argparse.Namespace) -> int:
    from ..workflows.arch_comp import INSTANCES, load_problem

    for name, path in INSTANCES.items():
        d = load_problem(path, check=False).describe()
        print(f"{name:28s} {d['plant']:18s} n={d['state_dim']:<3d} h={d['period']:<5g} K={d['steps']:<4d} "
              f"T={d['horizon']:<5g} {d['property']}")
        if args.verbose:
            print(f"    {d['description']}; X_0 = {d['initial']}")
    return 0


def run(args: argparse.Namespace) -> int:
    """Run ``reachopt arch-comp``."""
    if args.action == "list":
        return _list(args)
    from ..errors import ConfigError
    from ..workflows.arch_comp import INSTANCES, load_problem, run_instance

    names = list(INSTANCES) if args.name == "all" else [args.name]
    if len(names) > 1 and args.plot:
        raise ConfigError("--plot draws one instance; with 'all', use --report for a figure per instance")
    paths = [INSTANCES[n] for n in names]  # an unknown name fails here, before any work
    from ..workflows.arch_comp.report import load_average

    load = load_average()
    pool = executor(args)  # a missing Ray or an unreachable cluster: one line, before any work
    if pool is None:
        outcomes = []
        for path in paths:
            outcomes.append(run_instance(load_problem(path), args.time_limit, args.threads))
            print_outcome(outcomes[-1])
    else:
        from ..workflows.arch_comp.runner import run_instance_file

        with pool:
            units = pool.map(run_instance_file, [str(p) for p in paths], shared=(args.time_limit, args.threads),
                             progress=True, label="instances", tally=lambda o: o.verdict)
        outcomes = [u.value for u in units]
        for outcome in outcomes:
            print_outcome(outcome)
    write_outputs(outcomes, args)
    if args.report:
        from ..workflows.arch_comp.report import PREAMBLE, run_conditions, write_report

        conditions = run_conditions(args.time_limit, load)
        print(f"report: {write_report(outcomes, args.report, preamble=PREAMBLE, conditions=conditions)}")
    return 0
