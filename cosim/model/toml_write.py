"""Writing TOML: scenario files the platform writes (a correlated breadboard, a correlated flight
scenario), from values and nested tables, read back by :func:`cosim.model.scenario.load_scenario`.

The standard library reads TOML (``tomllib``) but does not write it; the files are small, so a
writer of the value kinds a scenario holds (bool, int, finite float, string, array, inline table,
tables and arrays of tables, comments by key path) is all that is needed.
"""

from __future__ import annotations

import json
import math
import re

BARE_KEY = re.compile(r"^[A-Za-z0-9_-]+$")


def _key(k: str) -> str:
    return k if BARE_KEY.match(k) else json.dumps(k)


def toml_value(v) -> str:
    """One TOML value: bool, int, finite float, string, array or inline table."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if not math.isfinite(v):
            raise ValueError(f"cannot write the non-finite number {v!r} to a scenario")
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list | tuple):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{_key(k)} = {toml_value(x)}" for k, x in v.items()) + "}"
    raise TypeError(f"cannot write {v!r} to TOML")


def _is_table_array(v) -> bool:
    return isinstance(v, list) and bool(v) and all(isinstance(x, dict) for x in v)


def _table(lines: list[str], path: tuple[str, ...], d: dict, comments: dict, header: str | None,
           force: bool = False) -> None:
    scalars = {k: v for k, v in d.items() if not isinstance(v, dict) and not _is_table_array(v)}
    if header is not None and (force or scalars or not any(isinstance(v, dict) for v in d.values())):
        lines += ["", header]
    for k, v in scalars.items():
        note = comments.get((*path, k))
        lines.append(f"{_key(k)} = {toml_value(v)}" + (f"  # {note}" if note else ""))
    for k, v in d.items():
        sub = (*path, k)
        name = ".".join(_key(x) for x in sub)
        if isinstance(v, dict):
            _table(lines, sub, v, comments, f"[{name}]")
        elif _is_table_array(v):
            for entry in v:
                _table(lines, sub, entry, comments, f"[[{name}]]", force=True)


def dumps(doc: dict, comments: dict[tuple[str, ...], str] | None = None, head: list[str] | None = None) -> str:
    """A TOML document from nested dicts (tables, arrays of tables, values); ``comments`` by key path."""
    lines = [f"# {h}" if h else "#" for h in head or []]
    _table(lines, (), doc, comments or {}, None)
    return "\n".join(lines).lstrip("\n") + "\n"
