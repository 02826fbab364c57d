"""Scale-out: MILP certification of a partitioned X_0, serial vs Ray workers, and the per-task overhead.

    python benchmarks/bench_scale.py [--partition 16 16] [--workers 2] [--cells-per-task 8]

Certifies the shipped double-integrator run (notebooks/checkpoints/double-integrator, horizon 8) with the exact
MILP verifier over a 16 x 16 = 256-cell partition of X_0, first serially, then on a local Ray instance with
``--workers`` workers, and checks that the two certificates are identical (all but wall times and the executor).
It then times no-op tasks to measure Ray's per-task overhead on this machine, and prints the speed-up it predicts
for N machines of ``--workers`` cores each: ``T(N) ~ T_serial / (N w) + tasks * overhead / (N w) + startup``.
"""

from __future__ import annotations

import argparse
import json
import shutil
import statistics
import tempfile
import time
from pathlib import Path

from reachopt.parallel import RayExecutor
from reachopt.workflows.certify_run import certify_run

RUN = Path(__file__).resolve().parent.parent / "notebooks" / "checkpoints" / "double-integrator"
TIMING = ("seconds", "settings")


def _noop(shared, unit):
    return unit


def _same(a: dict, b: dict) -> bool:
    strip = lambda c: json.dumps({k: v for k, v in c.items() if k not in TIMING}, sort_keys=True)  # noqa: E731
    return strip(a) == strip(b)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--partition", type=int, nargs="+", default=[16, 16])
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--cells-per-task", type=int, default=8)
    args = parser.parse_args()
    partition = tuple(args.partition)
    cells = 1
    for c in partition:
        cells *= c
    with tempfile.TemporaryDirectory() as tmp:
        run = Path(tmp) / "run"
        shutil.copytree(RUN, run)
        t = time.perf_counter()
        serial = certify_run(run, verifier="milp", partition=partition, write=False,
                             cells_per_task=args.cells_per_task)
        t_serial = time.perf_counter() - t
        t = time.perf_counter()
        with RayExecutor(workers=args.workers) as pool:
            t_start = time.perf_counter() - t
            t = time.perf_counter()
            parallel = certify_run(run, verifier="milp", partition=partition, write=False, executor=pool,
                                   cells_per_task=args.cells_per_task)
            t_parallel = time.perf_counter() - t
            overheads = []
            for _ in range(3):
                t = time.perf_counter()
                pool.map(_noop, list(range(200)))
                overheads.append((time.perf_counter() - t) / 200)
    tasks = len(serial["settings"]["task_seconds"])
    overhead = statistics.median(overheads)
    print(f"MILP certification, double integrator, {cells} cells in {tasks} tasks of {args.cells_per_task}, "
          f"horizon {serial['horizon']}: verified {serial['verified']}")
    print(f"serial:             {t_serial:8.1f} s")
    print(f"ray, {args.workers} workers:     {t_parallel:8.1f} s   speed-up {t_serial / t_parallel:.2f}x   "
          f"(+ {t_start:.1f} s to start the local instance)")
    print(f"identical certificate: {_same(serial, parallel)}")
    print(f"per-task overhead:  {1000 * overhead:8.2f} ms  (median of 3 x 200 no-op tasks on {args.workers} workers)")
    work = sum(serial["settings"]["task_seconds"])
    for n in (1, 2, 4, 8, 16):
        cores = n * args.workers
        predicted = work / cores + tasks * overhead / cores + t_start
        print(f"predicted on {n:2d} machine(s) x {args.workers} cores: {predicted:8.1f} s "
              f"(speed-up {t_serial / predicted:.1f}x incl. start)")


if __name__ == "__main__":
    main()
