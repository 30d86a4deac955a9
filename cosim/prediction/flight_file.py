"""``DIR/flight_scenario.toml``: the flight scenario with the carried values, runnable and exportable.

The file is the flight scenario's own TOML (its tables, bonds, connections, record, analysis, its
parameter sets and ``[experiment] initial_state``) with the paths made relative to the new folder,
the carried values added to ``[units.NAME.parameters]`` (each with a comment naming the correlation
it comes from) and the stop time of the prediction.  The steady start's derived parameters are not
written: they are derived again when the file is loaded, so ``cosim run`` / ``cosim export-fmu`` of
the file give the nominal prediction run and a changed step rate still follows.
"""

from __future__ import annotations

import json
import math
import os
import re
import tomllib
from pathlib import Path

from cosim.model.scenario import Scenario
from cosim.prediction.carry import Carry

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


def _rel(base: Path, value: str, out: Path) -> str:
    """``value`` (relative to ``base``) relative to ``out``; symbolic links are kept (build/ may be one)."""
    return os.path.relpath(os.path.normpath(os.path.abspath(base / value)), out)


def flight_document(flight: Scenario, carry: Carry, out_dir: Path, stop: float | None = None) -> tuple[dict, dict]:
    """The flight scenario's TOML tables with the carried values and paths relative to ``out_dir``,
    and the comments of the carried values."""
    doc = tomllib.loads(flight.text)  # the file as written (load_scenario adds derived values to raw)
    base = flight.path.parent
    out_dir = Path(os.path.abspath(out_dir))
    records = sorted({s for c in carry.carried for s in c.sources})
    doc["title"] = f"{doc.get('title', flight.path.stem)}, hardware correlated with {', '.join(records) or 'nothing'}"
    if stop is not None:
        doc.setdefault("experiment", {})["stop"] = float(stop)
    for name, u in doc.get("units", {}).items():
        spec = flight.units.get(name)
        moved = spec is not None and (base / str(u.get("fmu", ""))).resolve() != spec.fmu  # --fmu-dir
        for key in ("fmu", "parameter_set"):
            if isinstance(u.get(key), str):
                u[key] = _rel(base, u[key], out_dir)
        if moved:
            u["fmu"] = os.path.relpath(spec.fmu, out_dir)
    analysis = doc.get("analysis", {})
    if isinstance(analysis.get("requirement"), str):
        analysis["requirement"] = _rel(base, analysis["requirement"], out_dir)
    comments = {}
    for c in carry.carried:
        doc["units"][c.unit].setdefault("parameters", {})[c.parameter] = c.value
        iv = f", 95 % [{c.interval[0]:.4g}, {c.interval[1]:.4g}]" if c.interval else ""
        comments[("units", c.unit, "parameters", c.parameter)] = (
            f"{c.unit_si}: {'/'.join(c.labels)} from {', '.join(c.sources)}{iv}; flight value was {c.flight_before!r}")
    return doc, comments


def write_flight_scenario(flight: Scenario, carry: Carry, path: Path, stop: float | None = None) -> Path:
    """Write the correlated flight scenario at ``path`` (see the module docstring)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    doc, comments = flight_document(flight, carry, path.parent, stop)
    records = ", ".join(sorted({s for c in carry.carried for s in c.sources})) or "none"
    head = [f"{flight.path.name} with the hardware identified by cosim correlate ({records}).",
            "Written by cosim predict: the carried values are marked; operating point, load and wing are the flight's.",
            ""]
    path.write_text(dumps(doc, comments, head))
    return path
