"""Seconds of the first compiled CROWN epoch on a fresh install: every compile cache on disk empty.

    python benchmarks/bench_compile_first_call.py [--case unicycle] [--runs 3] [--keep-headers]
                                                  [--root /tmp/base] [--root .]

Each run is a new process (1 torch thread, as ``bench_reach.py``) whose caches are all new, empty folders: our
kernels (``REACHOPT_CACHE_DIR``), Inductor's (``TORCHINDUCTOR_CACHE_DIR``) and, unless ``--keep-headers``, the
system's temporary folder (``TMPDIR``), under which Inductor keeps the C++ headers it precompiles once per machine
(hundreds of MB, about 10-20 s to build): what a user's first ``reach(..., compile=True)`` after installing costs.
It times the first training-like epoch (capture, compile, one reach with a loss and its backward), then a second
process on the same caches (kernels loaded from disk). With several ``--root`` (checkouts of the package, e.g. a
``git worktree`` of the previous commit), the runs of each alternate, so that a loaded machine slows all alike;
the load average is printed with every run.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
CHILD = """
import sys, time
sys.path.insert(0, {bench!r})
import torch
torch.set_num_threads(1)
import bench_reach as b
loop, x0, T = b._case({case!r})
t = time.perf_counter()
b._epoch(lambda: b._reach_boxes(loop, x0, T, b.CROWN(compile=True), None))
first = time.perf_counter() - t
t = time.perf_counter()
b._epoch(lambda: b._reach_boxes(loop, x0, T, b.CROWN(compile=True), None))
print(first, time.perf_counter() - t)
"""


def one_run(root: Path, case: str, fresh_headers: bool) -> tuple[float, float, float]:
    """``(first epoch s, next epoch s, second process's first epoch s)`` of ``root``'s package, caches empty."""
    folder = Path(tempfile.mkdtemp(prefix="reachopt-first-call-"))
    env = {**os.environ, "PYTHONPATH": str(root), "REACHOPT_CACHE_DIR": str(folder / "kernels"),
           "TORCHINDUCTOR_CACHE_DIR": str(folder / "inductor")}
    if fresh_headers:
        (folder / "tmp").mkdir()
        env["TMPDIR"] = str(folder / "tmp")
    code = CHILD.format(bench=str(HERE), case=case)
    outs = []
    for _ in range(2):  # compile, then load in a second process
        out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, cwd=folder)
        if out.returncode != 0:
            raise SystemExit(f"{root}: the child failed:\n{out.stderr[-3000:]}")
        outs.append([float(v) for v in out.stdout.split()[-2:]])
    subprocess.run(["rm", "-rf", str(folder)], check=False)
    return outs[0][0], outs[0][1], outs[1][0]


def main() -> None:
    """Command line entry point."""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--case", default="unicycle", choices=("unicycle", "quadrotor"))
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--root", action="append", type=Path, help="a checkout of the package (default: this one)")
    parser.add_argument("--keep-headers", action="store_true",
                        help="keep Inductor's precompiled headers of the system's temporary folder")
    args = parser.parse_args()
    roots = [r.resolve() for r in (args.root or [HERE.parent])]
    firsts: dict[Path, list[float]] = {r: [] for r in roots}
    print(f"case {args.case}, {'headers kept' if args.keep_headers else 'fresh install (headers too)'}, "
          f"{os.cpu_count()} cores")
    for i in range(args.runs):
        for root in roots:
            load = os.getloadavg()[0]
            t = time.perf_counter()
            first, epoch, second = one_run(root, args.case, not args.keep_headers)
            firsts[root].append(first)
            print(f"run {i + 1} {root!s:<24} first epoch {first:6.1f} s, next {1000 * epoch:6.1f} ms, second "
                  f"process {second:5.2f} s (wall {time.perf_counter() - t:5.1f} s, load {load:.2f} -> "
                  f"{os.getloadavg()[0]:.2f})", flush=True)
    for root in roots:
        print(f"median first epoch {root!s:<24} {statistics.median(firsts[root]):6.1f} s over {args.runs}")


if __name__ == "__main__":
    main()
