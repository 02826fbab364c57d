"""The whole ARCH-COMP AINNCS suite: every instance's verdict and time, the report with figures.

Run: ``python benchmarks/arch_comp.py [--only vcas tora] [--time-limit 600] [--report docs/arch-comp.md]
[--json arch-comp.json] [--check]``. The same as ``reachopt arch-comp run all --report ...``, with a selection by
name prefix. ``--check`` then checks every verdict independently, after its timed run (the checks of
``tests/test_arch_comp_suite.py``): trajectories simulated with scipy from X_0 stay in every box and enclosure of a
verified instance, and a falsified instance's counterexample, re-simulated, violates the property.
Every verdict is checked against the published one: a verified instance published as falsified (or the
reverse) stops the script with an error; unknown is allowed (it says why).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from reachopt.workflows.arch_comp import INSTANCES, instance, run_instance
from reachopt.workflows.arch_comp.report import PREAMBLE, load_average, published, run_conditions, write_report
from reachopt.workflows.arch_comp.runner import json_safe


def main(argv: list[str] | None = None) -> int:
    """Run the selected instances; write the report and the JSON results."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--only", nargs="+", default=None, help="instance name prefixes (default: all)")
    p.add_argument("--time-limit", type=float, default=600.0)
    p.add_argument("--report", default=None, help="write the Markdown report (e.g. docs/arch-comp.md)")
    p.add_argument("--json", default=None, help="write every outcome's JSON as a list")
    p.add_argument("--check", action="store_true", help="check each verdict against scipy simulations afterwards")
    args = p.parse_args(argv)
    names = [n for n in INSTANCES if args.only is None or any(n.startswith(o) for o in args.only)]
    pub, outcomes, wrong = published(), [], []
    load = load_average()
    for name in names:
        out = run_instance(instance(name), time_limit=args.time_limit)
        ref = pub.get(name, {}).get("verdict", "")
        mark = {"verified": "V", "falsified": "F", "unknown": "U"}[out.verdict]
        if ref in ("V", "F") and mark in ("V", "F") and mark != ref:
            wrong.append(name)
        why = f"  ({out.reason})" if out.reason else ""
        print(f"{name:30s} ours {mark}  published {ref or '-'}  {out.seconds:9.3f} s{why}", flush=True)
        if args.check:
            _check(out)
        outcomes.append(out)
    if args.json:
        Path(args.json).write_text(json.dumps([json_safe(o.to_json()) for o in outcomes], indent=1) + "\n")
    if args.report:
        command = "python benchmarks/arch_comp.py " + " ".join(argv if argv is not None else sys.argv[1:])
        conditions = run_conditions(args.time_limit, load, command.strip())
        print(f"report: {write_report(outcomes, args.report, preamble=PREAMBLE, conditions=conditions)}")
    if wrong:
        print(f"verdicts that contradict the published ones: {wrong}", file=sys.stderr)
        return 1
    return 0


def _check(out) -> None:
    """The independent checks of ``tests/arch_comp_helpers.py`` (an AssertionError stops the script)."""
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))
    from arch_comp_helpers import assert_contained, assert_counterexample

    if out.verdict == "verified":
        print(f"{'':30s} checked: {assert_contained(out, starts=200)} simulated states inside the sets", flush=True)
    elif out.verdict == "falsified":
        print(f"{'':30s} checked: the counterexample's margin is {assert_counterexample(out):.3g}", flush=True)


if __name__ == "__main__":
    sys.exit(main())
