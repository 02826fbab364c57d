"""``reachopt check`` trusts nothing in the file: every edit of every field of a real certificate is caught.

Small real certificates are written by ``certify_run`` into run directories made cheaply from the shipped
double-integrator checkpoint (its policy, with the spec edited where needed) and from a resting unicycle: reach-avoid,
a grid of ``X_0`` cells, a refinement (``refine="auto"``, with its first try), a falsified refinement (with a
counterexample), invariance (an invariant set proven by the rest rule, searched over cells), the LP, MILP and SDP
verifiers, and a continuous-time plant (enclosures between samples). Each checks out untouched; then every field
is deleted, perturbed at its first and last entry, and given an unknown entry, and a table of targeted edits is
applied: each edit must give a problem naming the field, except the documented unchecked metadata, which ``check``
lists instead. Recomputations with the same settings are shared between edits (the recomputation is a pure function
of the run and the settings), so the whole file runs in well under a minute.
"""

from __future__ import annotations

import copy
import dataclasses
import errno
import json
import re
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
import torch

import reachopt as ro
from reachopt.certify.loop import certify
from reachopt.certify.rules import DEFAULT_TOLERANCE, sound_verifiers
from reachopt.cli.main import main
from reachopt.errors import CertificateError, ConfigError, UnknownVerifierError
from reachopt.training.checkpoint import save_checkpoint
from reachopt.training.experiments import Experiment
from reachopt.training.runs import CERTIFICATE, load_run
from reachopt.workflows import certificate_check
from reachopt.workflows.certificate_fields import UNCHECKED_METADATA
from reachopt.workflows.certify_run import certify_run

ROOT = Path(__file__).resolve().parent.parent
DI = ROOT / "notebooks" / "checkpoints" / "double-integrator"
INV = ROOT / "notebooks" / "checkpoints" / "unicycle-invariance-rest"


# ----------------------------------------------------------------------------- cheap run directories
def _write_run(dst: Path, experiment: dict[str, Any], policy: dict[str, torch.Tensor], base: Path) -> Path:
    state = torch.load(base / "checkpoint.pt", weights_only=True)
    state.pop("format")
    state.update(experiment=experiment, policy=policy)
    save_checkpoint(dst / "checkpoint.pt", state)
    return dst


def _di(dst: Path, goal: float | None = None, obstacle: list[list[float]] | None = None) -> Path:
    """The shipped double-integrator policy, with a smaller goal or an extra obstacle."""
    state = torch.load(DI / "checkpoint.pt", weights_only=True)
    exp = copy.deepcopy(state["experiment"])
    if goal is not None:
        exp["spec"]["goal"].update(lower=[-goal, -goal], upper=[goal, goal])
    if obstacle is not None:
        exp["spec"]["obstacles"].append({"shape": "box", "lower": obstacle[0], "upper": obstacle[1], "dims": [0, 1]})
    return _write_run(dst, exp, state["policy"], DI)


def _resting_unicycle(dst: Path) -> Path:
    """A unicycle whose dead-zone policy provably outputs 0 around X_0: an invariant box by the rest rule."""
    state = torch.load(INV / "checkpoint.pt", weights_only=True)
    exp = copy.deepcopy(state["experiment"])
    exp.update(name="resting-unicycle", init_from=None, initial_set=[[11.5, -0.5, -0.78], [12.5, 0.5, -0.72]],
               policy={"kind": "mlp", "hidden": [8], "activation": "relu", "init": "glorot",
                       "output_deadzone": [0.5, 0.05]})
    exp["spec"].update(t_inv=2, horizon=6)
    exp["loss"].pop("cert_partition")
    policy = {k: v.clone() for k, v in Experiment.from_dict(exp).build_loop(seed=0).controller.state_dict().items()}
    policy["2.weight"] *= 1e-3
    policy["2.bias"].zero_()
    return _write_run(dst, exp, policy, INV)


def _continuous_time(dst: Path) -> Path:
    """The continuous-time unicycle experiment, untrained, over two periods."""
    exp = ro.get_experiment("unicycle-ct-reach-avoid").to_dict()
    exp["spec"]["horizon"] = 2
    return _write_run(dst, exp, Experiment.from_dict(exp).build_loop(seed=0).controller.state_dict(), DI)


