"""``reachopt train --problem FILE`` and ``reachopt repair FILE``: a controller for a problem file, until verified."""

from __future__ import annotations

import argparse

from .options import nonnegative_int, positive_float, positive_int

__all__ = ["add_problem_options", "add_run_arguments", "print_result", "run_problem"]


def add_run_arguments(p: argparse.ArgumentParser, epochs_help: str) -> None:
    """The run-directory options of every training command: ``--out``, ``--epochs``, ``--seed``, ``--resume``,
    ``--overwrite``, ``--no-progress``, ``--threads``."""
    p.add_argument("--out", required=True, help="run directory")
    p.add_argument("--epochs", type=positive_int, default=None, help=epochs_help)
    p.add_argument("--seed", type=int, default=0, help="seed of the policy initialisation")
    p.add_argument("--resume", action="store_true", help="continue from the run directory's checkpoint")
    p.add_argument("--overwrite", action="store_true", help="start afresh even if the run directory holds a run")
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    p.add_argument("--threads", type=nonnegative_int, default=1,
                   help="torch intra-op threads (default 1: the bound computations are many tiny ops, for which "
                        "thread synchronisation costs more than it saves; 0 keeps torch's default)")


def add_problem_options(p: argparse.ArgumentParser) -> None:
    """The options of a problem-file run that ``reachopt train`` (with ``--problem``) and ``repair`` share."""
    p.add_argument("--time-limit", type=positive_float, default=None, metavar="S",
                   help="seconds of training at most, verification checks included (default: [train] time_limit, "
                        "1800)")
    p.add_argument("--verify-time", type=positive_float, default=None, metavar="S",
                   help="seconds per verification check (default: [train] verify_time, 60)")


def run_problem(args: argparse.Namespace, problem: str, repair: bool) -> int:
    """Train (or repair) for ``problem``; print the outcome; 0 when verified, 1 when not, 130 when interrupted."""
    if args.threads > 0:
        import torch

        torch.set_num_threads(args.threads)
    from ..workflows.problem_training import train_problem

    result = train_problem(problem, args.out, repair=repair, seed=args.seed, resume=args.resume,
                           overwrite=args.overwrite, progress=not args.no_progress, epochs=args.epochs,
                           time_limit=args.time_limit, verify_time=args.verify_time)
    print_result(result, args.out)
    if result.stopped == "interrupted":
        print(f"checkpoint saved in {args.out}; continue with --resume")
        return 130
    return 0 if result.stopped == "verified" else 1


def print_result(result, out: str) -> None:
    """What the run did, in a few lines: verdict, epochs, time, the verification check, closeness (repair)."""
    name = result.instance.name
    check = result.verification or {}
    if result.stopped == "verified":
        print(f"{name}: VERIFIED after {result.epochs} epochs, {result.seconds:.1f} s of training "
              f"({check.get('cells')} cells of X_0, {check.get('seconds', 0):.2f} s of verification)")
        print(f"wrote {out}/verification.json; export with `reachopt export {out} --onnx controller.onnx "
              "--problem problem.toml`")
    else:
        why = {"epochs": "out of epochs", "time-limit": "out of time", "interrupted": "interrupted"}[result.stopped]
        last = f"; last check: {check.get('reason') or 'not verified'}" if check else ""
        print(f"{name}: NOT verified ({why}) after {result.epochs} epochs, {result.seconds:.1f} s{last}")
    if result.closeness is not None:
        print(f"change of the controller on the original loop's reachable states: max |u - u_orig| "
              f"{result.closeness['max']:.4g}, mean {result.closeness['mean']:.4g}")
