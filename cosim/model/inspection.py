"""``cosim inspect SCENARIO``: what a scenario runs and what ``--set`` accepts.

:func:`scenario_info` takes a loaded scenario (TOML or SSP, with its overrides) and gives, JSON-ready:
the experiment, each unit with its FMU and the parameters ``--set UNIT.PARAM=`` accepts (unit,
FMU start value, nominal value and where it comes from, min, max, description), the bonds and the
other connections, what is recorded, the analysis settings and the ``experiment`` / ``analysis`` /
``record`` keys ``--set`` accepts.  :func:`format_scenario` gives the plain text.  The FMUs are read
with the hardened reader (:mod:`cosim.fmi.description`); a unit whose FMU cannot be read carries
its ``error``.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

from cosim.errors import InputError
from cosim.fmi.description import read_description
from cosim.fmi.inspection import table, value_text, variable_info
from cosim.model.overrides import settable_keys
from cosim.model.ports import find_bonds
from cosim.model.steady_start import derived_settle_time

SETTABLE_CAUSALITIES = ("parameter", "structuralParameter")
EXPERIMENT_UNITS = {"start": "s", "stop": "s", "step": "s", "ecco_min_step": "s", "ecco_max_step": "s",
                    "ecco_abs_tolerance": None, "tolerance": None}


def _unit_info(sc, name: str) -> dict:
    spec = sc.units[name]
    out: dict = {"fmu": str(spec.fmu), "parameters": []}
    try:
        desc = read_description(spec.fmu)
    except InputError as exc:
        out["error"] = str(exc)
        return out
    out.update(model_name=desc.model_name, fmi_version=desc.md.fmiVersion, guid=desc.guid)
    for v in desc.md.modelVariables:
        if v.causality not in SETTABLE_CAUSALITIES:
            continue
        info = variable_info(desc, v)
        if (name, v.name) in sc.derived:
            source = "steady start"
        elif v.name in spec.parameters:
            source = "scenario"
        else:
            source = "FMU start"
        out["parameters"].append({**info, "nominal": spec.parameters.get(v.name, info["start"]), "source": source})
    declared = {v.name for v in desc.md.modelVariables}
    unknown = sorted(set(spec.parameters) - declared)
    if unknown:
        out["error"] = f"the scenario sets {', '.join(unknown)}, which {Path(spec.fmu).name} does not declare"
    return out


def scenario_info(sc) -> dict:
    """What the loaded :class:`cosim.model.scenario.Scenario` ``sc`` runs (module docstring)."""
    exp = {f.name: getattr(sc.experiment, f.name) for f in dataclasses.fields(sc.experiment)}
    bonds = find_bonds(sc.connections, sc.ports)
    bonded = {(b.up, b.up_flow) for b in bonds} | {(b.down, b.down_effort) for b in bonds}
    return {
        "scenario": str(sc.path),
        "title": sc.raw.get("title"),
        "experiment": exp,
        "experiment_units": {k: u for k, u in EXPERIMENT_UNITS.items() if u},
        "units": {n: _unit_info(sc, n) for n in sc.units},
        "bonds": [{"name": b.name, "kind": b.kind, "from": f"{b.up}.{b.up_port}", "to": f"{b.down}.{b.down_port}",
                   "flow": f"{b.up}.{b.up_flow} -> {b.down}.{b.down_flow}",
                   "effort": f"{b.down}.{b.down_effort} -> {b.up}.{b.up_effort}"} for b in bonds],
        "connections": [{"from": f"{c.src_unit}.{c.src_var}", "to": f"{c.dst_unit}.{c.dst_var}", "factor": c.factor,
                         "offset": c.offset, "kind": c.kind.value}
                        for c in sc.connections if c.bond is None and (c.src_unit, c.src_var) not in bonded],
        "record": {"variables": sc.record, "decimation": sc.decimation},
        "analysis": dict(sc.analysis),
        "settle_time_source": sc.settle_source,
        "derived_settle_time_s": derived_settle_time(sc),
        "set_keys": settable_keys(),
    }


def format_scenario(info: dict) -> str:
    """Plain text of :func:`scenario_info`."""
    exp = info["experiment"]
    eu = info["experiment_units"]
    lines = [info["scenario"] + (f"  ({info['title']})" if info["title"] else ""), "",
             "experiment: " + ", ".join(f"{k} {value_text(exp[k], eu.get(k))}" for k in
                                        ("start", "stop", "step", "algorithm", "initial_state", "extrapolation")),
             ""]
    for name, u in info["units"].items():
        head = f"unit {name}: {u['fmu']}"
        if "model_name" in u:
            head += f" ({u['model_name']}, FMI {u['fmi_version']}, GUID {u['guid']})"
        lines.append(head)
        if u.get("error"):
            lines.append(f"  error: {u['error']}")
        if u["parameters"]:
            rows = [[f"{name}.{p['name']}", p["unit"] or "-", value_text(p["start"]), value_text(p["nominal"]),
                     p["source"], value_text(p["min"]), value_text(p["max"]), p["description"]]
                    for p in u["parameters"]]
            lines += ["  " + r for r in table(rows, ["--set", "unit", "FMU start", "nominal", "from", "min", "max",
                                                     "description"])]
        lines.append("")
    lines.append(f"bonds ({len(info['bonds'])}):")
    lines += [f"  {b['name']} ({b['kind']}): {b['from']} -> {b['to']}; flow {b['flow']}, effort {b['effort']}"
              for b in info["bonds"]] or ["  none"]
    lines.append(f"connections outside the bonds ({len(info['connections'])}):")
    lines += [f"  {c['from']} -> {c['to']}" + (f" (x {c['factor']:g} + {c['offset']:g})"
                                                 if (c["factor"], c["offset"]) != (1.0, 0.0) else "")
              for c in info["connections"]] or ["  none"]
    rec = info["record"]
    lines += ["", f"record: {', '.join(rec['variables']) if rec['variables'] else 'every Real output'}, "
                  f"every {rec['decimation']} step(s)"]
    ana = info["analysis"]
    settle = ana.get("settle_time")
    lines.append("analysis: " + ", ".join(
        [f"settle_time {value_text(settle, 's')} ({info['settle_time_source']})" if settle is not None
         else "settle_time 0 s (default)"]
        + [f"{k} {v}" for k, v in ana.items() if k not in ("settle_time", "description")]))
    if info["derived_settle_time_s"] is not None:
        lines.append(f"  the 3 tau rule (cosim/model/steady_start.py) gives {info['derived_settle_time_s']:.3g} s "
                     f"for this start (initial_state = {exp['initial_state']}); a scenario without settle_time uses it")
    lines += ["", "--set also accepts:"]
    rows = [[f"{section}.{k}", what] for section, keys in info["set_keys"].items() for k, what in keys.items()]
    lines += ["  " + r for r in table(rows, ["key", "value"])[1:]]
    return "\n".join(lines)