KINDS: dict[str, tuple[Callable[[Path], Path], dict[str, Any]]] = {
    "reach-avoid": (_di, {}),
    "grid": (_di, {"partition": (2, 1)}),
    "refined": (lambda d: _di(d, goal=0.5), {"refine": "auto"}),
    "falsified": (lambda d: _di(d, obstacle=[[0.9, -1.0], [1.1, 0.0]]), {"refine": True, "time_limit": 30}),
    "invariance": (_resting_unicycle, {"invariant_partition": (2, 1, 1)}),
    "lp": (_di, {"verifier": "lp"}),
    "milp": (_di, {"verifier": "milp"}),
    "sdp": (_di, {"verifier": "sdp"}),
    "continuous-time": (_continuous_time, {}),
}
"""Certificate kind -> (run-directory builder, ``certify_run`` options)."""


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> dict[str, Path]:
    """Each kind's run directory, holding the certificate that ``certify_run`` wrote."""
    out = {}
    for kind, (build, options) in KINDS.items():
        run_dir = tmp_path_factory.mktemp(kind)
        build(run_dir)
        certify_run(run_dir, **options)
        out[kind] = run_dir
    return out


_RUNS: dict[str, Any] = {}
_FRESH: dict[tuple[str, str], dict[str, Any]] = {}


@pytest.fixture
def shared(monkeypatch):
    """Share loaded runs and recomputations between edits (both are pure functions of the run and the settings)."""
    real_load, real_recompute = certificate_check.load_run, certificate_check._recompute

    def load(path):
        key = str(Path(path).resolve())
        if key not in _RUNS:
            _RUNS[key] = real_load(path)
        return _RUNS[key]

    def recompute(run, settings):
        key = (str(run.path.resolve()), json.dumps(dataclasses.asdict(settings), sort_keys=True, default=repr))
        if key not in _FRESH:
            _FRESH[key] = real_recompute(run, settings)
        return copy.deepcopy(_FRESH[key])

    monkeypatch.setattr(certificate_check, "load_run", load)
    monkeypatch.setattr(certificate_check, "_recompute", recompute)


def _cert(run_dir: Path) -> dict[str, Any]:
    return json.loads((run_dir / CERTIFICATE).read_text())


def _check(run_dir: Path, cert: dict[str, Any], tmp_path: Path) -> certificate_check.CheckReport:
    bad = tmp_path / "tampered.json"
    bad.write_text(json.dumps(cert))
    return certificate_check.recheck(bad, run_dir)


def _names(problem: str, field: str) -> bool:
    """Whether a problem names ``field`` (as a whole word: ``verifier`` is not named by ``verifier_options``)."""
    return re.search(rf"(?<![\w.]){re.escape(field)}(?!\w)", problem) is not None


# ----------------------------------------------------------------------------- untouched
@pytest.mark.parametrize("kind", list(KINDS))
def test_untouched_certificates_check_out(runs, shared, kind, capsys):
    cert = _cert(runs[kind])
    assert cert["tolerance"] == DEFAULT_TOLERANCE
    assert main(["check", str(runs[kind] / CERTIFICATE)]) == 0
    out = capsys.readouterr().out
    assert "checks out" in out and "unchecked metadata: seconds, settings, versions" in out
    expected = {"refined": ("refine", "cells"), "falsified": ("counterexample", "refine"), "grid": ("cells",),
                "invariance": ("invariant_set",), "continuous-time": ("enclosures",), "lp": ("bound_provenance",)}
    for field in expected.get(kind, ()):
        assert cert.get(field) is not None, f"the {kind} certificate exercises {field}"
    if kind == "invariance":
        assert cert["verified"] and cert["invariant_set"]["rest_cells"] > 0
    if kind == "falsified":
        assert cert["refine"]["status"] == "falsified" and not cert["verified"]


# ----------------------------------------------------------------------------- every field, mechanically
def _leaves(value: Any, path: tuple = ()) -> list[tuple]:
    """Paths of the scalar entries of a JSON value (empty objects and lists count as one entry)."""
    if isinstance(value, dict) and value:
        return [p for k, v in value.items() for p in _leaves(v, (*path, k))]
    if isinstance(value, list) and value:
        return [p for i, v in enumerate(value) for p in _leaves(v, (*path, i))]
    return [path]


