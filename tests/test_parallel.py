"""Executors: serial and Ray runs give the same certificates bit for bit; a killed worker changes nothing.

The Ray tests start one local instance for the module (``num_cpus=2``) and are skipped when Ray is not
installed (it is part of the ``test`` extra, so CI runs them).
"""

from __future__ import annotations

import _thread
import json
import os
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import torch

from reachopt.errors import ConfigError
from reachopt.parallel import RayExecutor, SerialExecutor, make_executor
from reachopt.verifiers.core import CROWN
from reachopt.workflows.certify_run import certify_run
from reachopt.workflows.compare import compare

SHIPPED = Path(__file__).resolve().parent.parent / "notebooks" / "checkpoints" / "double-integrator"
TIMING = ("seconds", "settings")  # what may differ between runs: wall times and where the work ran


def _double(shared, unit):
    return shared * unit


def test_serial_executor_keeps_order_and_times_each_unit():
    out = SerialExecutor().map(_double, [3, 1, 2], shared=10, progress=False, tally=str)
    assert [r.value for r in out] == [30, 10, 20] and all(r.seconds >= 0 for r in out)


def test_no_workers_means_no_ray():
    """Without --workers / --ray-address the serial executor is used and Ray is never imported."""
    code = ("import sys; from reachopt.parallel import make_executor; from reachopt.workflows.certify_run import "
            "certify_run; e = make_executor(); assert type(e).__name__ == 'SerialExecutor'; "
            "assert 'ray' not in sys.modules, 'ray was imported'")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr


def test_missing_ray_is_a_clear_error(monkeypatch):
    import builtins

    real = builtins.__import__

    def no_ray(name, *args, **kwargs):
        if name == "ray" or name.startswith("ray."):
            raise ImportError("No module named 'ray'")
        return real(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_ray)
    with pytest.raises(ConfigError, match=r"need Ray.*pip install -e '\.\[ray\]'"):
        make_executor(workers=2)


def test_bad_worker_count_and_unreachable_cluster_fail_before_any_work():
    pytest.importorskip("ray")
    with pytest.raises(ConfigError, match="workers must be >= 1"):
        RayExecutor(workers=0)
    start = time.perf_counter()
    with pytest.raises(ConfigError, match=r"cannot reach a Ray cluster at 127\.0\.0\.1:1"):
        RayExecutor(address="127.0.0.1:1")
    with pytest.raises(ConfigError, match="not 'auto' or HOST:PORT"):
        RayExecutor(address="nowhere")
    assert time.perf_counter() - start < 30


# ------------------------------------------------------------------------------------------------ on Ray
@pytest.fixture(scope="module")
def ray_pool():
    ray = pytest.importorskip("ray")
    if ray.is_initialized():
        ray.shutdown()
    pool = RayExecutor(workers=2)
    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])  # test-module classes travel by value
    yield pool
    pool.close()


@pytest.fixture
def run_dir(tmp_path) -> Path:
    dst = tmp_path / "run"
    shutil.copytree(SHIPPED, dst)
    (dst / "certificate.json").unlink()
    return dst


def _without_timing(cert: dict) -> str:
    return json.dumps({k: v for k, v in cert.items() if k not in TIMING}, sort_keys=True)


def test_ray_certificate_is_bit_for_bit_the_serial_one(ray_pool, run_dir):
    serial = certify_run(run_dir, verifier="milp", partition=(2, 1), write=False, cells_per_task=1)
    parallel = certify_run(run_dir, verifier="milp", partition=(2, 1), write=False, executor=ray_pool,
                           cells_per_task=1)
    assert serial["verified"] and _without_timing(serial) == _without_timing(parallel)
    assert parallel["settings"]["executor"] == "ray" and len(parallel["settings"]["task_seconds"]) == 2
    crown = certify_run(run_dir, verifier="crown", partition=(4, 4), write=False, cells_per_task=3)
    assert _without_timing(crown) == _without_timing(certify_run(run_dir, verifier="crown", partition=(4, 4),
                                                                 write=False, executor=ray_pool, cells_per_task=3))


