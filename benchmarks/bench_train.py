"""Whole training runs: wall time including compile, the certificate, and memory over the run.

    python benchmarks/bench_train.py vdp [--epochs 5000]
    python benchmarks/bench_train.py unicycle [--epochs 20000] [--out DIR]

``vdp``: the paper's training-time comparison. The van-der-pol experiment (5,000 epochs) with ``reachopt``'s
default training (fast CROWN path, compiled: the experiment has 2,000 epochs or more), then the numerical-gradient
baseline of [`reachopt.training.baselines`][reachopt.training.baselines] (unsound corner bounds, central differences;
the paper's comparison), both timed in this process; prints both and their ratio (issue 10: >= 4x).

``unicycle``: ``reachopt train unicycle-reach-avoid`` as the command line runs it (20,000 epochs, the default fast
path, compiled), timed from the start including the compile, then certified in float64 as the command does
(``refine="auto"``: X_0 whole, refined into cells where that fails; timed too), and, for comparison with the
shipped run in docs/results.md, with a 4 x 4 x 4 partition of X_0 (issue 10: <= 3 minutes, the same certificate
outcome as the shipped run).

Both sample the process's resident memory every half second during training and print it at the start, at 10%,
50% and 100% of the run and its maximum (issue 10: flat over the epochs). ``REACHOPT_CACHE_DIR`` chooses the kernel
cache (a cold compile: an empty directory).
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import threading
import time
from pathlib import Path

import torch

from reachopt.training.baselines import train_numerical_gradient
from reachopt.training.experiments import get_experiment
from reachopt.training.train import train


class MemorySampler(threading.Thread):
    """Resident set size of this process (MiB), sampled every ``period`` seconds until stopped."""

    def __init__(self, period: float = 0.5) -> None:
        super().__init__(daemon=True)
        self.period, self.samples, self._stop_event = period, [], threading.Event()

    @staticmethod
    def rss_mib() -> float:
        """Current resident set size in MiB (Linux ``/proc``)."""
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20

    def run(self) -> None:
        while not self._stop_event.is_set():
            self.samples.append(self.rss_mib())
            self._stop_event.wait(self.period)

    def stop(self) -> dict[str, float]:
        """Stop sampling; RSS at the start, at 10%, 50% and 100% of the samples, and the maximum."""
        self._stop_event.set()
        self.join()
        s = self.samples or [self.rss_mib()]
        pick = {f"{int(100 * q)}%": round(s[min(len(s) - 1, int(q * (len(s) - 1)))], 1) for q in (0.1, 0.5, 1.0)}
        return {"start": round(s[0], 1), **pick, "max": round(max(s), 1), "samples": len(s)}


def vdp(epochs: int) -> None:
    """Van der Pol: reachopt's default training against the numerical-gradient baseline, same process."""
    exp = get_experiment("van-der-pol")
    sampler = MemorySampler()
    sampler.start()
    start = time.perf_counter()
    ours = train(exp, None, epochs=epochs, progress=False)
    ours_s = time.perf_counter() - start
    memory = sampler.stop()
    start = time.perf_counter()
    base = train_numerical_gradient(exp, epochs=epochs)
    base_s = time.perf_counter() - start
    print(json.dumps({"experiment": exp.name, "epochs": epochs,
                      "compiled": exp.with_overrides(epochs=epochs).train.use_compile(),
                      "reachopt_s": round(ours_s, 1), "reachopt_first_epoch_s": round(ours.history[0]["seconds"], 1),
                      "reachopt_final_loss": ours.final_loss, "baseline_s": round(base_s, 1),
                      "baseline_final_loss": base.losses[-1], "speedup": round(base_s / ours_s, 2),
                      "rss_mib": memory}))


def unicycle(epochs: int, out: Path) -> None:
    """The paper's reach-avoid run as ``reachopt train`` runs it, then the partitioned float64 certificate."""
    from reachopt.workflows.certify_run import certify_run

    sampler = MemorySampler()
    sampler.start()
    start = time.perf_counter()
    result = train(get_experiment("unicycle-reach-avoid"), out, epochs=epochs, progress=False, overwrite=True)
    wall = time.perf_counter() - start
    memory = sampler.stop()
    start = time.perf_counter()
    cert = certify_run(out, refine="auto")
    certify_s = time.perf_counter() - start
    grid = certify_run(out, partition=(4, 4, 4), write=False)
    seconds = sorted(h["seconds"] for h in result.history)
    refined = cert.get("refine") or {}
    print(json.dumps({"experiment": "unicycle-reach-avoid", "epochs": result.epochs,
                      "wall_s_incl_compile": round(wall, 1), "certify_s": round(certify_s, 1),
                      "first_epoch_s": round(result.history[0]["seconds"], 1),
                      "median_epoch_ms": round(1000 * seconds[len(seconds) // 2], 2), "final_loss": result.final_loss,
                      "verified": cert["verified"], "goal_step": cert.get("goal_step"),
                      "refined_cells": refined.get("cells"), "verified_partition_444": grid["verified"],
                      "goal_margin_444": max(grid["goal_margin_per_step"]),
                      "policy_sha256": cert.get("policy_sha256"), "rss_mib": memory}))


def main() -> None:
    """Command line entry point."""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("which", choices=("vdp", "unicycle"))
    parser.add_argument("--epochs", type=int, default=None, help="default: the experiment's (5,000 / 20,000)")
    parser.add_argument("--out", type=Path, default=None, help="unicycle: run directory (default: a temporary one)")
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads (0: torch's default)")
    args = parser.parse_args()
    if args.threads > 0:
        torch.set_num_threads(args.threads)
    print(f"torch {torch.__version__}, threads {torch.get_num_threads()}, no GPU; load average at start "
          f"{os.getloadavg()[0]:.2f} on {os.cpu_count()} cores", flush=True)
    if args.which == "vdp":
        vdp(args.epochs or get_experiment("van-der-pol").train.epochs)
    else:
        out = args.out or Path(tempfile.mkdtemp(prefix="reachopt-bench-unicycle-"))
        unicycle(args.epochs or get_experiment("unicycle-reach-avoid").train.epochs, out)
    print(f"load average at end {os.getloadavg()[0]:.2f}", flush=True)


if __name__ == "__main__":
    main()
