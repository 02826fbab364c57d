"""Names a user types (experiments, systems, verifiers, instances): one spelling printed, both accepted.

Every registry of named things is a [NameTable][reachopt.names.NameTable]. Its canonical keys are lower case with
hyphens (``double-integrator``, ``alpha-crown``); lookups also accept underscores (``double_integrator``), which
older run directories and scripts use. An unknown name raises [UnknownNameError][reachopt.errors.UnknownNameError]
naming the closest valid choices.
"""

from __future__ import annotations

import difflib
from collections.abc import Iterable, Iterator, Mapping, MutableMapping
from typing import Generic, TypeVar

from .errors import UnknownNameError

__all__ = ["NameTable", "canonical", "closest", "unknown_name"]

V = TypeVar("V")


def canonical(name: str) -> str:
    """The printed spelling of a name: stripped, lower case, ``_`` and spaces as ``-``."""
    return "-".join(str(name).strip().lower().replace("_", "-").split())


def closest(name: str, choices: Iterable[str], n: int = 3) -> list[str]:
    """Up to ``n`` of ``choices`` that look most like ``name`` (by canonical spelling)."""
    choices = sorted(choices)
    key = canonical(name)
    hits = difflib.get_close_matches(key, choices, n=n, cutoff=0.5)
    hits += [c for c in choices if key and (key in c or c in key) and c not in hits]
    return hits[:n]


def unknown_name(kind: str, name: str, choices: Iterable[str],
                 error: type[UnknownNameError] = UnknownNameError) -> UnknownNameError:
    """The error for an unknown ``kind`` name: the closest choices, or all of them when none is close."""
    choices = sorted(choices)
    near = closest(name, choices)
    if near:
        hint = "did you mean " + " or ".join(repr(c) for c in near) + "?"
        if len(choices) <= 12:
            hint += f" (choices: {', '.join(choices)})"
    else:
        hint = f"choose one of: {', '.join(choices)}"
    return error(f"unknown {kind} {name!r}; {hint}")


class NameTable(MutableMapping[str, V], Generic[V]):
    """A dict keyed by canonical names that accepts any spelling (see [canonical][reachopt.names.canonical]).

    Args:
        kind: what the names name, for error messages (``"experiment"``, ``"system"``, ...).
        items: initial entries.
        error: the exception class raised for an unknown name.
    """

    def __init__(self, kind: str, items: Mapping[str, V] | Iterable[tuple[str, V]] = (),
                 error: type[UnknownNameError] = UnknownNameError) -> None:
        self.kind, self.error = kind, error
        self._data: dict[str, V] = {}
        for k, v in dict(items).items():
            self[k] = v

    def __getitem__(self, name: str) -> V:
        try:
            return self._data[canonical(name)]
        except KeyError:
            raise unknown_name(self.kind, name, self._data, self.error) from None

    def __setitem__(self, name: str, value: V) -> None:
        self._data[canonical(name)] = value

    def __delitem__(self, name: str) -> None:
        del self._data[canonical(name)]

    def __contains__(self, name: object) -> bool:
        return isinstance(name, str) and canonical(name) in self._data

    def __iter__(self) -> Iterator[str]:
        return iter(self._data)

    def __len__(self) -> int:
        return len(self._data)

    def __repr__(self) -> str:
        return f"NameTable({self.kind!r}, {sorted(self._data)})"