class KillOnce(CROWN):
    """CROWN whose first step kills the worker process running it (once, recorded by a marker file)."""

    name = "crown"

    def __init__(self, marker: str) -> None:
        super().__init__()
        self.marker = marker

    def stepper(self, loop, dtype, device):
        step = super().stepper(loop, dtype, device)

        def once(box):
            if not os.path.exists(self.marker):
                Path(self.marker).touch()
                os._exit(1)  # the worker dies mid-task; Ray runs the task again on another worker
            return step(box)

        return once


def test_a_killed_worker_is_retried_and_the_result_is_unchanged(ray_pool, run_dir, tmp_path):
    marker = tmp_path / "killed"
    reference = certify_run(run_dir, verifier="crown", partition=(4, 4), write=False, cells_per_task=4)
    cert = certify_run(run_dir, verifier=KillOnce(str(marker)), partition=(4, 4), write=False, executor=ray_pool,
                       cells_per_task=4)
    assert marker.exists(), "no worker was killed: the test did not test anything"
    assert _without_timing(cert) == _without_timing(reference)


class Slow(CROWN):
    """CROWN that takes a while per step (to interrupt a run in the middle)."""

    name = "crown"

    def stepper(self, loop, dtype, device):
        step = super().stepper(loop, dtype, device)

        def slow(box):
            time.sleep(0.5)
            return step(box)

        return slow


def test_ctrl_c_leaves_no_partial_certificate(ray_pool, run_dir):
    timer = threading.Timer(3.0, _thread.interrupt_main)
    timer.start()
    try:
        with pytest.raises(KeyboardInterrupt):
            certify_run(run_dir, verifier=Slow(), partition=(8, 8), executor=ray_pool)
    finally:
        timer.cancel()
    assert not (run_dir / "certificate.json").exists()
    assert not list(run_dir.glob("*.tmp"))


def test_compare_on_ray_gives_the_serial_rows(ray_pool):
    names = ["ibp", "crown", "sampling", "bogus"]
    serial = compare("double-integrator", names, horizon=2, case_dir=None)
    parallel = compare("double-integrator", names, horizon=2, case_dir=None, executor=ray_pool)
    key = [(r.verifier, r.step, r.lower, r.upper, r.status) for r in serial.rows]
    assert key == [(r.verifier, r.step, r.lower, r.upper, r.status) for r in parallel.rows]
    assert parallel.skipped == serial.skipped and parallel.ok


def test_cli_certify_with_workers(ray_pool, run_dir, capsys):
    """``reachopt certify DIR --workers 2`` (reusing this process's Ray instance) writes a Ray-made certificate."""
    from reachopt.cli.main import main

    assert main(["certify", str(run_dir), "--verifier", "crown", "--partition", "4", "4", "--workers", "2"]) == 0
    cert = json.loads((run_dir / "certificate.json").read_text())
    assert cert["verified"] and cert["settings"]["executor"] == "ray"
    assert torch.tensor(cert["boxes"]).shape[0] == cert["horizon"] + 1


def test_suite_instances_on_ray_give_the_serial_verdicts(ray_pool):
    """``reachopt arch-comp run all --workers N``: instances are units; verdicts and boxes as in a serial run."""
    from reachopt.workflows.arch_comp import INSTANCES
    from reachopt.workflows.arch_comp.runner import run_instance_file

    paths = [str(INSTANCES[n]) for n in ("vcas-middle-19.5", "vcas-middle-25.5")]
    serial = SerialExecutor().map(run_instance_file, paths, shared=(60.0, 1))
    parallel = ray_pool.map(run_instance_file, paths, shared=(60.0, 1))
    assert [u.value.verdict for u in parallel] == [u.value.verdict for u in serial] == ["verified", "falsified"]
    assert all(a.value.to_json()["boxes"] == b.value.to_json()["boxes"] for a, b in zip(serial, parallel, strict=True))


def test_refinement_on_ray_finds_the_serial_cells(ray_pool, tmp_path):
    """``certify --refine --workers N``: each round's cells are bounded in tasks; cover, verdict and boxes agree."""
    run = tmp_path / "ura"
    shutil.copytree(SHIPPED.parent / "unicycle-reach-avoid", run)
    serial = certify_run(run, refine=True, time_limit=120, write=False, progress=False)
    parallel = certify_run(run, refine=True, time_limit=120, write=False, progress=False, executor=ray_pool)
    assert serial["verified"] and parallel["verified"]
    assert parallel["cells"] == serial["cells"] and parallel["boxes"] == serial["boxes"]
