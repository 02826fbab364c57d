"""One HiGHS set-up per process: logging off through HiGHS's own options, and a single-threaded scheduler.

HiGHS logs (its ``Running HiGHS ...`` banner first) from C++ on the first method call of an instance whose
``output_flag`` is still on. The instance created here sets ``output_flag = False`` before anything else, and every
HiGHS solve in the package passes ``output_flag = False`` (cvxpy's ``verbose=False`` only sets ``log_to_console``;
cvxpy releases since early 2025 set options before passing the model, older ones let the banner through).
Nothing redirects the process's standard output: other threads' output is never hidden.

HiGHS also starts a process-wide thread pool at its first solve, sized from the first ``threads`` option it sees
(default: from the core count). The bound problems here are many small LPs and MILPs, for which the extra threads
only spin: on the 2-core machine a 64-cell MILP certificate took 23.4 s of CPU for 15.0 s of wall time with the
default pool, 14.3 s for 14.2 s with one thread. Parallel runs get their speed from workers (one process per core,
[reachopt.parallel][]), which a pool per worker would only slow down.

[prepare_highs][reachopt.solvers.highs_setup.prepare_highs] therefore runs one trivial, silent solve with
``threads = 1`` before the first real one; later solves with the default option use that pool. A solve that asks
for ``threads > 1`` after it fails in HiGHS (its pool cannot be resized).
"""

from __future__ import annotations

__all__ = ["prepare_highs"]

_done = False


def prepare_highs() -> None:
    """Start HiGHS's scheduler with one thread, silently (once per process; later calls do nothing)."""
    global _done
    if _done:
        return
    _done = True
    try:
        import highspy
        import numpy as np
    except ImportError:  # the solver call will report the missing package itself
        return
    h = highspy.Highs()
    h.setOptionValue("output_flag", False)  # first: before any call that could log
    h.setOptionValue("threads", 1)
    h.addVars(1, np.array([0.0]), np.array([1.0]))
    h.run()
