"""Median milliseconds per training-like epoch: T-step reach + a loss on the boxes + backward.

    python benchmarks/bench_reach.py [--repeats 20]

Cases: unicycle (MLP 3-16-32-16-2, 24 steps) and quadrotor (6-24-48-24-3, 20 steps), each with CROWN
and IBP, float32. Reference on this 2-core machine (DESIGN.md section 7): auto_LiRPA 0.7.1 about 850 ms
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


def _epoch(loop, x0, horizon, method, backward=True):
    tube = ro.reach(loop, x0, horizon, method=method)
    loss = sum(b.width[:2].prod() + (b.center[:2] - 5.0).norm() for b in tube[1:])
    if backward:
        loss.backward()
    return float(loss.detach())


def bench(name: str, method: str, repeats: int) -> tuple[float, float]:
    loop, x0, horizon = _case(name)
    _epoch(loop, x0, horizon, method)  # capture + warm-up
    fwd, full = [], []
    for _ in range(repeats):
        loop.zero_grad()
        t = time.perf_counter()
        with torch.no_grad():
            _epoch(loop, x0, horizon, method, backward=False)
        fwd.append(time.perf_counter() - t)
        t = time.perf_counter()
        _epoch(loop, x0, horizon, method)
        full.append(time.perf_counter() - t)
    return 1000 * statistics.median(fwd), 1000 * statistics.median(full)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=20)
    args = parser.parse_args()
    torch.set_num_threads(max(1, torch.get_num_threads()))
    print(f"torch {torch.__version__}, threads {torch.get_num_threads()}, float32")
    print(f"{'case':<24} {'forward ms':>11} {'fwd+bwd ms':>11}")
    for name in ("unicycle", "quadrotor"):
        for method in ("crown", "ibp"):
            f, fb = bench(name, method, args.repeats)
            print(f"{name + ' ' + method:<24} {f:11.2f} {fb:11.2f}")
    print("reference: auto_LiRPA 0.7.1 unicycle CROWN fwd+bwd ~850 ms (DESIGN.md 7); target <= 60, moonshot <= 15")


if __name__ == "__main__":
    main()
