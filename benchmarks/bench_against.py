"""Eager fast-path epochs of this checkout against an earlier commit, interleaved in one process.

    python benchmarks/bench_against.py REV [--cases unicycle quadrotor] [--repeats 40] [--cells 4]

On a shared machine the speed of the same code drifts by tens of percent within minutes, so comparing figures of
two runs says little. Here the package as it was at commit ``REV`` (``git archive``, imported as
``reachopt_<rev>``) and this checkout's ``reachopt`` run the same training-like epoch as
``bench_reach.py`` (a T-step CROWN reach on the fast path, eager, the loss on the stacked corners, backward),
alternately in one process, and the ratio of their median times is printed. ``--cells K`` splits the first three
state dimensions of ``X_0`` into ``K`` parts each (``K**3`` cells in the batch dimension).

Needs ``git`` and an earlier commit whose package has the same public API (``ro.reach``,
``reachopt.verifiers.core.CROWN(fast=True)``, ``reachopt.specs.stack_boxes``).
"""

from __future__ import annotations

import argparse
import importlib
import os
import statistics
import subprocess
import sys
import tarfile
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import bench_reach
import torch

CASES = bench_reach.CASES


def import_revision(rev: str, root: Path) -> str:
    """Extract ``reachopt/`` at ``rev`` under a temporary folder as ``reachopt_<rev>``; returns the module name."""
    name = "reachopt_" + "".join(c if c.isalnum() else "_" for c in rev)
    folder = Path(tempfile.mkdtemp(prefix="reachopt-against-"))
    archive = folder / "src.tar"
    subprocess.run(["git", "archive", "--format=tar", "-o", str(archive), rev, "reachopt"], cwd=root, check=True)
    with tarfile.open(archive) as tar:
        tar.extractall(folder, filter="data")
    os.rename(folder / "reachopt", folder / name)
    sys.path.insert(0, str(folder))
    return name


def epoch_function(package: str, case: str, cells: int | None) -> Callable[[], None]:
    """One training-like epoch of ``case`` with the package ``package`` (``bench_reach.py``'s case and loss)."""
    ro = importlib.import_module(package)
    core = importlib.import_module(package + ".verifiers.core")
    specs = importlib.import_module(package + ".specs")
    loop, x0, horizon = bench_reach._case(case, ro)
    partition = None if cells is None else (cells,) * 3 + (1,) * (x0.dim - 3)

    def epoch() -> None:
        tube = ro.reach(loop, x0, horizon, method=core.CROWN(fast=True), partition=partition)
        bench_reach._loss(*specs.stack_boxes(tube.cells[1:] if partition else tube[1:])).backward()
        loop.zero_grad()

    return epoch


def main() -> None:
    """Command line entry point."""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("rev", help="the earlier commit (anything git accepts)")
    parser.add_argument("--cases", nargs="*", default=list(CASES), choices=CASES)
    parser.add_argument("--repeats", type=int, default=40)
    parser.add_argument("--cells", type=int, default=None, help="split X_0 into K**3 cells")
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads (0: torch's default)")
    args = parser.parse_args()
    if args.threads > 0:
        torch.set_num_threads(args.threads)
    root = Path(__file__).resolve().parent.parent
    old = import_revision(args.rev, root)
    print(f"torch {torch.__version__}, threads {torch.get_num_threads()}, float32, eager fast path; load average "
          f"at start {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores; {args.rev} against this checkout")
    print(f"{'case':<12} {args.rev + ' ms':>14} {'this ms':>10} {'ratio':>8}   (medians; minima in brackets)")
    for case in args.cases:
        runs = {"old": epoch_function(old, case, args.cells), "new": epoch_function("reachopt", case, args.cells)}
        times: dict[str, list[float]] = {k: [] for k in runs}
        for f in runs.values():  # capture and warm-up
            f()
            f()
        for _ in range(args.repeats):
            for k, f in runs.items():
                start = time.perf_counter()
                f()
                times[k].append(1000 * (time.perf_counter() - start))
        med = {k: statistics.median(v) for k, v in times.items()}
        low = {k: min(v) for k, v in times.items()}
        label = case if args.cells is None else f"{case} {args.cells ** 3}c"
        print(f"{label:<12} {med['old']:8.2f} ({low['old']:6.2f}) {med['new']:6.2f} ({low['new']:6.2f}) "
              f"{med['new'] / med['old']:6.3f}x", flush=True)
    print(f"load average at end {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
