"""``reachopt train NAME --out DIR``: train an experiment, then certify it in float64 and plot it.

``reachopt train --problem FILE --out DIR`` trains a new controller for a problem file (or a shipped ARCH-COMP
instance by name) until ``verify`` proves it ([reachopt.workflows.problem_training][]).
"""

from __future__ import annotations

import argparse

from ..errors import ConfigError
from .options import positive_float, positive_int
from .problem_train import add_problem_options, add_run_arguments, run_problem

HELP = ("train a named experiment (verification in the loop), certify it with float64 CROWN, write the plots; or, "
        "with --problem, train a controller for a problem file until it verifies")


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Options of ``reachopt train``."""
    p.add_argument("name", nargs="?", default=None, help="experiment name (see `reachopt list`)")
    p.add_argument("--problem", default=None, metavar="FILE",
                   help="train for a problem file (.toml) or a shipped ARCH-COMP instance instead of an experiment")
    add_run_arguments(p, "override the experiment's epochs ([train] epochs with --problem)")
    p.add_argument("--fast", choices=("on", "off"), default=None,
                   help="the fast CROWN path (default on: planned steps outside autograd, the same bounds and "
                        "gradients as the reference); off: the reference CROWN under autograd, never compiled")
    p.add_argument("--compile", choices=("auto", "on", "off"), default="auto",
                   help="run the fast path through compiled kernels, cached on disk (auto: for runs of >= 2000 "
                        "epochs)")
    p.add_argument("--unroll", type=positive_int, default=None, metavar="K",
                   help="bound each R_t over the K-step unrolled loop from R_{t-K} (tighter, slower per epoch, "
                        "never compiled; default: the experiment's, 1 = one-step CROWN)")
    p.add_argument("--refine", choices=("auto", "on", "off"), default="auto",
                   help="certify a reach-avoid run by refining X_0 into cells (`reachopt certify --refine`): auto "
                        "(default) only when the certificate over the training partition is not verified while "
                        "every sampled trajectory satisfies the spec; on: always; off: never")
    p.add_argument("--refine-time", type=positive_float, default=60.0, metavar="S",
                   help="wall-clock budget of the refinement in seconds (default 60)")
    p.add_argument("--init-from", default=None, metavar="DIR",
                   help="start from the final policy of this run directory (fine-tuning; required by "
                        "experiments that fine-tune another, e.g. unicycle-invariance)")
    add_problem_options(p)


def run(args: argparse.Namespace) -> int:
    """Run ``reachopt train``."""
    if (args.name is None) == (args.problem is None):
        raise ConfigError("reachopt train needs an experiment NAME or --problem FILE (one of them)")
    if args.problem is not None:
        given = [o for o, v in (("--fast", args.fast), ("--unroll", args.unroll), ("--init-from", args.init_from))
                 if v is not None]
        if given:
            raise ConfigError(f"{', '.join(given)} appl{'ies' if len(given) == 1 else 'y'} to experiments, not to "
                              "--problem runs")
        return run_problem(args, args.problem, repair=False)
    if args.time_limit is not None or args.verify_time is not None:
        raise ConfigError("--time-limit and --verify-time apply to --problem runs")
    from ..training.experiments import get_experiment
    from ..training.train import train
    from ..workflows.certify_run import certify_run

    if args.threads > 0:
        import torch

        torch.set_num_threads(args.threads)
    experiment = get_experiment(args.name)
    result = train(experiment, args.out, seed=args.seed, resume=args.resume, progress=not args.no_progress,
                   epochs=args.epochs, compile={"auto": None, "on": True, "off": False}[args.compile],
                   overwrite=args.overwrite, init_from=args.init_from,
                   fast={None: None, "on": True, "off": False}[args.fast], unroll=args.unroll)
    print(f"{result.experiment.name}: {result.stopped} after {result.epochs} epochs, loss {result.final_loss:.6g} "
          f"(best {result.best_loss:.6g}), {result.seconds:.1f} s, {result.epochs_per_second:.2f} epochs/s")
    if result.stopped == "interrupted":
        print(f"checkpoint saved in {args.out}; continue with --resume")
        return 130
    cert = certify_run(args.out, refine={"auto": "auto", "on": True, "off": False}[args.refine],
                       time_limit=args.refine_time)
    print_verdict(cert)
    print_refinement(cert)
    for path in _plot(args.out):
        print(f"wrote {path}")
    return 0


def _plot(out: str) -> list:
    """The run's figures; a failed write (a full disk) is an error that names the figures and the directory."""
    from ..plotting.runs import plot_run
    from ..training.files import RunWriteError
    from ..training.runs import LOSS_PLOT, REACH_PLOT

    try:
        return plot_run(out)
    except RunWriteError:
        raise
    except OSError as exc:
        where = exc.filename or f"{REACH_PLOT} or {LOSS_PLOT} in {out}"
        raise RunWriteError(where, exc) from exc


def print_verdict(cert: dict) -> None:
    """One line: the certificate's verdict, verifier, tolerance and witness (goal step or invariant box)."""
    where = ""
    if cert.get("goal_step") is not None:
        where = f", R_{cert['goal_step']} inside the goal"
    if cert.get("invariant_set"):
        inv = cert["invariant_set"]
        where = f", invariant box entered at t = {inv['t']} ({inv.get('rule', 'bound(S) ⊆ S')})"
    verdict = "VERIFIED" if cert["verified"] else "NOT verified"
    print(f"certificate ({cert['verifier']}, float64, tolerance {cert['tolerance']:g}): {verdict}{where}")


def print_refinement(cert: dict) -> None:
    """What a refinement of ``X_0`` did, if the certificate comes from one (and, under ``--refine auto``, the
    certificate over the partition that it replaced)."""
    found = cert.get("refine")
    if found is None:
        return
    print(f"refinement: {found['status']}, {found['cells']} X_0 cells ({found['proven']} proven) in "
          f"{found['rounds']} rounds, {cert['seconds']:.2f} s")
    first = found.get("first")
    if first is not None:
        margins = ", ".join(f"{name} margin {first[key]:.4g}" for name, key in
                            (("best goal", "goal_margin"), ("obstacle", "obstacle_margin")) if first[key] is not None)
        where = "whole X_0" if first["partition"] is None else f"partition {first['partition']}"
        print(f"  (refined because the certificate over the {where} was not verified: {margins})")
