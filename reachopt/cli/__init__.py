"""The ``reachopt`` command line: [main][reachopt.cli.main.main] and one module per subcommand."""

from .main import main as main

__all__ = ["main"]
