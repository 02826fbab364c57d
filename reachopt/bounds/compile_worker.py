"""Compile one prepared kernel in a second process while this process compiles the other.

A compiled CROWN step is two independent Inductor compilations (forward and backward,
[`reachopt.bounds.compiled`][reachopt.bounds.compiled]) of similar cost, most of it Inductor's single-threaded
Python work. On a machine with two or more cores the forward is traced and compiled by a child process
(``python -m reachopt.bounds.compile_worker JOB``; the job is the pickled captured graph, plan and leaf layout, and
tracing them is deterministic) while this process does the backward, and is then loaded from the file the child
writes (the kernel cache entry itself when there is a disk cache). The kernels are the same
either way: when anything goes wrong on the child's side (a single core, the child cannot start, fails, runs past
``TIMEOUT_S`` or is killed) this process compiles the forward itself, with a ``RuntimeWarning`` naming what went
wrong (a first call then takes longer). ``REACHOPT_PARALLEL_COMPILE=0`` turns the child off. The child runs with
the garbage collector off: it lives for one compile, and Inductor's many short-lived objects made the collector
about a tenth of a compile's time (measured on the unicycle's kernels).
"""

from __future__ import annotations

import copy
import gc
import os
import pickle
import shutil
import subprocess
import sys
import tempfile
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import torch

__all__ = ["TIMEOUT_S", "Worker", "cancel_worker", "finish_worker", "parallel_enabled", "start_worker"]

#: seconds this process waits for the child once its own kernel is done
TIMEOUT_S = 900.0


@dataclass
class Worker:
    """A running child compilation: the process, its job folder and the file it writes."""

    process: subprocess.Popen
    folder: Path
    output: Path


def parallel_enabled() -> bool:
    """Whether a second process may compile (two or more usable cores, and not turned off)."""
    if os.environ.get("REACHOPT_PARALLEL_COMPILE", "1") == "0":
        return False
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        cores = os.cpu_count() or 1
    return cores >= 2


def start_worker(run: Callable[[dict], None], job: dict, path: Path | None) -> Worker | None:
    """Start a child calling ``run(job)`` with ``job["output"]`` set to ``path`` (a temporary file if ``None``),
    where ``run`` (a module-level function, pickled by name) writes its kernel; ``job["graph"]`` (a captured graph)
    travels without its per-process cache. ``None`` when no child is started (disabled, or it cannot start)."""
    if not parallel_enabled():
        return None
    folder = Path(tempfile.mkdtemp(prefix="reachopt-compile-"))
    try:
        output = path if path is not None else folder / "kernel.bin"
        graph = copy.copy(job["graph"])
        graph.cache = {}  # compiled kernels and other per-process state stay here
        with open(folder / "job.pkl", "wb") as f:
            pickle.dump({"run": run, "job": {**job, "graph": graph, "output": str(output)}}, f)
        root = str(Path(__file__).resolve().parents[2])  # where this reachopt is imported from
        env = {**os.environ, "PYTHONPATH": os.pathsep.join(p for p in (root, os.environ.get("PYTHONPATH")) if p)}
        process = subprocess.Popen([sys.executable, "-m", "reachopt.bounds.compile_worker", str(folder / "job.pkl")],
                                   stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                   env=env)
    except Exception as exc:  # something does not pickle, no interpreter, ...: compile here instead
        shutil.rmtree(folder, ignore_errors=True)
        _fallback(f"it could not start ({type(exc).__name__}: {exc})")
        return None
    return Worker(process, folder, output)


def finish_worker(worker: Worker | None, load: Callable[[Path], object | None]) -> object | None:
    """Wait for the child and ``load`` its kernel; ``None`` if there is no child or it did not deliver one."""
    if worker is None:
        return None
    try:
        worker.process.wait(timeout=TIMEOUT_S)
    except subprocess.TimeoutExpired:
        _fallback(f"it ran past {TIMEOUT_S:.0f} s")
        return None
    if worker.process.returncode != 0 or not worker.output.exists():
        _fallback(f"it exited with status {worker.process.returncode} and no kernel")
        return None
    kernel = load(worker.output)
    if kernel is None:
        _fallback("its kernel could not be loaded")
    return kernel


def _fallback(why: str) -> None:
    warnings.warn(f"reachopt: the second process compiling the forward kernel failed: {why}; this process compiles "
                  "it instead (a slower first call)", RuntimeWarning, stacklevel=3)


def cancel_worker(worker: Worker | None) -> None:
    """Stop the child if it still runs and remove its job folder (idempotent)."""
    if worker is None:
        return
    if worker.process.poll() is None:
        worker.process.kill()
        worker.process.wait()
    shutil.rmtree(worker.folder, ignore_errors=True)


def main(argv: list[str] | None = None) -> int:
    """Entry point of the child: run the pickled job (written by the parent's ``start_worker``, never by anyone
    else) with the parent's torch thread count."""
    args = sys.argv[1:] if argv is None else argv
    with open(args[0], "rb") as f:
        payload = pickle.load(f)
    torch.set_num_threads(payload["job"].get("threads", 1))
    gc.disable()  # this process lives for one compile
    payload["run"](payload["job"])
    return 0


if __name__ == "__main__":
    sys.exit(main())
