"""Units of work on Ray: a local instance (``workers=N``) or an existing cluster (``address=...``).

Ray is imported when a [RayExecutor][reachopt.parallel.ray_executor.RayExecutor] is created, never before.
Each unit is one Ray task with ``max_retries``: a worker process that dies mid-task (killed, out of memory,
a lost node) has its task run again elsewhere, so nothing already computed is lost and the gathered results
are unchanged. Ctrl-C cancels the tasks still running and re-raises, so the caller writes no partial result.
"""

from __future__ import annotations

import logging
import socket
from typing import Any, ClassVar

from ..errors import ConfigError, ReachoptError
from .base import AbstractExecutor, UnitResult, run_unit

__all__ = ["RayExecutor"]

_INSTALL = "install it with `pip install -e '.[ray]'` (or `pip install ray`)"


def _import_ray():
    try:
        import ray
    except ImportError as exc:
        raise ConfigError(f"parallel runs (--workers / --ray-address) need Ray, which is not installed: "
                          f"{_INSTALL}") from exc
    return ray


def _check_reachable(address: str, timeout: float = 5.0) -> None:
    """A clear error, before any work, when ``host:port`` of a cluster address does not accept connections."""
    if address == "auto" or address.startswith("local"):
        return
    hostport = address.split("://", 1)[-1]
    host, sep, port = hostport.rpartition(":")
    if not sep or not port.isdigit():
        raise ConfigError(f"Ray address {address!r} is not 'auto' or HOST:PORT (e.g. 10.0.0.5:6379 or "
                          "ray://10.0.0.5:10001)")
    try:
        socket.create_connection((host, int(port)), timeout=timeout).close()
    except OSError as exc:
        raise ConfigError(f"cannot reach a Ray cluster at {address} ({exc.strerror or exc}); start one with "
                          "`ray start --head` on that machine, or check --ray-address") from None


_SHARED: dict[str, Any] = {}  # in a worker process: the current map's shared object, deserialised once


def _run_with_shared(fn, boxed_ref: list, unit: Any) -> UnitResult:
    """[run_unit][reachopt.parallel.base.run_unit] with ``shared`` fetched once per worker process.

    The reference comes boxed in a list, so Ray passes the reference instead of the value; a worker keeps the
    value of the latest reference it saw. Tasks on one worker then share one object, as units of a serial run do
    (a loop's captured graph and solver set-up are built once per worker, not once per task).
    """
    import ray

    key = boxed_ref[0].hex()
    if key not in _SHARED:
        _SHARED.clear()
        _SHARED[key] = ray.get(boxed_ref[0])
    return run_unit(fn, _SHARED[key], unit)


class RayExecutor(AbstractExecutor):
    """Runs units as Ray tasks, results gathered in unit order.

    Args:
        workers: CPUs of a local Ray instance started here (``None`` with ``address``: the cluster's).
        address: an existing cluster (``"auto"``, ``"HOST:PORT"``, ``"ray://HOST:PORT"``); ``None`` starts a
            local instance, or reuses one this process already initialised.
        max_retries: how often a task whose worker died is run again before the run fails.

    Raises:
        ConfigError: Ray is not installed, ``workers < 1``, or the cluster cannot be reached.
    """

    name: ClassVar[str] = "ray"

    def __init__(self, workers: int | None = None, address: str | None = None, max_retries: int = 3) -> None:
        if workers is not None and int(workers) < 1:
            raise ConfigError(f"workers must be >= 1, got {workers}")
        if int(max_retries) < 0:
            raise ConfigError(f"max_retries must be >= 0, got {max_retries}")
        self.workers, self.address, self.max_retries = workers, address, int(max_retries)
        self._ray = _import_ray()
        self._started = False
        if address is not None:
            _check_reachable(address)
        self._init()
        self._task = self._ray.remote(num_cpus=1, max_retries=self.max_retries)(_run_with_shared)

    def _init(self) -> None:
        ray = self._ray
        if ray.is_initialized():
            return
        quiet = {"include_dashboard": False, "log_to_driver": False, "logging_level": logging.ERROR}
        try:
            if self.address is None:
                ray.init(num_cpus=self.workers, **quiet)
            else:
                ray.init(address=self.address, **quiet)
        except ConnectionError as exc:
            raise ConfigError(f"cannot connect to a Ray cluster at {self.address!r}: {exc}; start one with "
                              "`ray start --head`, or check --ray-address") from None
        self._started = True

    def _submit_all(self, fn, shared, units, on_done) -> list[UnitResult]:
        ray = self._ray
        shared_ref = ray.put(shared)
        refs = [self._task.remote(fn, [shared_ref], unit) for unit in units]
        index = {ref: i for i, ref in enumerate(refs)}
        results: list[UnitResult | None] = [None] * len(units)
        pending = list(refs)
        try:
            while pending:
                done, pending = ray.wait(pending, num_returns=1)
                for ref in done:
                    i = index[ref]
                    results[i] = self._get(ref, i)
                    on_done(i, results[i])
        except BaseException:
            for ref in pending:
                ray.cancel(ref, force=True)
            raise
        return results  # type: ignore[return-value]

    def _get(self, ref, i: int) -> UnitResult:
        exceptions = self._ray.exceptions
        try:
            return self._ray.get(ref)
        except exceptions.RayTaskError as exc:  # the unit raised: re-raise a reachopt error as itself
            cause = getattr(exc, "cause", None)
            if isinstance(cause, ReachoptError):
                raise cause from None
            raise ReachoptError(f"unit {i} failed on a Ray worker: {cause or exc}") from exc
        except (exceptions.WorkerCrashedError, exceptions.RayError) as exc:
            raise ReachoptError(f"unit {i} was lost {self.max_retries + 1} times (its Ray worker died): "
                                f"{type(exc).__name__}") from exc

    def describe(self) -> dict[str, Any]:
        res = self._ray.cluster_resources() if self._ray.is_initialized() else {}
        return {"executor": self.name, "address": self.address, "cpus": res.get("CPU"),
                "max_retries": self.max_retries}

    def close(self) -> None:
        """Shut down the local Ray instance if this executor started it."""
        if self._started and self._ray.is_initialized():
            self._ray.shutdown()
        self._started = False
