"""Subcommands of the ``reachopt`` command line (one module each)."""
