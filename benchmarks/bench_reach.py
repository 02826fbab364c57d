"""Milliseconds per training-like epoch: T-step CROWN reach + a loss on the boxes + backward, float32.

    python benchmarks/bench_reach.py [--repeats 20] [--threads 1] [--compile] [--cases unicycle quadrotor]
                                     [--cells 64]

Cases: unicycle (MLP 3-16-32-16-2, 24 steps) and quadrotor (6-24-48-24-3, 20 steps). Rows, each timed in
this run (so that the ratios survive a loaded machine):

* ``today``: the reference CROWN under autograd (``CROWN(fast=False)``, what training used before the fast path);
* ``fast``: the fast path eager (``CROWN(fast=True)``);
* with ``--compile``: ``today compiled`` (``torch.compile`` of the one-step reference, the former compiled path)
  and ``compiled`` (the fast path's compiled kernels, ``ro.reach(..., compile=True)``). Both compile into fresh
  cache directories (ours and Inductor's, unless ``TORCHINDUCTOR_CACHE_DIR`` is set), so ``first call`` is a cold
  compile (Inductor's precompiled headers, once per machine under the system's temporary folder, are kept: a
  fresh install's first call is ``bench_compile_first_call.py``'s); a second process then loads our kernels from
  that directory and reports its first epoch (load + run) as ``second process``;
* ``ibp``: IBP eager, for scale;
* with ``--cells N``: the fast path (eager, and compiled with ``--compile``) over ``N`` cells of X_0 in the batch
  dimension, and its ratio to one cell (issue 10: at most 3x).

Columns: median forward-only time (no autograd), median forward + backward time, the first call (capture,
compile or load, first epoch) in seconds, and the ratio of the fwd+bwd time to ``today`` (eager rows) or to
``today compiled`` (compiled rows). Targets (issue 10): unicycle compiled <= 5 ms (moonshot 3 ms, the seed's JAX
stack), eager <= 50 ms; quadrotor compiled <= 8 ms, eager <= 40 ms; first call <= 30 s; second process <= 5 s.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time

import torch

import reachopt as ro
from reachopt.bounds.compiled import compiled_step, flat_weights
from reachopt.bounds.crown import crown_bounds
from reachopt.specs import stack_boxes
from reachopt.verifiers.core import CROWN

CASES = ("unicycle", "quadrotor")


def _case(name: str, ro=ro):
    """``(closed loop, X_0, horizon)`` of a case, built with the package ``ro`` (this checkout's by default)."""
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


def _loss(lowers: torch.Tensor, uppers: torch.Tensor) -> torch.Tensor:
    """A training-like loss (volume plus goal distance) on the stacked corners ``[T, (C,) n]``, as the trainer's."""
    return ((uppers - lowers)[..., :2].prod(-1) + ((uppers + lowers)[..., :2] / 2 - 5.0).norm(dim=-1)).sum()


def _reach_boxes(loop, x0, horizon, method, cells):
    """The stacked corners of ``R_1 .. R_T`` (of every cell with a partition), as the trainer stacks them."""
    tube = ro.reach(loop, x0, horizon, method=method, partition=cells)
    return stack_boxes(tube.cells[1:] if cells is not None else tube[1:])


def _today_compiled_boxes(loop, x0, horizon):
    """The former compiled path: ``torch.compile`` of the reference one-step CROWN, reused every step."""
    fn = compiled_step(loop.graph, crown_bounds, x0.dtype, x0.device)
    weights = flat_weights(loop.graph.materialize(x0.dtype, x0.device))
    lo, up, lows, ups = x0.lower[None], x0.upper[None], [], []
    for _ in range(horizon):
        lo, up = fn(weights, lo, up)
        lows.append(lo)
        ups.append(up)
    return torch.cat(lows), torch.cat(ups)


def _epoch(run, backward: bool = True) -> None:
    loss = _loss(*run())
    if backward:
        loss.backward()


def bench(loop, run, repeats: int) -> tuple[float, float, float]:
    """``(forward ms, fwd+bwd ms, first call s)``: medians over ``repeats``, interleaved."""
    t = time.perf_counter()
    _epoch(run)  # capture (+ compile or load) + warm-up
    first = time.perf_counter() - t
    with torch.no_grad():
        _epoch(run, backward=False)
    fwd, full = [], []
    for _ in range(repeats):
        loop.zero_grad()
        t = time.perf_counter()
        with torch.no_grad():
            _epoch(run, backward=False)
        fwd.append(time.perf_counter() - t)
        t = time.perf_counter()
        _epoch(run)
        full.append(time.perf_counter() - t)
    return 1000 * statistics.median(fwd), 1000 * statistics.median(full), first


def second_process(name: str, cache: str) -> tuple[float, float]:
    """``(first epoch s, process wall s)`` of a fresh process that loads the compiled kernels from ``cache``."""
    code = (f"import sys, time; sys.path.insert(0, {os.path.dirname(os.path.abspath(__file__))!r}); "
            "import torch; torch.set_num_threads(1); import bench_reach as b; "
            f"loop, x0, T = b._case({name!r}); t = time.perf_counter(); "
            "b._epoch(lambda: b._reach_boxes(loop, x0, T, b.CROWN(compile=True), None)); "
            "print(time.perf_counter() - t)")
    t = time.perf_counter()
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         env={**os.environ, "REACHOPT_CACHE_DIR": cache})
    return float(out.stdout.strip().splitlines()[-1]), time.perf_counter() - t


