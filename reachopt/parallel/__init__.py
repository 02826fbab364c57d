"""Executors: run independent units of work (X_0 cells, verifiers, suite instances) serially or on Ray.

An executor maps a module-level function over a list of units and returns the results **in the order of the
units**, whatever order they finish in, so a parallel run gives the same certificate as a serial one. The
default, [SerialExecutor][reachopt.parallel.base.SerialExecutor], runs in this process;
[RayExecutor][reachopt.parallel.ray_executor.RayExecutor] runs on a local Ray instance (``workers=N``) or on an
existing cluster (``address=...``), imports Ray only when created, and retries a task whose worker dies.
[make_executor][reachopt.parallel.make_executor] builds one from the command line's ``--workers`` /
``--ray-address``. Another engine plugs in by subclassing
[AbstractExecutor][reachopt.parallel.base.AbstractExecutor] and implementing ``_submit_all``.
"""

from __future__ import annotations

from .base import AbstractExecutor as AbstractExecutor
from .base import SerialExecutor as SerialExecutor
from .base import UnitResult as UnitResult
from .ray_executor import RayExecutor as RayExecutor

__all__ = ["AbstractExecutor", "RayExecutor", "SerialExecutor", "UnitResult", "make_executor"]


def make_executor(workers: int | None = None, ray_address: str | None = None) -> AbstractExecutor:
    """A [RayExecutor][reachopt.parallel.ray_executor.RayExecutor] when ``workers`` or ``ray_address`` is given,
    else a [SerialExecutor][reachopt.parallel.base.SerialExecutor] (Ray is then never imported).

    Raises:
        ConfigError: Ray is not installed, ``workers < 1``, or the cluster at ``ray_address`` cannot be reached
            (checked before any work, with the fix in the message).
    """
    if workers is None and ray_address is None:
        return SerialExecutor()
    return RayExecutor(workers=workers, address=ray_address)
