"""``reachopt repair PROBLEM --out DIR``: change a problem's controller as little as needed until it verifies.

```bash
reachopt repair airplane --out runs/airplane            # a shipped ARCH-COMP instance, or a problem file
```

Training starts from the problem's own controller and adds ``closeness * mean(((u - u_orig) / s_u)^2)`` over
reachable states of the original loop; it stops at the first controller that ``verify`` proves, and reports
``max`` and ``mean`` of ``|u - u_orig|``.
"""

from __future__ import annotations

import argparse

from .problem_train import add_problem_options, add_run_arguments, run_problem

HELP = "repair a problem's controller (stay close to it) until the problem verifies"


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Options of ``reachopt repair``."""
    p.add_argument("problem", metavar="PROBLEM", help="a problem file (.toml) or a shipped ARCH-COMP instance name")
    add_run_arguments(p, "at most this many epochs ([train] epochs)")
    add_problem_options(p)


def run(args: argparse.Namespace) -> int:
    """Run ``reachopt repair``."""
    return run_problem(args, args.problem, repair=True)
