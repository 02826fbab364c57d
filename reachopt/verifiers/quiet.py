"""Keep solver libraries from writing to the terminal: a library call prints nothing unless asked.

HiGHS prints its banner on the first ``Highs()`` of a process, from C++, whatever its ``output_flag``; cvxpy
creates one on every solve. [silence_highs_banner][reachopt.verifiers.quiet.silence_highs_banner] creates that first
instance once with the process's standard output pointed at ``/dev/null``.
"""

from __future__ import annotations

import os
import sys

__all__ = ["silence_highs_banner"]

_done = False


def silence_highs_banner() -> None:
    """Create the process's first ``highspy.Highs()`` with stdout muted (once; later calls do nothing)."""
    global _done
    if _done:
        return
    _done = True
    try:
        import highspy
    except ImportError:  # the solver call will report the missing package itself
        return
    sys.stdout.flush()
    saved = os.dup(1)
    try:
        with open(os.devnull, "w") as null:
            os.dup2(null.fileno(), 1)
            highspy.Highs()
    finally:
        os.dup2(saved, 1)
        os.close(saved)
