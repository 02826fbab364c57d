"""``reachopt certify DIR``: re-certify a run in float64 and rewrite its certificate."""

from __future__ import annotations

import argparse

from .options import add_executor_arguments, cells, executor, nonnegative_int, positive_int

HELP = "certify a run directory's policy in float64 (reach-avoid or invariance) and write certificate.json"


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Options of ``reachopt certify``."""
    p.add_argument("dir", help="run directory")
    p.add_argument("--spec", choices=["reach-avoid", "invariance"], default=None, help="default: the run's spec")
    p.add_argument("--verifier", default="crown", help="verifier name (reachopt.verifiers.registry)")
    p.add_argument("--partition", type=positive_int, nargs="+", default=None,
                   help="split X_0 into this many cells per dimension (one number or one per dimension); "
                        "default: the training partition")
    p.add_argument("--invariant-partition", type=positive_int, nargs="+", default=None,
                   help="invariance: split each candidate invariant box into this many cells per dimension "
                        "(each cell at rest or mapped into the box); default: the experiment's cert_partition")
    add_executor_arguments(p)
    p.add_argument("--invariant-depth", type=nonnegative_int, default=0,
                   help="invariance: bisect a failing cell up to this many times (default 0)")


def run(args: argparse.Namespace) -> int:
    """Run ``reachopt certify``."""
    from ..workflows.certify_run import certify_run
    from .train import print_verdict

    pool = executor(args)  # before any work: a missing Ray or an unreachable cluster is a one-line error
    try:
        cert = certify_run(args.dir, spec=args.spec, verifier=args.verifier, partition=cells(args.partition),
                           invariant_partition=cells(args.invariant_partition), invariant_depth=args.invariant_depth,
                           executor=pool, progress=pool is not None)
    finally:
        if pool is not None:
            pool.close()
    print_verdict(cert)
    return 0 if cert["verified"] else 1
