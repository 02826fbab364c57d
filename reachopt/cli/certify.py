"""``reachopt certify DIR``: re-certify a run in float64 and rewrite its certificate."""

from __future__ import annotations

import argparse

from .options import add_executor_arguments, cells, executor, nonnegative_int, positive_float, positive_int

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
    p.add_argument("--refine", action="store_true",
                   help="reach-avoid: split the X_0 cells that fail until proven, falsified (a simulated "
                        "counterexample trajectory) or out of time; the certificate lists the cells")
    p.add_argument("--time-limit", type=positive_float, default=60.0,
                   help="--refine: wall-clock budget of the search in seconds (default 60)")
    p.add_argument("--unroll", type=positive_int, default=1,
                   help="bound each R_t over the unrolled loop from R_{t-K} (default 1: one-step bounds)")
    p.add_argument("--threads", type=nonnegative_int, default=1,
                   help="torch intra-op threads (default 1, as for train: the bounds are many tiny ops; 0 keeps "
                        "torch's default)")


def run(args: argparse.Namespace) -> int:
    """Run ``reachopt certify``."""
    from ..errors import ConfigError
    from ..workflows.certify_run import certify_run
    from .train import print_refinement, print_verdict

    if args.threads > 0:
        import torch

        torch.set_num_threads(args.threads)
    if args.refine and args.partition is not None:
        raise ConfigError("--refine searches the X_0 cells itself; drop --partition")
    options = {"unroll": args.unroll} if args.unroll != 1 else None
    pool = executor(args)  # before any work: a missing Ray or an unreachable cluster is a one-line error
    try:
        cert = certify_run(args.dir, spec=args.spec, verifier=args.verifier, partition=cells(args.partition),
                           invariant_partition=cells(args.invariant_partition), invariant_depth=args.invariant_depth,
                           refine=args.refine, time_limit=args.time_limit, verifier_options=options, progress=True,
                           executor=pool)
    finally:
        if pool is not None:
            pool.close()
    print_verdict(cert)
    print_refinement(cert)
    if cert.get("counterexample") is not None:
        cex = cert["counterexample"]
        print(f"counterexample: {cex['reason']}; from x0 = {cex['initial_states'][0]}")
    return 0 if cert["verified"] else 1