def _dotted(path: tuple) -> str:
    return ".".join(str(k) for k in path if isinstance(k, str))


def _perturb(value: Any) -> Any:
    """A slightly different value of the same kind (a float moves by 5e-10 relative)."""
    if isinstance(value, bool):
        return not value
    if isinstance(value, int):
        return value + 1
    if isinstance(value, float):
        return value + 5e-10 * max(1.0, abs(value))
    if isinstance(value, str):
        return value + "x"
    if value is None:
        return 0
    return {**value, "x": 0} if isinstance(value, dict) else [0]


def _set(cert: dict[str, Any], path: tuple, fn: Callable[[Any], Any]) -> None:
    node = cert
    for k in path[:-1]:
        node = node[k]
    node[path[-1]] = fn(node[path[-1]])


def _sweep(cert: dict[str, Any]) -> list[tuple[str, str, dict[str, Any]]]:
    """``(description, field, tampered certificate)``: each checked field deleted, perturbed at its first and last
    checked entry, and given an unknown entry when it is an object; plus an unknown top-level field."""
    edits = []
    for field in cert:
        if field in UNCHECKED_METADATA:
            continue
        gone = copy.deepcopy(cert)
        del gone[field]
        edits.append((f"delete {field}", field, gone))
        leaves = [p for p in _leaves(cert[field], (field,)) if not any(
            _dotted(p) == u or _dotted(p).startswith(u + ".") for u in UNCHECKED_METADATA)]
        for leaf in dict.fromkeys([leaves[0], leaves[-1]]):
            edited = copy.deepcopy(cert)
            if len(leaf) == 1:
                edited[field] = _perturb(edited[field])
            else:
                _set(edited, leaf, _perturb)
            edits.append((f"perturb {leaf}", field, edited))
        if isinstance(cert[field], dict):
            extra = copy.deepcopy(cert)
            extra[field]["surplus"] = 1
            edits.append((f"unknown entry of {field}", field, extra))
    edits.append(("unknown field", "surplus", {**copy.deepcopy(cert), "surplus": 1}))
    return edits


@pytest.mark.parametrize("kind", list(KINDS))
def test_every_field_is_checked(runs, shared, kind, tmp_path):
    cert = _cert(runs[kind])
    misses = []
    for what, field, tampered in _sweep(cert):
        problems = _check(runs[kind], tampered, tmp_path).problems
        if not any(_names(p, field) for p in problems):
            misses.append(f"{what}: no problem names {field!r}: {problems}")
    assert not misses, "\n".join(misses)


def test_unchecked_metadata_is_listed_not_checked(runs, shared, tmp_path, capsys):
    """Only the documented metadata may change freely; check lists the fields it did not recompute."""
    for kind, run_dir in runs.items():
        cert = _cert(run_dir)
        cert["seconds"] *= 7.0
        cert["settings"] = {"executor": "elsewhere", "task_seconds": [1e9]}
        cert["versions"]["torch"] = "0.0.1"
        if "refine" in cert:
            cert["refine"].update(rounds=99, seconds=1e6, history=[], time_limit=1.0, heuristic="widest")
        report = _check(run_dir, cert, tmp_path)
        assert report.problems == [], (kind, report.problems)
        assert {"seconds", "settings", "versions"} <= set(report.unchecked)
        if "refine" in cert:
            assert {"refine.rounds", "refine.seconds", "refine.history"} <= set(report.unchecked)
        if kind == "refined":
            assert "refine.first.seconds" in report.unchecked
    assert set(UNCHECKED_METADATA) >= {"seconds", "settings", "versions"}
    assert all(text for text in UNCHECKED_METADATA.values()), "each unchecked field says why"
    cert = _cert(runs["refined"])
    cert["refine"]["history"] = []
    (tmp_path / "edited.json").write_text(json.dumps(cert))
    assert main(["check", str(tmp_path / "edited.json"), "--run", str(runs["refined"])]) == 0
    out = capsys.readouterr().out
    assert "unchecked metadata: seconds, settings, versions, refine.rounds, refine.seconds" in out


