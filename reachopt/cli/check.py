"""``reachopt check CERT``: recompute a certificate from its run directory, trusting nothing in the file.

Prints ``checks out`` and the unchecked metadata fields (wall times, executor, versions: see
``reachopt.workflows.certificate_fields.UNCHECKED_METADATA``), or every problem, each naming its field, and exits 1.
"""

from __future__ import annotations

import argparse
import sys

HELP = "independently recompute certificate.json from its run directory; non-zero exit on any mismatch"


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Options of ``reachopt check``."""
    p.add_argument("cert", help="path of certificate.json")
    p.add_argument("--run", default=None, help="run directory (default: the certificate's folder)")


def run(args: argparse.Namespace) -> int:
    """Run ``reachopt check``."""
    from ..workflows.certificate_check import recheck

    report = recheck(args.cert, args.run)
    unchecked = ", ".join(report.unchecked) or "none"
    if report.problems:
        print(f"certificate {args.cert} does NOT check out:", file=sys.stderr)
        for p in report.problems:
            print(f"  - {p}", file=sys.stderr)
        print(f"unchecked metadata: {unchecked}", file=sys.stderr)
        return 1
    print(f"certificate {args.cert} checks out")
    print(f"unchecked metadata: {unchecked}")
    return 0
