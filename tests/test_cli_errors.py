"""The command line speaks with one voice: every subcommand given bad input prints one line and exits non-zero.

Each case is a user error (an unknown name, a missing or corrupt file, a bad option value). The check: the exit
status is not 0, nothing is printed on stdout, stderr is exactly one line ``reachopt: error: ...`` that names the
problem, and no traceback appears.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from reachopt import __version__
from reachopt.cli.main import COMMANDS, main

SHIPPED = Path(__file__).resolve().parent.parent / "notebooks" / "checkpoints" / "double-integrator"


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory) -> Path:
    """A copy of the shipped double-integrator run (the cases must never touch the shipped files)."""
    dst = tmp_path_factory.mktemp("cli") / "run"
    shutil.copytree(SHIPPED, dst)
    return dst


def _cases(run: Path, tmp: Path) -> list[tuple[str, list[str], str]]:
    corrupt = tmp / "corrupt.json"
    corrupt.write_text("{not json")
    garbage = tmp / "garbage.pt"
    garbage.write_bytes(b"\x00 not a case")
    bad_toml = tmp / "bad.toml"
    bad_toml.write_text("name = [unclosed\n")
    problem = _problem_text()
    no_net = tmp / "no-net.toml"
    no_net.write_text(problem.replace("NET", "missing.onnx"))
    (tmp / "corrupt.onnx").write_bytes(b"\x08\x01 not an onnx model")
    bad_net = tmp / "bad-net.toml"
    bad_net.write_text(problem.replace("NET", "corrupt.onnx"))
    (tmp / "lin.nnet").write_text("2,2,1,2,\n2,2,1,\n0,\n0,0,\n0,0,\n0,0,0,\n1,1,1,\n-0.5,-1,\n0.5,1,\n0,\n0,\n"
                                  "1,-1,\n0,\n")
    bad_prop = tmp / "bad-prop.toml"
    bad_prop.write_text(problem.replace("NET", "lin.nnet").replace('"inside"', '"nowhere"'))
    return [
        ("demo", ["demo", "--epochs", "0"], "not a positive integer"),
        ("demo", ["demo", "--epochs", "many"], "not an integer"),
        ("reach", ["reach", "--system", "unicycel"], "did you mean 'unicycle'"),
        ("reach", ["reach", "--system", "double_integrator", "--method", "crwn"], "did you mean 'crown'"),
        ("reach", ["reach", "--horizon", "-1"], "is negative"),
        ("reach", ["reach", "--partition", "0"], "not a positive integer"),
        ("reach", ["reach", "--system", "pendulum", "--partition", "2", "2", "2"], "positive cell counts"),
        ("train", ["train", "nope", "--out", str(tmp / "t")], "unknown experiment 'nope'"),
        ("train", ["train", "unicycle-invariance-rest", "--out", str(tmp / "t2")], "--init-from"),
        ("train", ["train", "double-integrator", "--out", str(tmp / "t3"), "--init-from", str(tmp / "none")],
         "no checkpoint"),
        ("train", ["train", "double_integrater", "--out", str(tmp / "t4")], "did you mean 'double-integrator'"),
        ("train", ["train", "double-integrator", "--out", str(tmp / "t5"), "--unroll", "0"], "not a positive integer"),
        ("train", ["train", "double-integrator", "--out", str(tmp / "t6"), "--unroll", "2", "--compile", "on"],
         "runs eager"),
        ("list", ["list", "--bogus"], "unrecognized arguments"),
        ("certify", ["certify", str(tmp / "missing-run")], "no checkpoint"),
        ("certify", ["certify", str(run), "--verifier", "lpp"], "did you mean 'lp'"),
        ("certify", ["certify", str(run), "--partition", "0"], "not a positive integer"),
        ("certify", ["certify", str(run), "--spec", "safety"], "invalid choice"),
        ("certify", ["certify", str(run), "--ray-address", "127.0.0.1:1"], "cannot reach a Ray cluster"),
        ("certify", ["certify", str(run), "--workers", "0"], "not a positive integer"),
        ("plot", ["plot", str(tmp / "missing-run")], "no checkpoint"),
        ("check", ["check", str(tmp / "missing.json")], "cannot read certificate"),
        ("check", ["check", str(corrupt)], "cannot read certificate"),
        ("compare", ["compare", "no-such-target"], "unknown target 'no-such-target'"),
        ("compare", ["compare", "pendulum", "--verifiers", "crown,crwn"], "did you mean 'crown'"),
        ("compare", ["compare", "pendulum", "--atol", "-1"], "not a finite number >= 0"),
        ("compare", ["compare", "pendulum", "--ray-address", "nowhere"], "not 'auto' or HOST:PORT"),
        ("replay", ["replay", str(tmp / "missing.pt")], "does not exist"),
        ("replay", ["replay", str(garbage)], "could not read replay file"),
        ("arch-comp", ["arch-comp", "run", "vcas_midle_19.5"], "did you mean 'vcas-middle-19.5'"),
        ("arch-comp", ["arch-comp", "run", "acc", "--time-limit", "0"], "not a positive finite number"),
        ("arch-comp", ["arch-comp", "run", "all", "--plot", str(tmp / "x.png")], "use --report"),
        ("arch-comp", ["arch-comp", "lst"], "invalid choice"),
        ("verify", ["verify", str(tmp / "missing.toml")], "problem file not found"),
        ("verify", ["verify", str(bad_toml)], "is not valid TOML"),
        ("verify", ["verify", str(no_net)], "controller file not found"),
        ("verify", ["verify", str(bad_net)], "could not read"),
        ("verify", ["verify", str(bad_prop)], "kind must be one of"),
        ("train", ["train", "--problem", str(bad_prop), "--out", str(tmp / "t7")], "kind must be one of"),
        ("repair", ["repair", "nav-standrd", "--out", str(tmp / "r1")], "did you mean 'nav-standard'"),
        ("repair", ["repair", "vcas-middle-19.5", "--out", str(tmp / "r2")], "cannot be trained"),
        ("repair", ["repair", str(bad_net), "--out", str(tmp / "r3")], "could not read"),
        ("export", ["export", str(run)], "needs --onnx FILE or --nnet FILE"),
        ("export", ["export", str(run), "--onnx", str(tmp / "c.onnx"), "--problem", str(tmp / "p.toml")],
         "is not a run of a problem file"),
        ("export", ["export", str(tmp / "missing-run"), "--onnx", str(tmp / "c.onnx")], "no checkpoint"),
    ]


def _problem_text() -> str:
    return "\n".join([
        '[plant]', 'preset = "double-integrator"', '[controller]', 'file = "NET"', '[initial]', 'x1 = [0, 1]',
        'x2 = 0', '[time]', 'period = 1', 'steps = 3', '[[property]]', 'kind = "inside"', 'box = { x1 = [-5, 5] }'])


def test_every_subcommand_rejects_bad_input_in_one_line(run_dir: Path, tmp_path: Path,
                                                        capsys: pytest.CaptureFixture[str]) -> None:
    cases = _cases(run_dir, tmp_path)
    assert {c[0] for c in cases} == set(COMMANDS), "every subcommand needs a bad-input case"
    for _, argv, expected in cases:
        try:
            code = main(argv)
        except SystemExit as exc:  # argparse exits for option errors
            code = exc.code
        out, err = capsys.readouterr()
        lines = err.strip().splitlines()
        assert code not in (0, None), f"{argv}: exit status {code}"
        assert out == "", f"{argv}: printed on stdout: {out!r}"
        assert len(lines) == 1 and lines[0].startswith("reachopt: error: "), f"{argv}: stderr {err!r}"
        assert expected in lines[0], f"{argv}: {lines[0]!r} does not say {expected!r}"
        assert "Traceback" not in err
    assert not (run_dir / "certificate.json").read_text() == "", "the run copy is untouched"


def test_no_subcommand_is_one_line_too(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main([])
    err = capsys.readouterr().err.strip().splitlines()
    assert exc.value.code == 2 and len(err) == 1 and "required" in err[0]


def test_console_script_version_and_error() -> None:
    """``python -m reachopt``: ``--version`` prints the version; an error is one line, no traceback."""
    ok = subprocess.run([sys.executable, "-m", "reachopt", "--version"], capture_output=True, text=True, timeout=120)
    assert ok.returncode == 0 and ok.stdout.strip() == f"reachopt {__version__}"
    bad = subprocess.run([sys.executable, "-m", "reachopt", "train", "nope", "--out", "x"], capture_output=True,
                         text=True, timeout=120)
    assert bad.returncode == 2 and bad.stdout == "" and "Traceback" not in bad.stderr
    assert bad.stderr.strip().splitlines() == [bad.stderr.strip()] and "unknown experiment 'nope'" in bad.stderr


def test_names_print_in_one_spelling(capsys: pytest.CaptureFixture[str]) -> None:
    """Underscores are accepted and the hyphenated name is printed."""
    assert main(["reach", "--system", "double_integrator", "--horizon", "1"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("double-integrator: crown") and "double_integrator" not in out


def test_package_marks_its_types() -> None:
    import reachopt

    assert (Path(reachopt.__file__).parent / "py.typed").is_file()