# ----------------------------------------------------------------------------- targeted edits
def _box_side(cert, step: int, side: int, dim: int, delta: float) -> bool:
    cert["boxes"][step][side][dim] += delta
    return True


def _when(field: str, fn: Callable[[dict[str, Any]], Any]) -> Callable[[dict[str, Any]], bool]:
    """An edit applied only to certificates that have ``field`` (not null)."""
    def edit(cert: dict[str, Any]) -> bool:
        if cert.get(field) is None:
            return False
        fn(cert)
        return True
    return edit


def _cheap(cert) -> bool:
    """Whether recomputing this certificate with other settings is quick: CROWN, discrete time. (A solver or
    continuous-time certificate's settings are still each deleted and perturbed by the sweep above.)"""
    return cert["verifier"] == "crown" and "enclosures" not in cert


def _other_sound(cert) -> bool:
    if "enclosures" in cert:
        return False
    cert["verifier"] = "ibp" if cert["verifier"] == "crown" else "crown"
    return True


def _other_partition(cert) -> bool:
    n = len(cert["initial_set"][0])
    cert["partition"] = [1] * n if cert["partition"] else [2] + [1] * (n - 1)
    return _cheap(cert)


def _both_kinds(cert) -> bool:
    other = "invariance" if cert["spec_kind"] == "reach-avoid" else "reach-avoid"
    cert["spec_kind"] = cert["spec"]["kind"] = other
    return _cheap(cert) and "goal_step" in cert


def _unroll(cert) -> bool:
    cert["verifier_options"] = {"unroll": 2}
    return _cheap(cert) and "goal_step" in cert


def _move_start(cert):
    cert["counterexample"]["initial_states"][0][1] += 1e-3


