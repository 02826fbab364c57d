"""Run files and safe dual bounds at their edges: what goes wrong on disk, and what goes small in float64.

Corrupt checkpoints are one-line errors naming the file; temporary files are removed after a failed write and when
a run starts; resuming a finished run keeps its epoch; a full disk is an error naming the file and loses nothing;
an empty row of a PSD block is not dropped from the safe SDP bound; the underflow part of the safe bounds' rounding
margin scales with the box (checked in exact rational arithmetic at subnormal and huge scales).
"""

from __future__ import annotations

import errno
import json
import math
import re
import shutil
from fractions import Fraction
from pathlib import Path

import numpy as np
import pytest
import scipy.sparse as sp
import torch
from test_safe_bounds import _exact_weak_dual

import reachopt.training.files as files
from reachopt.cli.main import main
from reachopt.errors import ReachoptError
from reachopt.solvers.safe_bounds import ConicData, column_box, dual_point, safe_bound
from reachopt.solvers.safe_psd import lambda_min_lower, psd_term, unpack_svec
from reachopt.training.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from reachopt.training.experiments import get_experiment
from reachopt.training.files import MetricsLog, RunWriteError, remove_stale_temporaries
from reachopt.training.runs import CHECKPOINT, CONFIG, METRICS, load_run
from reachopt.training.train import train

SHIPPED = Path(__file__).resolve().parent.parent / "notebooks" / "checkpoints" / "double-integrator"
ENOSPC = OSError(errno.ENOSPC, "No space left on device")


def _quick(**overrides):
    return get_experiment("double-integrator").with_overrides(stop_when_certified=False, check_every=0,
                                                             checkpoint_every=3, **overrides)


def _shipped_copy(tmp_path: Path) -> Path:
    dst = tmp_path / "run"
    shutil.copytree(SHIPPED, dst)
    return dst


def _temporaries(directory: Path) -> list[Path]:
    return sorted(directory.glob("*.tmp"))


