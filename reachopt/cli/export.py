"""``reachopt export RUN --onnx F [--problem P.toml]``: a trained controller for other tools, and a problem file
that uses it.

```bash
reachopt export runs/nav --onnx nav.onnx --problem nav.toml     # then: reachopt verify nav.toml
reachopt export runs/nav --nnet nav.nnet                        # .nnet too, for ReLU networks
```

The exported network alone maps the plant's state to the plant's control: the input and output maps of the run's
controller (scalings, offsets) and its clipping are folded into its layers ([reachopt.io.onnx_export][]), so other
tools read it without reachopt's problem-file conventions. ``--problem`` writes the run's problem file with its
``[controller]`` replaced by the exported file (a problem-file run only: ``reachopt train --problem`` or
``reachopt repair``). Every output is checked before the command returns: the exported network against the run's
controller on states of ``X_0``, and the problem file by loading it.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from ..errors import ConfigError

HELP = "export a trained controller as ONNX (or .nnet), with the maps folded in, and a problem file that uses it"


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Options of ``reachopt export``."""
    p.add_argument("run", metavar="RUN", help="run directory (of reachopt train or repair)")
    p.add_argument("--onnx", default=None, metavar="FILE", help="write the controller as ONNX")
    p.add_argument("--nnet", default=None, metavar="FILE", help="write the controller as .nnet (ReLU networks)")
    p.add_argument("--problem", default=None, metavar="FILE.toml",
                   help="write the run's problem file using the exported controller (needs --onnx or --nnet)")
    p.add_argument("--float64", action="store_true", help="ONNX weights in float64 (default float32)")


def _source_problem(run: Path) -> Path | None:
    config = run / "config.json"
    if not config.is_file():
        return None
    described = json.loads(config.read_text()).get("experiment", {})
    return Path(described["problem"]) if isinstance(described, dict) and "problem" in described else None


def run(args: argparse.Namespace) -> int:
    """Run ``reachopt export``."""
    import torch

    from ..io.controller import load_controller
    from ..io.onnx_export import export_nnet, export_onnx

    if args.onnx is None and args.nnet is None:
        raise ConfigError("reachopt export needs --onnx FILE or --nnet FILE")
    run_dir = Path(args.run)
    if not (run_dir / "checkpoint.pt").is_file():
        raise ConfigError(f"{run_dir} is not a run directory: no checkpoint at {run_dir / 'checkpoint.pt'}")
    source = _source_problem(run_dir)
    if args.problem is not None and source is None:
        raise ConfigError(f"{run_dir} is not a run of a problem file (reachopt train --problem, reachopt repair), so "
                          "there is no problem file to write; export the network alone (drop --problem)")
    controller = load_controller(run_dir, dtype=torch.float64)
    dim = _input_dim(controller)
    written: list[Path] = []
    try:
        if args.onnx is not None:
            dtype = torch.float64 if args.float64 else torch.float32
            written.append(export_onnx(controller, args.onnx, dim, dtype=dtype))
        if args.nnet is not None:
            written.append(export_nnet(controller, args.nnet, dim))
        if args.problem is not None:
            written.append(_write_problem(source, Path(args.problem), written[0], run_dir))
    except Exception:
        for path in written:
            Path(path).unlink(missing_ok=True)
        raise
    for path in written:
        print(f"wrote {path}")
    if args.problem is not None:
        print(f"verify it with: reachopt verify {args.problem}")
    return 0


def _input_dim(controller) -> int:
    from torch import nn

    first = next((m for m in controller.modules() if isinstance(m, nn.Linear)), None)
    if first is None:
        raise ConfigError("the run's controller has no dense layer to export")
    return int(first.in_features)


def _write_problem(source: Path, out: Path, network: Path, run_dir: Path) -> Path:
    """The problem file, loaded back; its controller checked against the run's on states of ``X_0``."""
    import torch

    from ..io.controller import load_controller
    from ..workflows.arch_comp.problem import load_problem
    from ..workflows.arch_comp.problem_export import write_problem

    record = run_dir / "verification.json"  # the run's proof: the [verify] split it was verified from, if any
    settings = json.loads(record.read_text()).get("settings", {}) if record.is_file() else {}
    split = (settings.get("verify") or {}).get("split")
    path = write_problem(source, out, network, verify={"split": split} if split is not None else None)
    inst = load_problem(path)
    x = inst.initial.sample(256).to(torch.float64)
    with torch.no_grad():
        diff = float((inst.controller(x) - load_controller(run_dir, dtype=torch.float64)(x)).abs().max())
    print(f"the exported controller differs from the run's by at most {diff:.3g} on 256 states of X_0")
    return path
