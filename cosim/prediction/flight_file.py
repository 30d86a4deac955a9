"""``DIR/flight_scenario.toml``: the flight scenario with the carried values, runnable and exportable.

The file is the flight scenario's own TOML (its tables, bonds, connections, record, analysis, its
parameter sets and ``[experiment] initial_state``) with the paths made relative to the new folder,
the carried values added to ``[units.NAME.parameters]`` (each with a comment naming the correlation
it comes from) and the stop time of the prediction.  The steady start's derived parameters are not
written: they are derived again when the file is loaded, so ``cosim run`` / ``cosim export-fmu`` of
the file give the nominal prediction run and a changed step rate still follows.
"""

from __future__ import annotations

import os
import tomllib
from pathlib import Path

from cosim.model.scenario import Scenario
from cosim.model.toml_write import dumps
from cosim.prediction.carry import Carry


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
