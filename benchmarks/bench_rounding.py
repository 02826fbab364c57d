"""The cost of outward rounding: certification and an ARCH-COMP instance, with and without it, interleaved.

    python benchmarks/bench_rounding.py [--against REV] [--repeats 3] [--instance tora-remain]

Each workload runs alternately with float64 bounds rounded outward (the default,
[reachopt.primitives.rounding][]) and without it (``outward_rounding(False)``: round-to-nearest, what the bounds
were before), each in a fresh process with 1 torch thread, timed after one warm-up run in that process; the ratio
of the median wall times is printed. With ``--against REV`` the package as it was at commit ``REV`` (``git
archive`` into a temporary folder, first on ``PYTHONPATH``) runs the same workloads too, as the baseline.

Workloads: ``reachopt certify notebooks/checkpoints/unicycle-reach-avoid --refine`` (the branch and bound over
``X_0`` and the certificate over its cells; a copy of the run, nothing written next to it) and ``reachopt arch-comp
run INSTANCE`` (a continuous-time plant: validated integration, CROWN over the sampled-data graph, the property
checks). The load average is printed with the figures.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
from pathlib import Path

from bench_sampled_train import extract

ROOT = Path(__file__).resolve().parent.parent

_WORKER = r"""
import contextlib, json, shutil, sys, tempfile, time
from pathlib import Path
import torch
torch.set_num_threads(1)
workload, mode, arg = sys.argv[1], sys.argv[2], sys.argv[3]
if mode == "none":
    ctx = contextlib.nullcontext
else:
    from reachopt.primitives.rounding import outward_rounding
    ctx = lambda: outward_rounding(mode == "on")
def certify():
    from reachopt.workflows.certify_run import certify_run
    folder = Path(tempfile.mkdtemp())
    try:
        run = shutil.copytree(arg, folder / "run")
        cert = certify_run(run, refine=True, time_limit=120.0, write=False)
    finally:
        shutil.rmtree(folder, ignore_errors=True)
    return f"verified={cert['verified']} cells={len(cert.get('cells') or [])}"
def arch_comp():
    from reachopt.workflows.arch_comp import instance, run_instance
    return run_instance(instance(arg), time_limit=300.0).verdict
fn = certify if workload == "certify" else arch_comp
with ctx():
    fn()
    start = time.perf_counter()
    what = fn()
    print(json.dumps({"seconds": time.perf_counter() - start, "result": what}))
"""


def _run(path: Path, workload: str, mode: str, arg: str) -> dict:
    env = {**os.environ, "PYTHONPATH": str(path)}  # and cwd: ``python -c`` puts the working directory first
    out = subprocess.run([sys.executable, "-c", _WORKER, workload, mode, arg], cwd=path, env=env, check=True,
                         capture_output=True, text=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main(argv: list[str] | None = None) -> int:
    """Run the workloads interleaved and print their medians and ratios."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--against", default=None, help="an earlier commit to run as the baseline too")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--instance", default="tora-remain", help="a continuous-time ARCH-COMP instance")
    args = p.parse_args(argv)
    variants = {"rounded": (ROOT, "on"), "nearest": (ROOT, "off")}
    if args.against:
        variants[args.against] = (extract(args.against), "none")
    workloads = {"certify --refine (unicycle)": ("certify", str(ROOT / "notebooks/checkpoints/unicycle-reach-avoid")),
                 f"arch-comp {args.instance}": ("arch-comp", args.instance)}
    print(f"load average before: {os.getloadavg()[0]:.2f}")
    for label, (workload, arg) in workloads.items():
        times: dict[str, list[float]] = {v: [] for v in variants}
        results: dict[str, str] = {}
        for _ in range(args.repeats):
            for v, (path, mode) in variants.items():
                out = _run(path, workload, mode, arg)
                times[v].append(out["seconds"])
                results[v] = out["result"]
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
