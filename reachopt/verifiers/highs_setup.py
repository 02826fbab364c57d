"""One HiGHS set-up per process: no banner, and a single-threaded scheduler.

HiGHS prints its banner on the first ``Highs()`` of a process, from C++, whatever its ``output_flag`` (cvxpy creates
one on every solve), and starts a process-wide thread pool at its first solve, sized from the first ``threads``
option it sees (default: from the core count). The bound problems here are many small LPs and MILPs, for which the
extra threads only spin: on the 2-core machine a 64-cell MILP certificate took 23.4 s of CPU for 15.0 s of wall
time with the default pool, 14.3 s for 14.2 s with one thread. Parallel runs get their speed from workers (one
process per core, [reachopt.parallel][]), which a pool per worker would only slow down.

[prepare_highs][reachopt.verifiers.highs_setup.prepare_highs] therefore creates the process's first instance with
standard output pointed at ``/dev/null`` and runs one trivial solve with ``threads = 1`` on it; later solves with
the default option use that pool. A solve that asks for ``threads > 1`` after it fails in HiGHS (its pool cannot
be resized).
"""

from __future__ import annotations

import os
import sys

__all__ = ["prepare_highs"]

_done = False


def prepare_highs() -> None:
    """Mute HiGHS's banner and start its scheduler with one thread (once per process; later calls do nothing)."""
    global _done
    if _done:
        return
    _done = True
    try:
        import highspy
        import numpy as np
    except ImportError:  # the solver call will report the missing package itself
        return
    sys.stdout.flush()
    saved = os.dup(1)
    try:
        with open(os.devnull, "w") as null:
            os.dup2(null.fileno(), 1)
            h = highspy.Highs()
    finally:
        os.dup2(saved, 1)
        os.close(saved)
    h.setOptionValue("output_flag", False)
    h.setOptionValue("threads", 1)
    h.addVars(1, np.array([0.0]), np.array([1.0]))
    h.run()
