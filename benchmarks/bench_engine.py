"""The public default against the paths it replaced: one training-like epoch of ``ro.reach`` (forward and backward).

    python benchmarks/bench_engine.py [--against REV] [--repeats 20] [--rounds 3]

Variants, each in a fresh process with 1 torch thread, timed as the median of ``--repeats`` epochs after a warm-up
(24 unicycle steps, 20 quadrotor steps, the policy of ``bench_reach.py``, a volume-plus-goal loss on every box):

* ``default``: ``ro.reach(loop, X0, T, method="crown")`` of this checkout (the engine's fast tube);
* ``reference``: ``method=CROWN(fast=False)`` of this checkout (rounded outward, what certificates run);
* with ``--against REV`` (e.g. the previous commit), the package at ``REV`` (``git archive`` into a temporary folder,
  first on ``PYTHONPATH``): ``REV default`` (``method="crown"`` there) and ``REV fast`` (``CROWN(fast=True)``).

The variants run in turn, ``--rounds`` times (so that a changing load slows all alike); the median over the rounds
is printed, with ratios against ``REV fast`` where it was measured (else ``reference``), and the load average.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_rounding import ROOT, _extract

_WORKER = r"""
import json, statistics, sys, time
import torch
torch.set_num_threads(1)
import reachopt as ro
from reachopt.verifiers.core import CROWN
case, variant, repeats = sys.argv[1], sys.argv[2], int(sys.argv[3])
gen = torch.Generator().manual_seed(0)
if case == "unicycle":
    loop = ro.ClosedLoop(ro.systems.Unicycle(), ro.policies.MLP(3, [16, 32, 16], 2, init="paper", generator=gen))
    x0, horizon = ro.Box([0.0, 0.0, 0.0], [1.0, 1.0, 0.5236]), 24
else:
    loop = ro.ClosedLoop(ro.systems.Quadrotor6D(), ro.policies.MLP(6, [24, 48, 24], 3, init="paper", generator=gen))
    x0, horizon = ro.Box([0, 0, 0, -0.5, -0.5, -0.5], [1, 1, 1, 0.5, 0.5, 0.5]), 20
method = {"default": "crown", "reference": CROWN(fast=False), "fast": CROWN(fast=True)}[variant]
def epoch():
    tube = ro.reach(loop, x0, horizon, method=method)
    lo = torch.stack([b.lower for b in tube[1:]]); up = torch.stack([b.upper for b in tube[1:]])
    ((up - lo)[..., :2].prod(-1) + ((up + lo)[..., :2] / 2 - 5.0).norm(dim=-1)).sum().backward()
epoch(); epoch()
times = []
for _ in range(repeats):
    loop.zero_grad()
    t = time.perf_counter(); epoch(); times.append(time.perf_counter() - t)
print(json.dumps({"ms": 1000 * statistics.median(times)}))
"""


def _run(path: Path, case: str, variant: str, repeats: int) -> float:
    env = {**os.environ, "PYTHONPATH": str(path)}  # and cwd: ``python -c`` puts the working directory first
    out = subprocess.run([sys.executable, "-c", _WORKER, case, variant, str(repeats)], cwd=path, env=env,
                         check=True, capture_output=True, text=True)
    return json.loads(out.stdout.strip().splitlines()[-1])["ms"]


def main(argv: list[str] | None = None) -> int:
    """Print the epoch times of every variant, with ratios and the load average."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--against", default=None, help="a git revision to compare with")
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--rounds", type=int, default=3)
    args = parser.parse_args(argv)
    base = _extract(args.against) if args.against else None
    print(f"load average before: {os.getloadavg()[0]:.2f}")
    print(f"{'case':10s} {'variant':22s} {'fwd+bwd ms':>11s} {'ratio':>7s}")
    for case in ("unicycle", "quadrotor"):
        rows = [("default", ROOT, "default"), ("reference", ROOT, "reference")]
        if base is not None:
            rows += [(f"{args.against} default", base, "default"), (f"{args.against} fast", base, "fast")]
        runs = [{label: _run(path, case, variant, args.repeats) for label, path, variant in rows}
                for _ in range(args.rounds)]
        ms = {label: statistics.median(r[label] for r in runs) for label, _, _ in rows}
        anchor = ms.get(f"{args.against} fast", ms["reference"])
        for label, value in ms.items():
            print(f"{case:10s} {label:22s} {value:11.2f} {value / anchor:7.3f}")
    print(f"load average after: {os.getloadavg()[0]:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