# ------------------------------------------------------------------ 1. corrupt checkpoints
def test_corrupt_checkpoints_are_checkpoint_errors_naming_the_file(tmp_path):
    good = (SHIPPED / CHECKPOINT).read_bytes()
    state = torch.load(SHIPPED / CHECKPOINT, weights_only=True)
    path = tmp_path / CHECKPOINT
    cases = {"text": b"hello world", "short text": b"abc", "empty": b"", "truncated": good[: len(good) // 3],
             "truncated tail": good[:-40], "zip header only": good[:30]}
    for name, data in cases.items():
        path.write_bytes(data)
        with pytest.raises(CheckpointError, match="corrupt or truncated") as info:
            load_checkpoint(path)
        assert str(path) in str(info.value) and "\n" not in str(info.value), name
    torch.save({k: v for k, v in state.items() if k not in ("policy", "seed")}, path)
    with pytest.raises(CheckpointError, match=r"lacks field\(s\) \['policy', 'seed'\]"):
        load_checkpoint(path)
    torch.save([1, 2, 3], path)
    with pytest.raises(CheckpointError, match="does not hold a state dictionary"):
        load_checkpoint(path)
    torch.save({**state, "epoch": "ninety"}, path)
    with pytest.raises(CheckpointError, match=r"\['epoch'\] of the wrong type"):
        load_checkpoint(path)
    torch.save({**state, "experiment": {**state["experiment"], "system": "no-such-system"}}, path)
    with pytest.raises(CheckpointError, match="cannot be rebuilt"):
        load_run(tmp_path)
    policy = dict(state["policy"])
    policy.pop(next(iter(policy)))
    torch.save({**state, "policy": policy}, path)
    with pytest.raises(CheckpointError, match=r"cannot be rebuilt \(RuntimeError"):
        load_run(tmp_path)


class _NotAllowed:
    """A class torch's weights-only unpickler refuses."""


def test_a_pickle_torch_refuses_is_a_short_checkpoint_error(tmp_path):
    path = tmp_path / CHECKPOINT
    torch.save({"format": 1, "obj": _NotAllowed()}, path)
    with pytest.raises(CheckpointError, match="corrupt or truncated") as info:
        load_checkpoint(path)
    assert len(str(info.value)) < 400 and str(path) in str(info.value)


@pytest.mark.parametrize("content", [b"hello world", b"\x80\x02}q\x00(X\x01"])
def test_certify_on_a_corrupt_checkpoint_prints_one_line(tmp_path, capsys, content):
    run = _shipped_copy(tmp_path)
    (run / CHECKPOINT).write_bytes(content)
    assert main(["certify", str(run)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err
    assert err.startswith("reachopt: error: checkpoint ") and str(run / CHECKPOINT) in err


# ------------------------------------------------------------------ 2. temporary files
def test_stale_temporaries_are_removed_when_a_run_starts_or_resumes(tmp_path):
    run = tmp_path / "run"
    train(_quick(), run, progress=False, epochs=2)
    stale = [run / "checkpoint.pt.k1ll3d.tmp", run / "config.json.a8.tmp", run / "metrics.jsonl.zz.tmp",
             run / "certificate.json.tmp", run / "reach.png.q.tmp"]
    keep = [run / "notes.tmp", run / "other.pt.x.tmp"]
    for p in stale + keep:
        p.write_bytes(b"half a file")
    result = train(_quick(), run, resume=True, progress=False, epochs=3)
    assert result.epochs == 3
    assert not any(p.exists() for p in stale) and all(p.exists() for p in keep)
    (run / "checkpoint.pt.again.tmp").write_bytes(b"x")
    train(_quick(), run, overwrite=True, progress=False, epochs=1)
    assert _temporaries(run) == sorted(keep)
    assert remove_stale_temporaries(tmp_path / "missing", [CHECKPOINT]) == []


def test_a_failed_or_interrupted_write_removes_its_temporary_file(tmp_path, monkeypatch):
    path = tmp_path / CHECKPOINT
    save_checkpoint(path, {"epoch": 1})
    before = path.read_bytes()
    for exc in (ENOSPC, KeyboardInterrupt()):
        def failing(fd, data, exc=exc):
            files.os.write(fd, data[: len(data) // 2])  # half the file lands, then the write fails
            raise exc
        monkeypatch.setattr(files, "_write_all", failing)
        with pytest.raises(type(exc)):
            save_checkpoint(path, {"epoch": 2})
        assert _temporaries(tmp_path) == [] and path.read_bytes() == before
    monkeypatch.undo()

    def unserialisable(fh):
        raise TypeError("cannot pickle")
    with pytest.raises(TypeError):
        files.atomic_write(path, unserialisable)
    assert _temporaries(tmp_path) == [] and path.read_bytes() == before


# ------------------------------------------------------------------ 3. resume from the final checkpoint
def test_resuming_a_finished_run_keeps_its_epoch_and_loss(tmp_path):
    run = tmp_path / "run"
    first = train(_quick(), run, progress=False, epochs=3)
    again = train(_quick(), run, resume=True, progress=False)
    assert (again.epochs, again.stopped, again.history) == (3, "completed", [])
    assert again.final_loss == first.final_loss and load_checkpoint(run / CHECKPOINT)["epoch"] == 3
    stopped = tmp_path / "stopped"
    early = train(_quick(patience=2, min_delta=1e12), stopped, progress=False, epochs=50)
    assert (early.epochs, early.stopped) == (3, "early-stopped")
    again = train(_quick(), stopped, resume=True, progress=False)
    assert (again.epochs, again.stopped) == (3, "early-stopped")
    assert load_checkpoint(stopped / CHECKPOINT)["epoch"] == 3
    assert [r["epoch"] for r in map(json.loads, (stopped / METRICS).read_text().splitlines())] == [0, 1, 2]


def test_resuming_the_shipped_certified_run_keeps_epoch_90(tmp_path):
    run = _shipped_copy(tmp_path)
    epoch = load_checkpoint(run / CHECKPOINT)["epoch"]
    result = train(get_experiment("double-integrator"), run, resume=True, progress=False)
    assert (result.epochs, result.stopped) == (epoch, "certified")
    assert load_run(run).epoch == epoch and epoch < get_experiment("double-integrator").train.epochs


# ------------------------------------------------------------------ 4. a full disk
def _disk_full_for(monkeypatch, marker: bytes | None = None):
    """Writes fail with ENOSPC (only those of data starting with ``marker``, when given)."""
    real = files._write_all

    def write(fd, data):
        if marker is None or bytes(data[: len(marker)]) == marker:
            raise OSError(errno.ENOSPC, "No space left on device")
        real(fd, data)
    monkeypatch.setattr(files, "_write_all", write)


def test_disk_full_names_the_file_and_keeps_the_last_checkpoint(tmp_path, monkeypatch):
    run = tmp_path / "run"
    train(_quick(), run, progress=False, epochs=3)
    before = (run / CHECKPOINT).read_bytes()
    _disk_full_for(monkeypatch, marker=b"PK")  # torch checkpoints are zip files
    with pytest.raises(RunWriteError, match="No space left on device") as info:
        train(_quick(), run, resume=True, progress=False, epochs=6)
    assert isinstance(info.value, ReachoptError) and info.value.errno == errno.ENOSPC
    assert str(run / CHECKPOINT) in str(info.value)
    assert (run / CHECKPOINT).read_bytes() == before and _temporaries(run) == []
    monkeypatch.undo()
    resumed = train(_quick(), run, resume=True, progress=False, epochs=6)
    assert resumed.epochs == 6
    assert [r["epoch"] for r in map(json.loads, (run / METRICS).read_text().splitlines())] == list(range(6))


def test_disk_full_on_config_and_metrics_names_the_file(tmp_path, monkeypatch, capsys):
    run = tmp_path / "run"
    train(_quick(), run, progress=False, epochs=3)
    config, metrics = (run / CONFIG).read_bytes(), (run / METRICS).read_bytes()
    _disk_full_for(monkeypatch)
    with pytest.raises(RunWriteError, match=re.escape(str(run / CONFIG))):
        train(_quick(), run, resume=True, progress=False, epochs=4)
    assert (run / CONFIG).read_bytes() == config and (run / METRICS).read_bytes() == metrics
    with pytest.raises(RunWriteError, match=re.escape(str(run / METRICS))):
        files.atomic_write_text(run / METRICS, "")
    assert (run / METRICS).read_bytes() == metrics and _temporaries(run) == []
    assert main(["train", "double-integrator", "--out", str(run), "--resume", "--no-progress", "--threads", "0"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and str(run / CONFIG) in err and "No space left on device" in err


def test_a_failed_metrics_append_leaves_whole_lines(tmp_path, monkeypatch):
    path = tmp_path / METRICS
    log = MetricsLog(path)
    log.write('{"epoch": 0}')

    def half_then_full(fd, data):
        files.os.write(fd, data[: len(data) // 2])
        raise OSError(errno.ENOSPC, "No space left on device")
    monkeypatch.setattr(files, "_write_all", half_then_full)
    with pytest.raises(RunWriteError, match=re.escape(str(path))):
        log.write('{"epoch": 1, "loss": 0.5}')
    log.close()
    assert path.read_text() == '{"epoch": 0}\n'


def test_disk_full_while_plotting_names_the_figures(tmp_path, monkeypatch):
    import reachopt.plotting.runs as plots
    from reachopt.cli.train import _plot

    def full(out):
        raise OSError(errno.ENOSPC, "No space left on device")
    monkeypatch.setattr(plots, "plot_run", full)
    with pytest.raises(RunWriteError, match=r"reach.png or loss.png in .*No space left"):
        _plot(str(tmp_path))


# ------------------------------------------------------------------ 5. an empty row of a PSD block
def _psd_problem():
    """``min x1`` s.t. ``[[1, x1], [x1, x2]] >= 0``, ``|x1| <= 3``, ``0 <= x2 <= 2``: optimum ``-sqrt(2)``; the
    constant corner is a PSD row without nonzeros (cvxpy's compiled data)."""
    import cvxpy as cp

    from reachopt.solvers.dual_solve import solve_with_duals

    x1, x2 = cp.Variable((1, 1)), cp.Variable((1, 1))
    problem = cp.Problem(cp.Minimize(x1[0, 0]), [cp.bmat([[np.ones((1, 1)), x1], [x1, x2]]) >> 0,
                                                 x1 >= -3, x1 <= 3, x2 >= 0, x2 <= 2])
    return solve_with_duals(problem, "clarabel", {}, "SDP")


def _at_most_minus_sqrt2(value: float) -> bool:
    v = Fraction(value)
    return v < 0 and v * v >= 2


def test_an_empty_psd_row_stays_in_the_safe_sdp_bound():
    sol = _psd_problem()
    cd, tri = sol.data, sol.psd_triangle
    corner = cd.n_linear  # the (0, 0) entry: constant 1
    assert cd.structure()["empty"][corner] and cd.b[corner] == 1.0
    assert dual_point(cd, sol.z)[corner] == sol.z[corner] != 0.0

    def bound(z):
        extra, _ = psd_term(cd, z, tri)
        return float(safe_bound(cd, z, extra=np.array([extra])).bound[0])

    assert _at_most_minus_sqrt2(bound(sol.z)) and bound(sol.z) >= -math.sqrt(2) - 1e-6  # valid and tight
    # Z = [[0, 1/2], [1/2, 0]] (the corner's dual dropped) cancels x1's cost: lambda_min = -1/2, and tr(S) is
    # 1 + x2 <= 3. Leaving the constant 1 out of the trace would give -1/2 * 2 = -1 > -sqrt(2).
    z = np.zeros_like(sol.z)
    z[corner + 1] = 1.0 / math.sqrt(2.0)
    assert _at_most_minus_sqrt2(bound(z)) and bound(z) <= -1.5 + 1e-9
    rng = np.random.default_rng(27)
    for scale in (1e-6, 1e-2, 1.0, 10.0):
        for _ in range(20):
            zr = sol.z + scale * rng.standard_normal(sol.z.shape)
            assert _at_most_minus_sqrt2(bound(zr)), scale


def test_psd_blocks_keep_their_empty_rows_in_one_group():
    a = sp.csc_array(np.array([[1.0, 0.0], [0.0, 0.0], [-1.0, 0.0], [0.0, -1.0]]))
    b = np.array([1.0, 1.0, 0.0, 0.0])
    cd = ConicData(np.array([1.0, 1.0]), a, b, 0.0, 0, 1, (2,), np.array([-1.0, -1.0]), np.array([1.0, 1.0]),
                   np.zeros(0, dtype=np.int64))
    z = np.array([0.0, 0.5, 0.0, 0.5])
    one = safe_bound(cd, z).bound
    split = safe_bound(cd, z, np.array([0, 0]), 2).bound
    assert dual_point(cd, z)[1] == 0.5  # the empty PSD row's dual is kept, and counted in the block's group
    assert split[0] == one[0] and -1e-300 < split[1] <= 0.0
    with pytest.raises(ValueError, match="PSD block couples two groups"):
        safe_bound(cd, z, np.array([0, 1]), 2)


# ------------------------------------------------------------------ 6. underflow scaled by the box
def _scaled_conic(rng, a_scale: float, b_scale: float, box: float, cols: int = 4, rows: int = 6) -> ConicData:
    dense = rng.standard_normal((rows, cols)) * a_scale * 10.0 ** rng.integers(-2, 3, (rows, cols))
    dense[rng.random((rows, cols)) < 0.3] = 0.0
    dense[:, 0] = np.where(dense[:, 0] == 0.0, a_scale, dense[:, 0])
    half = rng.uniform(0.5, 1.0, cols) * box
    a = sp.vstack([sp.csr_array(dense), sp.diags_array(np.ones(cols)), sp.diags_array(-np.ones(cols))]).tocsc()
    b = np.concatenate([rng.standard_normal(rows) * b_scale, half, half])
    lo, up = column_box(a, b, 1, rows - 1 + 2 * cols)
    c = rng.standard_normal(cols) * a_scale * rng.choice([0.0, 1.0], cols)
    return ConicData(c, a, b, 0.0, 1, rows - 1 + 2 * cols, (), lo, up, np.zeros(0, dtype=np.int64))


@pytest.mark.parametrize(("a_scale", "z_scale", "b_scale", "box"), [
    (1e-170, 1e-170, 1e-300, 1e300),  # every A z underflows to 0 (r_j is not 0: the box amplifies it)
    (1e-160, 1e-160, 1e-310, 1e280),  # subnormal products (relative error up to 1e-4)
    (3e-162, 1e-162, 0.0, 1.0),       # subnormal products, unit box
    (1e100, 1e100, 1e150, 1e100),     # huge magnitudes, still finite
    (1.0, 1.0, 1.0, 1e300),           # a huge box
])
def test_safe_bound_is_valid_at_subnormal_and_huge_scales(a_scale, z_scale, b_scale, box):
    rng = np.random.default_rng(int(-math.log10(a_scale) * 7) % 1000)
    for _ in range(15):
        cd = _scaled_conic(rng, a_scale, b_scale, box)
        z = rng.standard_normal(cd.a.shape[0]) * z_scale
        z[6:] = 0.0  # no dual on the box rows: the box enters through the residual only
        exact = _exact_weak_dual(cd, z)
        got = safe_bound(cd, z).bound[0]
        assert math.isfinite(got) and Fraction(float(got)) <= exact
        if a_scale * z_scale >= 1e-300:  # no underflow: the bound is also tight
            assert float(exact) - float(got) <= 1e-12 * abs(float(exact)) + 1e-300


def test_a_product_that_underflows_to_zero_does_not_make_its_column_vanish():
    a = sp.csc_array(np.array([[1e-170], [1.0], [-1.0]]))
    b = np.array([0.0, 1e300, 1e300])
    lo, up = column_box(a, b, 0, 3)
    cd = ConicData(np.array([0.0]), a, b, 0.0, 0, 3, (), lo, up, np.zeros(0, dtype=np.int64))
    z = np.array([1e-170, 0.0, 0.0])
    exact = _exact_weak_dual(cd, z)  # -(1e-170 * 1e-170) * 1e300, about -1e-40
    assert exact < 0 and Fraction(float(safe_bound(cd, z).bound[0])) <= exact
    z[0] = 0.0
    assert safe_bound(cd, z).bound[0] <= 0.0 and safe_bound(cd, z).bound[0] > -1e-300  # exactly zero: no pad


def _lambda_min_at_least(z: np.ndarray, low: float) -> bool:
    """Whether ``low <= lambda_min`` of the 2x2 symmetric ``z``, in exact arithmetic."""
    a, b, c = (Fraction(float(v)) for v in (z[0, 0], z[0, 1], z[1, 1]))
    h = (a + c) / 2 - Fraction(low)
    return h >= 0 and h * h >= ((a - c) / 2) ** 2 + b * b


@pytest.mark.parametrize("scale", [2.0 ** -1060, 1e-310, 1e-300, 1.0, 1e150, 1e300])
def test_lambda_min_lower_is_valid_at_subnormal_and_huge_scales(scale):
    rng = np.random.default_rng(11)
    for k in range(200):
        if k % 2:
            v = rng.standard_normal(2)
            z = np.outer(v, v) * scale  # PSD and singular: lambda_min = 0 up to the rounding of z
        else:
            x = rng.standard_normal((2, 2)) * scale
            z = (x + x.T) / 2
        low = lambda_min_lower(z)
        assert low == -math.inf or _lambda_min_at_least(z, low)
        zh, err = unpack_svec(np.array([z[0, 0], z[0, 1] * math.sqrt(2.0), z[1, 1]]), 2, "upper")
        assert err > 0.0 and err <= 1e-14 * float(np.abs(zh).max()) + 1e-320
