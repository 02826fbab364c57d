"""``reachopt verify FILE.toml``: verify your own controller and plant from a problem file.

The same verdict logic as the ARCH-COMP suite (falsify, verify with splitting of ``X_0``, never a wrong verdict);
the file format is documented in [reachopt.workflows.arch_comp.problem][] and ``docs/arch-comp.md``.

```bash
reachopt verify my-problem.toml --json out.json --plot out.png --time-limit 120
reachopt verify my-problem.toml --sets taylor --order 3      # Taylor-model sets instead of the file's [verify]
```
"""

from __future__ import annotations

import argparse

from .arch_comp import add_run_options, print_outcome, write_outputs

HELP = "verify a controller and plant described by a TOML problem file"


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Options of ``reachopt verify``."""
    p.add_argument("problem", metavar="FILE.toml", help="the problem file")
    p.add_argument("--sets", choices=("box", "taylor"), default=None,
                   help="set representation, overriding the file's [verify] sets (taylor: Taylor models)")
    p.add_argument("--order", type=int, default=None, metavar="K",
                   help="polynomial order of Taylor-model sets, overriding [verify] order (default 2)")
    add_run_options(p)


def run(args: argparse.Namespace) -> int:
    """Run ``reachopt verify``."""
    from ..workflows.arch_comp import load_problem, run_instance
    from ..workflows.arch_comp.problem import override_verify

    instance = override_verify(load_problem(args.problem), sets=args.sets, order=args.order)
    outcome = run_instance(instance, args.time_limit, args.threads)
    print_outcome(outcome)
    write_outputs([outcome], args)
    return 0