EDITS: list[tuple[str, str, Callable[[dict[str, Any]], bool]]] = [
    ("delete the provenance", "bound_provenance", _when("bound_provenance", lambda c: c.pop("bound_provenance"))),
    ("flip a bound's source", "bound_provenance", _when("bound_provenance", lambda c: c["bound_provenance"][-1].update(
        lower=["safe-dual" if s == "crown" else "crown" for s in c["bound_provenance"][-1]["lower"]]))),
    ("raise the tolerance", "tolerance", _when("tolerance", lambda c: c.update(tolerance=1e-6))),
    ("lower the tolerance", "tolerance", _when("tolerance", lambda c: c.update(tolerance=1e-12))),
    ("edit system_kwargs", "system_kwargs", _when("system", lambda c: c.update(system_kwargs={"dt": 0.2}))),
    ("edit a goal margin", "goal_margin_per_step",
     _when("goal_margin_per_step", lambda c: c["goal_margin_per_step"].__setitem__(-1, c["goal_margin_per_step"][-1]
                                                                                 + 5e-10))),
    ("edit an obstacle margin", "obstacle_margin_per_step",
     _when("obstacle_margin_per_step", lambda c: c["obstacle_margin_per_step"].__setitem__(
         0, c["obstacle_margin_per_step"][0] - 5e-10))),
    ("edit the sampled count", "sampled", _when("sampled", lambda c: c["sampled"].update(n=c["sampled"]["n"] + 1))),
    ("edit the sampled escapes", "sampled", _when("sampled", lambda c: c["sampled"].update(outside_boxes=3))),
    ("flip the sampled verdict", "sampled",
     _when("sampled", lambda c: c["sampled"].update(satisfied=not c["sampled"]["satisfied"]))),
    ("edit the epoch", "epoch", _when("epoch", lambda c: c.update(epoch=c["epoch"] + 1))),
    ("edit the dtype", "dtype", _when("dtype", lambda c: c.update(dtype="float32"))),
    ("shrink the final box by 5e-10", "boxes", lambda c: _box_side(c, -1, 0, 0, 5e-10)),
    ("grow the final box by 5e-10", "boxes", lambda c: _box_side(c, -1, 1, 1, 5e-10)),
    ("move a middle box", "boxes", lambda c: _box_side(c, 1, 1, 0, -0.01)),
    ("flip the verdict", "verified", lambda c: c.update(verified=not c["verified"]) or True),
    ("drop the obstacles", "spec", lambda c: c["spec"].update(obstacles=[]) or True),
    ("enlarge the goal", "spec", _when("goal_step", lambda c: c["spec"]["goal"]["upper"].__setitem__(0, 9.0))),
    ("change the spec kind", "spec_kind", lambda c: c.update(spec_kind="invariance" if c["spec_kind"] ==
                                                          "reach-avoid" else "reach-avoid") or True),
    ("change spec and spec kind together", "spec_kind", _both_kinds),
    ("replace the policy hash", "policy_sha256", lambda c: c.update(policy_sha256="0" * 64) or True),
    ("another sound verifier", "verifier", _other_sound),
    ("an inner verifier: sampling", "verifier", lambda c: c.update(verifier="sampling") or True),
    ("an inner verifier: nlp", "verifier", lambda c: c.update(verifier="nlp") or True),
    ("an unknown verifier", "verifier", lambda c: c.update(verifier="oracle") or True),
    ("unroll the verifier", "verifier_options", _unroll),
    ("another partition", "partition", _other_partition),
    ("shrink a cell by 5e-10", "cells", _when("cells", lambda c: c["cells"][0][1].__setitem__(0, c["cells"][0][1][0]
                                                                                            - 5e-10))),
    ("drop a cell", "cells", _when("cells", lambda c: c.update(cells=c["cells"][1:]))),
    ("shift X_0 by 5e-10", "initial_set", lambda c: c["initial_set"][0].__setitem__(0, c["initial_set"][0][0]
                                                                                    + 5e-10) or True),
    ("edit a status", "statuses", lambda c: c["statuses"].__setitem__(0, "infeasible") or True),
    ("edit the goal step", "goal_step", _when("goal_step", lambda c: c.update(goal_step=c["goal_step"] + 1))),
    ("edit the horizon", "horizon", lambda c: c.update(horizon=c["horizon"] + 1) or True),
    ("another experiment", "experiment", lambda c: c.update(experiment="unicycle-reach-avoid") or True),
    ("another system", "system", lambda c: c.update(system="pendulum" if c["system"] == "unicycle" else "unicycle")
     or True),
    ("shrink the invariant set by 5e-10", "invariant_set",
     _when("invariant_set", lambda c: c["invariant_set"]["upper"].__setitem__(0, c["invariant_set"]["upper"][0]
                                                                              - 5e-10))),
    ("a later entry step", "invariant_set", _when("invariant_set", lambda c: c["invariant_set"].update(
        t=c["invariant_set"]["t"] + 1))),
    ("another invariance rule", "invariant_set", _when("invariant_set", lambda c: c["invariant_set"].update(
        rule="bound(S) ⊆ S"))),
    ("deeper invariant search", "invariant_search",
     _when("invariant_search", lambda c: c["invariant_search"].update(depth=1))),
    ("claim a counterexample's start moved", "counterexample", _when("counterexample", _move_start)),
    ("another counterexample reason", "counterexample",
     _when("counterexample", lambda c: c["counterexample"].update(reason="trajectory never enters the goal"))),
    ("a refinement status", "refine", _when("refine", lambda c: c["refine"].update(
        status="unknown" if c["refine"]["status"] == "verified" else "verified"))),
    ("a refinement's proven count", "refine",
     _when("refine", lambda c: c["refine"].update(proven=c["refine"]["proven"] - 1))),
    ("a refinement's first margin", "refine", _when("refine", lambda c: c["refine"].get("first", {}).update(
        goal_margin=0.5) if "first" in c["refine"] else c["refine"].update(goal_step=0))),
    ("a between-sample enclosure", "enclosures",
     _when("enclosures", lambda c: c["enclosures"][0][1].__setitem__(0, c["enclosures"][0][1][0] - 5e-10))),
    ("a between-sample margin", "obstacle_margin_between_samples", _when(
        "obstacle_margin_between_samples", lambda c: c["obstacle_margin_between_samples"].__setitem__(0, 1.0))),
    ("another period", "period", _when("period", lambda c: c.update(period=c["period"] * 2))),
    ("an unknown field", "surplus", lambda c: c.update(surplus=True) or True),
]
"""``(description, field it must name, edit)``; an edit returns ``False`` where it does not apply."""


