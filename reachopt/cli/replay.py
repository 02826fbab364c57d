"""``reachopt replay``: rerun a comparison case saved after a soundness failure."""

from __future__ import annotations

import argparse
import warnings

HELP = "rerun a compare case saved on a soundness failure (the file `reachopt compare` wrote)"


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Options of ``reachopt replay``."""
    p.add_argument("file", help="case file (soundness-failure-*.pt); a pickle: replay only files you trust")


def run(args: argparse.Namespace) -> int:
    """Run ``reachopt replay``; exit status 1 while the failure persists."""
    from ..workflows.compare import SoundnessWarning, replay

    with warnings.catch_warnings():  # the report below says it all
        warnings.simplefilter("ignore", SoundnessWarning)
        result = replay(args.file, case_dir=None, verbose=False)
    print(result.report())
    return 0 if result.ok else 1
