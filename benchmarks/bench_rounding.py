"""The cost of outward rounding: certification and an ARCH-COMP instance, with and without it, interleaved.

    python benchmarks/bench_rounding.py [--against REV] [--repeats 3] [--instance tora-remain]

Each workload runs alternately with float64 bounds rounded outward (the default,
[reachopt.primitives.rounding][]) and without it (``outward_rounding(False)``: round-to-nearest, what the bounds
were before), in one process and 1 torch thread, and the ratio of the median wall times is printed. With
``--against REV`` the package as it was at commit ``REV`` (``git archive``, imported as ``reachopt_<rev>``; see
``bench_against.py``) runs the same workloads too, as the baseline of the ratio.

Workloads: ``reachopt certify notebooks/checkpoints/unicycle-reach-avoid --refine`` (the branch and bound over
``X_0`` and the certificate over its cells; not written) and ``reachopt arch-comp run INSTANCE`` (a
continuous-time plant: validated integration, CROWN over the sampled-data graph, the property checks). The load
average is printed with the figures.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import os
import shutil
import statistics
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parent.parent
RUN = ROOT / "notebooks" / "checkpoints" / "unicycle-reach-avoid"


def _certify(package: str) -> Callable[[], str]:
    mod = importlib.import_module(f"{package}.workflows.certify_run")

    def work() -> str:
        folder = Path(tempfile.mkdtemp(prefix="bench-rounding-"))
        try:  # a copy: nothing is written next to the shipped checkpoint
            run = shutil.copytree(RUN, folder / "run")
            cert = mod.certify_run(run, refine=True, time_limit=120.0, write=False)
        finally:
            shutil.rmtree(folder, ignore_errors=True)
        return f"verified={cert['verified']} cells={len(cert.get('cells') or [])}"

    return work


def _arch_comp(package: str, name: str) -> Callable[[], str]:
    mod = importlib.import_module(f"{package}.workflows.arch_comp")

    def work() -> str:
        out = mod.run_instance(mod.instance(name), time_limit=300.0)
        return f"{out.verdict}"

    return work


def _timed(fn: Callable[[], str], rounding: Callable[[], contextlib.AbstractContextManager]) -> tuple[float, str]:
    with rounding():
        start = time.perf_counter()
        what = fn()
        return time.perf_counter() - start, what


def main(argv: list[str] | None = None) -> int:
    """Run the workloads interleaved and print their medians and ratios."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--against", default=None, help="an earlier commit to run as the baseline too")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--instance", default="tora-remain", help="a continuous-time ARCH-COMP instance")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    from reachopt.primitives.rounding import outward_rounding

    variants: dict[str, tuple[str, Callable[[], contextlib.AbstractContextManager]]] = {
        "rounded": ("reachopt", outward_rounding),
        "nearest": ("reachopt", lambda: outward_rounding(False)),
    }
    if args.against:
        sys.path.insert(0, str(Path(__file__).resolve().parent))
        from bench_against import import_revision

        variants[args.against] = (import_revision(args.against, ROOT), contextlib.nullcontext)
    workloads = {"certify --refine (unicycle)": _certify, f"arch-comp {args.instance}": None}
    print(f"load average before: {os.getloadavg()[0]:.2f}")
    for label, make in workloads.items():
        fns = {v: (make(pkg) if make else _arch_comp(pkg, args.instance)) for v, (pkg, _) in variants.items()}
        times: dict[str, list[float]] = {v: [] for v in variants}
        results: dict[str, str] = {}
        for _ in range(args.repeats):
            for v, fn in fns.items():
                seconds, results[v] = _timed(fn, variants[v][1])
                times[v].append(seconds)
        base = args.against or "nearest"
        med = {v: statistics.median(t) for v, t in times.items()}
        print(f"{label}:")
        for v in variants:
            print(f"  {v:>10}: median {med[v]:7.3f} s over {args.repeats} ({results[v]}), "
                  f"{med[v] / med[base]:.3f}x {base}")
    print(f"load average after: {os.getloadavg()[0]:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