@pytest.mark.parametrize("edit", EDITS, ids=[e[0] for e in EDITS])
def test_targeted_edits_are_caught(runs, shared, tmp_path, edit):
    what, field, fn = edit
    applied = 0
    for kind, run_dir in runs.items():
        cert = _cert(run_dir)
        if not fn(cert):
            continue
        applied += 1
        problems = _check(run_dir, cert, tmp_path).problems
        assert any(_names(p, field) for p in problems), f"{kind}: {what}: no problem names {field!r}: {problems}"
    assert applied, f"{what} applies to none of the certificates"


def test_an_inner_verifier_is_named_as_such(runs, shared, tmp_path):
    cert = _cert(runs["reach-avoid"])
    cert["verifier"] = "sampling"
    problems = _check(runs["reach-avoid"], cert, tmp_path).problems
    said = [p for p in problems if p.startswith("verifier:")]
    assert said and "inner bounds" in said[0] and all(v in said[0] for v in sound_verifiers())
    cert["verifier"] = "nope"
    assert any(p.startswith("verifier: unknown") for p in _check(runs["reach-avoid"], cert, tmp_path).problems)


def test_messages_say_what_the_certificate_says_and_what_was_recomputed(runs, shared, tmp_path):
    cert = _cert(runs["reach-avoid"])
    cert["obstacle_margin_per_step"][2] += 1e-6
    problems = _check(runs["reach-avoid"], cert, tmp_path).problems
    assert any(p.startswith("obstacle_margin_per_step[2]: certificate says ") and ", recomputed " in p
               for p in problems), problems


# ----------------------------------------------------------------------------- inner verifiers never certify
@pytest.mark.parametrize("method", ["sampling", "nlp"])
def test_certify_refuses_inner_verifiers(runs, method):
    run = load_run(runs["reach-avoid"])
    with pytest.raises(ConfigError, match="inner bounds") as exc:
        certify(run.loop, run.initial_set, run.spec, method, samples=10)
    assert all(v in str(exc.value) for v in sound_verifiers()) and method not in sound_verifiers()
    with pytest.raises(ConfigError, match="never prove"):
        certify_run(run, verifier=method, write=False)
    with pytest.raises(ConfigError, match="never prove"):
        certify_run(run, verifier=method, refine=True, write=False)
    with pytest.raises(UnknownVerifierError, match="unknown"):
        certify_run(run, verifier="oracle", write=False)


@pytest.mark.parametrize("method", ["sampling", "nlp"])
def test_cli_certify_with_an_inner_verifier_is_one_line(runs, method, capsys):
    before = (runs["reach-avoid"] / CERTIFICATE).read_text()
    assert main(["certify", str(runs["reach-avoid"]), "--verifier", method]) == 2
    out, err = capsys.readouterr()
    lines = err.strip().splitlines()
    assert out == "" and len(lines) == 1 and lines[0].startswith("reachopt: error: ")
    assert "inner bounds" in lines[0] and "crown" in lines[0] and "Traceback" not in err
    assert (runs["reach-avoid"] / CERTIFICATE).read_text() == before


# ----------------------------------------------------------------------------- writing the file
def test_a_failed_write_leaves_no_temporary_file(runs, tmp_path, monkeypatch):
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    _di(run_dir)
    original = Path.write_text

    def full(self, *args, **kwargs):
        if self.name.endswith(".tmp"):
            original(self, "{partial")  # some bytes reached the disk before it filled
            raise OSError(errno.ENOSPC, "No space left on device", str(self))
        return original(self, *args, **kwargs)

    monkeypatch.setattr(Path, "write_text", full)
    with pytest.raises(CertificateError, match="No space left on device") as exc:
        certify_run(run_dir)
    assert str(run_dir / CERTIFICATE) in str(exc.value)
    assert not (run_dir / "certificate.json.tmp").exists() and not (run_dir / CERTIFICATE).exists()
    monkeypatch.setattr(Path, "write_text", original)
    monkeypatch.setattr(Path, "replace", lambda self, target: (_ for _ in ()).throw(PermissionError(
        errno.EACCES, "Permission denied", str(target))))
    with pytest.raises(CertificateError, match="Permission denied"):
        certify_run(run_dir)
    assert list(run_dir.glob("*.tmp")) == []
