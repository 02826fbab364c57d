"""Argument types shared by the subcommands: each bad value is a one-line error naming the option's rule."""

from __future__ import annotations

import argparse

__all__ = ["add_executor_arguments", "cells", "executor", "nonnegative_float", "nonnegative_int", "positive_float",
           "positive_int"]


def _int(text: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None


def positive_int(text: str) -> int:
    """An integer ``>= 1``."""
    value = _int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"{value} is not a positive integer")
    return value


def nonnegative_int(text: str) -> int:
    """An integer ``>= 0``."""
    value = _int(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"{value} is negative")
    return value


def _float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if value != value or value in (float("inf"), float("-inf")):
        raise argparse.ArgumentTypeError(f"{text} is not a finite number")
    return value


def positive_float(text: str) -> float:
    """A finite number ``> 0``."""
    value = _float(text)
    if not value > 0:
        raise argparse.ArgumentTypeError(f"{text} is not a positive finite number")
    return value


def nonnegative_float(text: str) -> float:
    """A finite number ``>= 0``."""
    value = _float(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"{text} is not a finite number >= 0")
    return value


def cells(counts: list[int] | None) -> int | tuple[int, ...] | None:
    """Cells per dimension from ``nargs="+"`` counts: one number for every dimension, or one per dimension."""
    if counts is None:
        return None
    return counts[0] if len(counts) == 1 else tuple(counts)


def add_executor_arguments(p: argparse.ArgumentParser) -> None:
    """``--workers`` / ``--ray-address``: run independent units of work on Ray (without them, Ray is never used)."""
    p.add_argument("--workers", type=positive_int, default=None, metavar="N",
                   help="run the work on a local Ray instance with N workers (needs the ray extra)")
    p.add_argument("--ray-address", default=None, metavar="ADDRESS",
                   help="run the work on an existing Ray cluster ('auto', HOST:PORT or ray://HOST:PORT)")


def executor(args: argparse.Namespace):
    """The executor the options ask for: ``None`` (serial, no Ray) without ``--workers``/``--ray-address``."""
    if args.workers is None and args.ray_address is None:
        return None
    from ..parallel import make_executor

    return make_executor(args.workers, args.ray_address)