def _rows(name: str, args) -> list[tuple[str, object, str | None]]:
    loop, x0, horizon = _case(name)
    rows = [("today", lambda: _reach_boxes(loop, x0, horizon, CROWN(fast=False), None), None),
            ("fast", lambda: _reach_boxes(loop, x0, horizon, CROWN(fast=True), None), "today")]
    if args.compile:
        rows += [("today compiled", lambda: _today_compiled_boxes(loop, x0, horizon), None),
                 ("compiled", lambda: _reach_boxes(loop, x0, horizon, CROWN(compile=True), None), "today compiled")]
    rows.append(("ibp", lambda: _reach_boxes(loop, x0, horizon, "ibp", None), "today"))
    if args.cells:
        k = round(args.cells ** (1 / x0.dim))
        cells = tuple([k] * x0.dim) if k ** x0.dim == args.cells else (args.cells,) + (1,) * (x0.dim - 1)
        rows.append((f"fast {args.cells} cells", lambda: _reach_boxes(loop, x0, horizon, CROWN(fast=True), cells),
                     "fast"))
        if args.compile:
            rows.append((f"compiled {args.cells} cells",
                         lambda: _reach_boxes(loop, x0, horizon, CROWN(compile=True), cells), "compiled"))
    return [(label, loop, run, ref) for label, run, ref in rows]


def main() -> None:
    """Command line entry point."""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads (0: torch's default)")
    parser.add_argument("--compile", action="store_true", help="also time the compiled paths (minutes)")
    parser.add_argument("--cases", nargs="*", default=list(CASES), choices=CASES)
    parser.add_argument("--cells", type=int, default=0, help="also time N cells of X_0 (e.g. 64)")
    args = parser.parse_args()
    if args.threads > 0:
        torch.set_num_threads(args.threads)
    cache = tempfile.mkdtemp(prefix="reachopt-bench-kernels-")
    os.environ["REACHOPT_CACHE_DIR"] = cache  # our kernels, and Inductor's own caches, start empty: a cold compile
    os.environ.setdefault("TORCHINDUCTOR_CACHE_DIR", tempfile.mkdtemp(prefix="reachopt-bench-inductor-"))
    print(f"torch {torch.__version__}, threads {torch.get_num_threads()}, float32, no GPU; load average at start "
          f"{os.getloadavg()[0]:.2f} on {os.cpu_count()} cores")
    print(f"{'case':<28} {'forward ms':>11} {'fwd+bwd ms':>11} {'first call s':>13} {'ratio':>16}")
    for name in args.cases:
        results: dict[str, float] = {}
        for label, loop, run, ref in _rows(name, args):
            f, fb, first = bench(loop, run, args.repeats)
            results[label] = fb
            ratio = f"{fb / results[ref]:.3f} x {ref}" if ref in results else ""
            print(f"{name + ' ' + label:<28} {f:11.2f} {fb:11.2f} {first:13.1f} {ratio:>16}", flush=True)
        if args.compile:
            epoch, wall = second_process(name, cache)
            print(f"{name + ' second process':<28} first epoch (kernels from the disk cache) {epoch:.2f} s, "
                  f"process wall incl. python and torch import {wall:.1f} s", flush=True)
    print(f"load average at end {os.getloadavg()[0]:.2f}; targets (issue 10): unicycle compiled <= 5 ms (JAX 3.1), "
          "eager <= 50 ms; quadrotor compiled <= 8 ms, eager <= 40 ms; first call <= 30 s, second process <= 5 s")


if __name__ == "__main__":
    main()
