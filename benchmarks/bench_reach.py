"""Median milliseconds per training-like epoch: T-step reach + a loss on the boxes + backward.

    python benchmarks/bench_reach.py [--repeats 20] [--threads 1] [--compile]

Cases: unicycle (MLP 3-16-32-16-2, 24 steps) and quadrotor (6-24-48-24-3, 20 steps), each with CROWN
and IBP, float32, eager; with ``--compile`` also the torch.compile-d one-step CROWN (its compile time is
printed separately). Reference on this 2-core machine (DESIGN.md section 7): auto_LiRPA 0.7.1 about 850 ms
per unicycle CROWN epoch; target <= 60 ms, moonshot <= 15 ms. The script also prints the forward-only time.
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

import reachopt as ro


def _case(name: str):
    gen = torch.Generator().manual_seed(0)
    if name == "unicycle":
        system = ro.systems.Unicycle()
        policy = ro.policies.MLP(3, [16, 32, 16], 2, init="paper", generator=gen)
        x0 = ro.Box([0.0, 0.0, 0.0], [1.0, 1.0, 0.5236])
        return ro.ClosedLoop(system, policy), x0, 24
    system = ro.systems.Quadrotor6D()
    policy = ro.policies.MLP(6, [24, 48, 24], 3, init="paper", generator=gen)
    x0 = ro.Box([0, 0, 0, -0.5, -0.5, -0.5], [1, 1, 1, 0.5, 0.5, 0.5])
    return ro.ClosedLoop(system, policy), x0, 20


def _epoch(loop, x0, horizon, method, backward=True, **options):
    tube = ro.reach(loop, x0, horizon, method=method, **options)
    loss = sum(b.width[:2].prod() + (b.center[:2] - 5.0).norm() for b in tube[1:])
    if backward:
        loss.backward()
    return float(loss.detach())


def bench(name: str, method: str, repeats: int, **options) -> tuple[float, float, float]:
    loop, x0, horizon = _case(name)
    t = time.perf_counter()
    _epoch(loop, x0, horizon, method, **options)  # capture (+ compile) + warm-up
    with torch.no_grad():
        _epoch(loop, x0, horizon, method, backward=False, **options)
    first = time.perf_counter() - t
    fwd, full = [], []
    for _ in range(repeats):
        loop.zero_grad()
        t = time.perf_counter()
        with torch.no_grad():
            _epoch(loop, x0, horizon, method, backward=False, **options)
        fwd.append(time.perf_counter() - t)
        t = time.perf_counter()
        _epoch(loop, x0, horizon, method, **options)
        full.append(time.perf_counter() - t)
    return 1000 * statistics.median(fwd), 1000 * statistics.median(full), first


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads (0: torch's default)")
    parser.add_argument("--compile", action="store_true", help="also time the compiled one-step CROWN")
    args = parser.parse_args()
    if args.threads > 0:
        torch.set_num_threads(args.threads)
    print(f"torch {torch.__version__}, threads {torch.get_num_threads()}, float32")
    print(f"{'case':<28} {'forward ms':>11} {'fwd+bwd ms':>11} {'first call s':>13}")
    variants = [("crown", {}), ("ibp", {})] + ([("crown", {"compile": True})] if args.compile else [])
    for name in ("unicycle", "quadrotor"):
        for method, options in variants:
            f, fb, first = bench(name, method, args.repeats, **options)
            label = f"{name} {method}" + (" compiled" if options else "")
            print(f"{label:<28} {f:11.2f} {fb:11.2f} {first:13.1f}")
    print("reference: auto_LiRPA 0.7.1 unicycle CROWN fwd+bwd ~850 ms (DESIGN.md 7); target <= 60, moonshot <= 15")


if __name__ == "__main__":
    main()
