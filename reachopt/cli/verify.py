"""``reachopt verify FILE.toml``: verify your own controller and plant from a problem file.

The same verdict logic as the ARCH-COMP suite (falsify, verify with splitting of ``X_0``, never a wrong verdict);
the file format is documented in [reachopt.workflows.arch_comp.problem][] and ``docs/arch-comp.md``.

```bash
reachopt verify my-problem.toml --json out.json --plot out.png --time-limit 120
```
"""

from __future__ import annotations

import argparse

from .arch_comp import add_run_options, print_outcome, write_outputs

HELP = "verify a controller and plant described by a TOML problem file"


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Options of ``reachopt verify``."""
    p.add_argument("problem", metavar="FILE.toml", help="the problem file")
    add_run_options(p)


def run(args: argparse.Namespace) -> int:
    """Run ``reachopt verify``."""
    from ..workflows.arch_comp import load_problem, run_instance

    outcome = run_instance(load_problem(args.problem), args.time_limit, args.threads)
    print_outcome(outcome)
    write_outputs([outcome], args)
    return 0
