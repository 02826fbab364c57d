"""A small TOML writer for what problem files hold; ``tomllib.loads(dumps(d)) == d``.

[dumps][reachopt.io.toml_text.dumps] writes nested tables as ``[a.b]`` sections (small tables below the top level
inline, as ``box = { x1 = [1, 2] }``), lists of tables as ``[[property]]`` sections, and as values: strings (basic
strings, every control character escaped), integers (64-bit, as TOML allows), floats (``repr``, so they read back
exactly; ``inf``, ``-inf``, ``nan``), booleans and lists of any of these (lists and tables nest inline). Keys that are
not bare keys (``A-Za-z0-9_-``) are quoted. The standard library reads TOML but does not write it.
"""

from __future__ import annotations

import math
import numbers
import re
from typing import Any

from ..errors import ConfigError

__all__ = ["dumps"]

_BARE = re.compile(r"[A-Za-z0-9_-]+")
_ESCAPES = {'"': '\\"', "\\": "\\\\", "\b": "\\b", "\t": "\\t", "\n": "\\n", "\f": "\\f", "\r": "\\r"}
_INT64 = (-(2**63), 2**63 - 1)
_INLINE_WIDTH = 100
"""A table below the top level is written inline when its ``key = { ... }`` line is at most this long."""


def _string(s: str, where: str) -> str:
    out = []
    for ch in s:
        code = ord(ch)
        if ch in _ESCAPES:
            out.append(_ESCAPES[ch])
        elif code < 0x20 or code == 0x7F:
            out.append(f"\\u{code:04X}")
        elif 0xD800 <= code <= 0xDFFF:
            raise ConfigError(f"cannot write a lone surrogate (U+{code:04X}) of a string at {where} in TOML")
        else:
            out.append(ch)
    return '"' + "".join(out) + '"'


def _key(key: Any, where: str) -> str:
    if not isinstance(key, str):
        raise ConfigError(f"TOML keys are strings; got {type(key).__name__} {key!r} at {where}")
    return key if _BARE.fullmatch(key) else _string(key, where)


def _join(where: str, key: str) -> str:
    return f"{where}.{key}" if where else key


def _float(v: float) -> str:
    if math.isnan(v):
        return "nan"
    if math.isinf(v):
        return "inf" if v > 0 else "-inf"
    return repr(float(v))


def _value(v: Any, where: str) -> str:
    """``v`` as a TOML value on one line (lists and tables inline)."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, numbers.Integral):
        if not _INT64[0] <= int(v) <= _INT64[1]:
            raise ConfigError(f"the integer at {where} does not fit TOML's 64 bits: {v}")
        return str(int(v))
    if isinstance(v, numbers.Real):
        return _float(float(v))
    if isinstance(v, str):
        return _string(v, where)
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_value(x, f"{where}[{i}]") for i, x in enumerate(v)) + "]"
    if isinstance(v, dict):
        items = [f"{_key(k, where)} = {_value(x, _join(where, str(k)))}" for k, x in v.items()]
        return "{ " + ", ".join(items) + " }" if items else "{}"
    raise ConfigError(f"cannot write a value of type {type(v).__name__} at {where} in TOML")


def _tables_list(v: Any) -> bool:
    return isinstance(v, list) and bool(v) and all(isinstance(x, dict) for x in v)


def _header(path: tuple[str, ...], where: str, array: bool) -> str:
    name = ".".join(_key(k, where) for k in path)
    return f"[[{name}]]" if array else f"[{name}]"


def _table(lines: list[str], path: tuple[str, ...], table: dict[str, Any], array: bool = False) -> None:
    """Append the section of ``table`` at ``path`` (no header at the top level) and its sub-sections."""
    where = ".".join(path)
    if path:
        if lines:
            lines.append("")
        lines.append(_header(path, where, array))
    later: list[tuple[str, Any]] = []
    for key, value in table.items():
        text = _key(key, where)
        if _tables_list(value):
            later.append((key, value))
        elif isinstance(value, dict):
            inline = f"{text} = {_value(value, _join(where, key))}"
            if path and len(inline) <= _INLINE_WIDTH:
                lines.append(inline)
            else:
                later.append((key, value))
        else:
            lines.append(f"{text} = {_value(value, _join(where, key))}")
    for key, value in later:
        if isinstance(value, dict):
            _table(lines, (*path, key), value)
        else:
            for item in value:
                _table(lines, (*path, key), item, array=True)


def dumps(data: dict[str, Any]) -> str:
    """The TOML text of ``data`` (see the module docstring), such that ``tomllib.loads(dumps(data)) == data``.

    Raises:
        ConfigError: a key that is not a string, a value of another type (``None``, a date, an object), an integer
            beyond 64 bits or a lone surrogate in a string; the message names the key path.
    """
    if not isinstance(data, dict):
        raise ConfigError(f"a TOML document is a table (dict), not {type(data).__name__}")
    lines: list[str] = []
    _table(lines, (), data)
    return "\n".join(lines) + "\n" if lines else ""
