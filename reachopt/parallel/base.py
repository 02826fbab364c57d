"""The executor interface, per-unit results, progress, and the in-process serial executor."""

from __future__ import annotations

import time
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, ClassVar, Generic, TypeVar

import torch

__all__ = ["AbstractExecutor", "SerialExecutor", "UnitResult", "run_unit"]

R = TypeVar("R")


@dataclass
class UnitResult(Generic[R]):
    """The value one unit returned and the seconds it took on its worker."""

    value: R
    seconds: float


def run_unit(fn: Callable[[Any, Any], R], shared: Any, unit: Any) -> UnitResult[R]:
    """Run ``fn(shared, unit)`` with one torch thread (so results do not depend on where it runs) and time it."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    start = time.perf_counter()
    try:
        value = fn(shared, unit)
    finally:
        torch.set_num_threads(threads)
    return UnitResult(value, time.perf_counter() - start)


class AbstractExecutor:
    """Maps a function over units of work and gathers the results in unit order.

    Subclasses implement ``_submit_all(fn, shared, units, on_done)``: run ``run_unit(fn, shared, unit)`` for
    every unit (anywhere, in any order), call ``on_done(index, result)`` as each finishes, and return the results
    in unit order. ``fn`` must be a module-level function (it is pickled by reference for remote workers) and
    ``shared`` is sent once.
    """

    name: ClassVar[str] = "abstract"

    def map(self, fn: Callable[[Any, Any], R], units: Sequence[Any], shared: Any = None, *, progress: bool = False,
            label: str = "units", tally: Callable[[R], str] | None = None) -> list[UnitResult[R]]:
        """``[run_unit(fn, shared, u) for u in units]``, in that order.

        ``progress`` shows a bar over units done; ``tally(value)`` names each result's outcome (e.g.
        ``"proven"``), and the bar shows the counts so far.
        """
        from tqdm import tqdm

        counts: Counter[str] = Counter()
        with tqdm(total=len(units), desc=label, disable=not progress, dynamic_ncols=True, leave=False) as bar:
            def on_done(index: int, result: UnitResult[R]) -> None:
                if tally is not None:
                    counts[tally(result.value)] += 1
                    bar.set_postfix(dict(counts), refresh=False)
                bar.update(1)

            return self._submit_all(fn, shared, list(units), on_done)

    def _submit_all(self, fn, shared, units, on_done) -> list[UnitResult]:  # pragma: no cover - abstract
        raise NotImplementedError(f"{type(self).__name__} must implement _submit_all")

    def describe(self) -> dict[str, Any]:
        """What ran the units, for the settings of a certificate."""
        return {"executor": self.name}

    def close(self) -> None:
        """Release what the executor started (nothing for the serial one)."""

    def __enter__(self) -> AbstractExecutor:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


class SerialExecutor(AbstractExecutor):
    """Runs every unit in this process, one after the other (the default)."""

    name: ClassVar[str] = "serial"

    def _submit_all(self, fn, shared, units, on_done) -> list[UnitResult]:
        out = []
        for i, unit in enumerate(units):
            result = run_unit(fn, shared, unit)
            on_done(i, result)
            out.append(result)
        return out
