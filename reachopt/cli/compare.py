"""``reachopt compare``: run several verifiers on one problem and cross-check them."""

from __future__ import annotations

import argparse
import json
import warnings

from .options import add_executor_arguments, executor, nonnegative_float, nonnegative_int

HELP = "compare verifiers on an experiment, run directory or preset: widths, times, soundness and ordering checks"


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Options of ``reachopt compare``."""
    p.add_argument("target", help="experiment name, run directory, or reach preset name")
    p.add_argument("--verifiers", default="ibp,crown,alpha-crown,lp,milp,sdp,nlp,sampling",
                   help="comma-separated verifier names")
    p.add_argument("--horizon", type=nonnegative_int, default=None, help="steps (default: the target's)")
    p.add_argument("--seed", type=int, default=0, help="policy seed for experiment / preset names")
    p.add_argument("--atol", type=nonnegative_float, default=1e-6, help="absolute containment tolerance")
    p.add_argument("--rtol", type=nonnegative_float, default=1e-6, help="relative containment tolerance")
    p.add_argument("--case-dir", default=".", help="where a failing case is saved for `reachopt replay`")
    p.add_argument("--plot", default=None, help="write a plot of widths per step")
    p.add_argument("--json", default=None, help="write the rows and checks as JSON")
    add_executor_arguments(p)


def run(args: argparse.Namespace) -> int:
    """Run ``reachopt compare``; exit status 1 on a soundness failure."""
    from ..engine.registry import VERIFIERS
    from ..plotting.widths import plot_widths
    from ..workflows.compare import SoundnessWarning, compare

    names = [v.strip() for v in args.verifiers.split(",") if v.strip()]
    for name in names:
        VERIFIERS[name]  # an unknown name is a user error (one line naming the closest), before any work
    pool = executor(args)  # a missing Ray or an unreachable cluster is a one-line error, before any work
    try:
        with warnings.catch_warnings():  # the report below says it all
            warnings.simplefilter("ignore", SoundnessWarning)
            result = compare(args.target, verifiers=names, horizon=args.horizon, atol=args.atol, rtol=args.rtol,
                             seed=args.seed, case_dir=args.case_dir, executor=pool)
    finally:
        if pool is not None:
            pool.close()
    print(result.report())
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(result.to_dict(), fh, indent=1)
        print(f"wrote {args.json}")
    if args.plot:
        plot_widths(result, args.plot)
        print(f"wrote {args.plot}")
    return 0 if result.ok else 1
