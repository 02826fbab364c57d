"""``reachopt check CERT``: recompute a certificate from its run directory and report any mismatch."""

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
    from ..workflows.certify_run import check_certificate

    problems = check_certificate(args.cert, args.run)
    if problems:
        print(f"certificate {args.cert} does NOT check out:", file=sys.stderr)
        for p in problems:
            print(f"  - {p}", file=sys.stderr)
        return 1
    print(f"certificate {args.cert} checks out")
    return 0
