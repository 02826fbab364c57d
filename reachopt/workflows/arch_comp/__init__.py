"""The ARCH-COMP AINNCS suite: every instance as a problem file, with sound verdicts.

The instances ship as TOML problem files with their networks in ``reachopt/data/arch-comp/``
([INSTANCES][reachopt.workflows.arch_comp.INSTANCES]); the same format serves a user's own problems
([load_problem][reachopt.workflows.arch_comp.problem.load_problem]).
[run_instance][reachopt.workflows.arch_comp.runner.run_instance] gives a verdict that is never wrong: falsified
only with a confirmed counterexample, verified only with sound reachable sets, unknown otherwise.

```python
from reachopt.workflows.arch_comp import instance, run_instance

outcome = run_instance(instance("vcas-middle-19.5"), time_limit=60)
outcome.verdict, outcome.seconds
```
"""

from __future__ import annotations

from pathlib import Path

from ...names import NameTable
from .instance import AbstractInstance as AbstractInstance
from .problem import load_problem as load_problem
from .runner import Outcome as Outcome
from .runner import run_instance as run_instance

__all__ = ["DATA", "INSTANCES", "AbstractInstance", "Outcome", "instance", "load_problem", "run_instance"]

DATA = Path(__file__).resolve().parent.parent.parent / "data" / "arch-comp"
"""The shipped problem files (``instances/``), networks (``networks/``) and the published results."""

INSTANCES: NameTable[Path] = NameTable("ARCH-COMP instance", {
    p.stem: p for p in sorted((DATA / "instances").glob("*.toml"))
})
"""Instance name -> shipped problem file (``vcas_middle_19.5`` is accepted for ``vcas-middle-19.5``)."""


def instance(name: str) -> AbstractInstance:
    """The shipped instance ``name``, loaded and checked
    ([load_problem][reachopt.workflows.arch_comp.problem.load_problem])."""
    return load_problem(INSTANCES[name])
