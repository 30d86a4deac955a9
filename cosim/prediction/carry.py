"""What a breadboard correlation carries to the flight configuration, and what it does not (docs/prediction.md).

A correlation (``cosim correlate``) identifies the *hardware*: parameter updates (torque constant,
flexspline stiffness and damping, detent, ...) and added effects (current offsets, gain errors,
torque harmonics, kinematic error, bearing ripple, brush noise), each a parameter of a unit with a
95 % interval.  The same SADE, motor, Harmonic Drive and slip ring fly, so those values are carried
to the units of the same role in the flight scenario (roles: :mod:`cosim.model.roles`; the
correlation's unit names are resolved through the FMUs of its ``correlated_scenario.toml``).

Not carried, each with its reason: the breadboard's operating point (mode, microsteps, current,
step rate, direction, temperature: the flight's stay), its rigid inertia dummy, the facility (the
mount / dynamometer resonance of the ``InterfaceLoads`` unit, the alignment delay, the sensor noise
floor) and the record's unexplained lines (no model holds them).

Several correlations combine per parameter: the carried value is the mean of the values of the
correlations that identified it (a circular mean for a phase, ``*_phase`` in rad), its interval the
union of their intervals (lowest low, highest high).
"""

from __future__ import annotations

import json
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

from cosim.errors import InputError
from cosim.fmi.description import Description, read_description
from cosim.model.files import read_text_bounded
from cosim.model.roles import ROLES, role_of, unit_roles
from cosim.model.scenario import Scenario

REPORT, SCENARIO = "correlation_report.json", "correlated_scenario.toml"
HARDWARE_ROLES = ("sade", "motor", "hd", "slip_ring")  # the units that fly as they were tested
FACILITY_ROLES = {"loads": "facility: the mount / dynamometer resonance between the breadboard and its load "
                           "sensor; the flight interface loads are taken at the flange without it"}
# the breadboard's operating point in the report -> (role, parameter) of the flight scenario
OPERATING_POINT = {"mode": ("sade", "mode"), "microsteps": ("sade", "microsteps"),
                   "peak_current": ("sade", "peak_current"), "step_rate": ("sade", "step_rate"),
                   "direction": ("sade", "direction"), "temperature": ("motor", "temperature")}
BREADBOARD_LOAD = (("hd", "load_inertia", "the breadboard's rigid inertia dummy on the output flange"),)


@dataclass(frozen=True)
class Correlation:
    """One correlation folder, read and checked.

    Attributes
    ----------
    folder : the folder ``cosim correlate -o`` wrote.
    record : the test record's file name.
    report : ``correlation_report.json``.
    roles : the correlation's unit name -> role (from the FMUs of its ``correlated_scenario.toml``).
    parameters : the correlation's unit name -> parameters of ``correlated_scenario.toml``.
    """

    folder: Path
    record: str
    report: dict
    roles: dict[str, str]
    parameters: dict[str, dict]


@dataclass
class Item:
    """One identified value of one correlation: ``unit.parameter = value`` with its 95 % interval."""

    unit: str
    parameter: str
    value: float
    interval: tuple[float, float] | None
    kind: str   # "parameter update" | "effect" | "effect (set)"
    label: str  # hardware_identification, phase_current_offset, ...
    where: str  # position in the report (error messages)


@dataclass
class Carried:
    """A value carried to the flight: ``unit.parameter`` of the flight scenario.

    ``value`` and ``interval`` are in the parameter's SI unit (``unit_si``); ``values`` are those of
    the correlations in ``sources`` (records), combined into ``value``; ``flight_before`` is the flight
    scenario's own value (its parameter set, else the FMU's start value).
    """

    role: str
    unit: str
    parameter: str
    value: float
    interval: tuple[float, float] | None
    kind: str
    labels: list[str]
    sources: list[str]
    values: list[float]
    flight_before: object
    unit_si: str

    @property
    def key(self) -> str:
        return f"{self.unit}.{self.parameter}"

    def as_dict(self) -> dict:
        return {"unit": self.unit, "role": self.role, "parameter": self.parameter, "value": self.value,
                "interval": list(self.interval) if self.interval else None, "si_unit": self.unit_si,
                "kind": self.kind, "labels": self.labels, "sources": self.sources, "values": self.values,
                "flight_before": self.flight_before}


@dataclass
class NotCarried:
    """Something a correlation holds that the flight prediction leaves out, and why."""

    item: str
    value: object
    reason: str
    sources: list[str] = field(default_factory=list)

    def as_dict(self) -> dict:
        return {"item": self.item, "value": self.value, "reason": self.reason, "sources": self.sources}


@dataclass
class Carry:
    """What :func:`carry_to_flight` gives: the carried values, what is left out, how they combine."""

    carried: list[Carried]
    not_carried: list[NotCarried]
    combination: str

    def overrides(self) -> dict[str, object]:
        """``{"unit.parameter": value}`` of the flight scenario."""
        return {c.key: c.value for c in self.carried}


def _finite(v) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)


def read_correlation(folder: str | Path) -> Correlation:
    """Read and check one correlation folder (``correlation_report.json`` and ``correlated_scenario.toml``).

    Raises
    ------
    InputError
        A missing folder or file, a report that is not JSON or lacks the keys the carry reads, a
        unit of the correlated scenario whose FMU cannot be read (its role comes from it).
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise InputError("correlation folder not found (made by `cosim correlate RECORD.csv -o DIR`)",
                         file=str(folder))
    path = folder / REPORT
    if not path.exists():
        raise InputError("no correlation report in this folder (made by `cosim correlate RECORD.csv -o DIR`)",
                         file=str(path))
    try:  # bounded and regular files only, as every input (cosim.model.files)
        report = json.loads(read_text_bounded(path, "correlation report"))
    except ValueError as exc:
        raise InputError(f"cannot read the correlation report: {exc}", file=str(path)) from None
    if not isinstance(report, dict):
        raise InputError("the correlation report is not a JSON object", file=str(path))
    for key, kind in (("parameter_updates", list), ("effects_added", list), ("operating_point", dict)):
        if not isinstance(report.get(key), kind):
            raise InputError(f"the correlation report has no {key!r} ({kind.__name__})", file=str(path))
    scen = folder / SCENARIO
    if not scen.exists():
        raise InputError("no correlated scenario beside the report (the units' roles come from it)",
                         file=str(scen))
    try:
        raw = tomllib.loads(read_text_bounded(scen, "correlated scenario"))
    except tomllib.TOMLDecodeError as exc:
        raise InputError(f"cannot read the correlated scenario: {exc}", file=str(scen)) from None
    units = raw.get("units")
    if not isinstance(units, dict) or not units:
        raise InputError("the correlated scenario has no [units.NAME]", file=str(scen))
    roles, params = {}, {}
    for name, u in units.items():
        fmu = (folder / str(u.get("fmu", ""))).resolve() if isinstance(u, dict) else None
        if fmu is None or not fmu.is_file():
            raise InputError(f"unit {name!r}: FMU {fmu} not found (the role of the correlation's units comes "
                             f"from their FMUs)", file=str(scen))
        role = role_of(read_description(fmu))
        if role is not None:
            roles[name] = role
        params[name] = dict(u.get("parameters", {}))
    return Correlation(folder, str(report.get("record", folder.name)), report, roles, params)


def _interval(iv, name: str, where: str, path: Path) -> tuple[float, float] | None:
    """``[lo, hi]`` or ``{name: [lo, hi]}`` (the brief's and the report's forms) -> (lo, hi) or None."""
    if isinstance(iv, dict):
        iv = iv.get(name)
    if iv is None:
        return None
    if not (isinstance(iv, list | tuple) and len(iv) == 2 and all(_finite(x) for x in iv) and iv[0] <= iv[1]):
        raise InputError(f"{where}: interval of {name!r} must be [low, high], got {iv!r}", file=str(path))
    return float(iv[0]), float(iv[1])


def items_of(cor: Correlation) -> list[Item]:
    """Every identified value of a correlation: its parameter updates and its added effects."""
    path = cor.folder / REPORT
    out = []
    for i, u in enumerate(cor.report["parameter_updates"]):
        where = f"parameter_updates[{i}]"
        name = u.get("parameter", u.get("param")) if isinstance(u, dict) else None
        value = u.get("after", u.get("value")) if isinstance(u, dict) else None
        if not isinstance(name, str) or not isinstance(u.get("unit"), str):
            raise InputError(f"{where}: needs 'unit' and 'parameter'", file=str(path))
        if not _finite(value):
            raise InputError(f"{where}: {u['unit']}.{name}: value {value!r} is not a finite number", file=str(path))
        out.append(Item(u["unit"], name, float(value), _interval(u.get("interval"), name, where, path),
                        "parameter update", str(u.get("label", "parameter update")), where))
    for i, e in enumerate(cor.report["effects_added"]):
        where = f"effects_added[{i}]"
        if not isinstance(e, dict) or not isinstance(e.get("unit"), str) or not isinstance(e.get("parameters"), dict):
            raise InputError(f"{where}: needs 'unit' and 'parameters'", file=str(path))
        label = str(e.get("label", e.get("name", "effect")))
        for kind, values in (("effect", e["parameters"]), ("effect (set)", e.get("fixed") or {})):
            for name, value in values.items():
                if not _finite(value):
                    raise InputError(f"{where} ({label}): {e['unit']}.{name}: value {value!r} is not a finite "
                                     f"number", file=str(path))
                iv = _interval(e.get("intervals", {}), name, where, path) if kind == "effect" else None
                out.append(Item(e["unit"], name, float(value), iv, kind, label, where))
    return out


def combine(values: list[float], phase: bool) -> float:
    """Mean of the correlations' values (circular mean of phases in rad)."""
    if phase:
        return math.atan2(sum(math.sin(v) for v in values), sum(math.cos(v) for v in values))
    return sum(values) / len(values)


def _union(ivs: list[tuple[float, float] | None]) -> tuple[float, float] | None:
    known = [iv for iv in ivs if iv is not None]
    return (min(lo for lo, _ in known), max(hi for _, hi in known)) if known else None


def flight_value(desc: Description, sc: Scenario, unit: str, name: str):
    """The flight scenario's value of ``unit.name``: its parameters, else the FMU's start value."""
    return sc.units[unit].parameters.get(name, desc.starts.get(name))


def si_unit(desc: Description, name: str) -> str:
    """The SI unit an FMU declares for a variable (``"1"`` when dimensionless or not declared)."""
    v = next((v for v in desc.md.modelVariables if v.name == name), None)
    unit = getattr(v, "unit", None) or getattr(getattr(v, "declaredType", None), "unit", None)
    return unit or "1"


def carry_to_flight(correlations: list[Correlation], flight: Scenario) -> Carry:
    """The values of ``correlations`` carried to the units of ``flight``, and what is left out.

    Raises
    ------
    InputError
        A unit of a report that its correlated scenario does not have, or a hardware parameter the
        flight unit of the same role does not declare (naming the unit, the parameter and the FMU).
    """
    froles = unit_roles(flight)
    descs = {u: read_description(flight.units[u].fmu) for u in froles.values()}
    groups: dict[tuple[str, str], list[tuple[Correlation, Item]]] = {}
    left: list[NotCarried] = []
    for cor in correlations:
        path = cor.folder / REPORT
        for it in items_of(cor):
            role = cor.roles.get(it.unit)
            if it.unit not in cor.parameters:
                raise InputError(f"{it.where}: unit {it.unit!r} is not in the correlated scenario "
                                 f"{cor.folder / SCENARIO}", file=str(path))
            what = f"{it.unit}.{it.parameter}"
            if role in FACILITY_ROLES:
                left.append(NotCarried(what, it.value, f"{it.label}: {FACILITY_ROLES[role]}", [cor.record]))
                continue
            if role not in HARDWARE_ROLES:
                left.append(NotCarried(what, it.value, f"{it.label}: the unit has no SADA hardware role "
                                                       f"({role or 'none'})", [cor.record]))
                continue
            if role not in froles:
                left.append(NotCarried(what, it.value, f"{it.label}: the flight configuration has no "
                                                       f"{ROLES[role].title}", [cor.record]))
                continue
            unit = froles[role]
            desc = descs[unit]
            if desc.causality(it.parameter) != "parameter":
                raise InputError(f"{it.where} ({it.label}): the flight unit {unit!r} ({flight.units[unit].fmu.name}) "
                                 f"has no parameter {it.parameter!r}", file=str(path))
            groups.setdefault((unit, it.parameter), []).append((cor, it))
    carried = []
    for (unit, name), entries in groups.items():
        vals = [it.value for _, it in entries]
        value = combine(vals, name.endswith("_phase"))
        iv = _union([it.interval for _, it in entries])
        if iv is not None and not iv[0] <= value <= iv[1]:  # a circular mean outside the union: widen
            iv = (min(iv[0], value), max(iv[1], value))
        role = next(r for r, u in froles.items() if u == unit)
        carried.append(Carried(role, unit, name, value, iv, entries[0][1].kind,
                               sorted({it.label for _, it in entries}), [c.record for c, _ in entries], vals,
                               flight_value(descs[unit], flight, unit, name), si_unit(descs[unit], name)))
    left += breadboard_only(correlations, flight, froles, descs)
    how = ("per parameter: mean of the values of the correlations that identified it (circular mean for a "
           "phase), 95 % interval = union of their intervals")
    return Carry(carried, left, how)


def breadboard_only(correlations: list[Correlation], flight: Scenario, froles: dict[str, str],
                    descs: dict[str, Description]) -> list[NotCarried]:
    """The breadboard's operating point, load and facility: listed, not carried."""
    out: list[NotCarried] = []

    def flight_has(role: str, name: str) -> str:
        unit = froles.get(role)
        if unit is None:
            return f"the flight has no {ROLES[role].title}"
        return f"the flight's {unit}.{name} = {flight_value(descs[unit], flight, unit, name)!r} stays"

    for cor in correlations:
        rep = cor.report
        for k, v in rep["operating_point"].items():
            role, name = OPERATING_POINT.get(k, (None, k))
            stays = flight_has(role, name) if role else "not a flight parameter"
            out.append(NotCarried(f"operating point {k}", v, f"the breadboard's operating point; {stays}",
                                  [cor.record]))
        by_role = {r: u for u, r in cor.roles.items()}
        for role, name, why in BREADBOARD_LOAD:
            unit = by_role.get(role)
            if unit is not None and name in cor.parameters.get(unit, {}):
                out.append(NotCarried(f"{unit}.{name}", cor.parameters[unit][name], f"{why}; {flight_has(role, name)}",
                                      [cor.record]))
        if _finite(rep.get("alignment_delay_s")):
            out.append(NotCarried("alignment delay [s]", rep["alignment_delay_s"],
                                  "facility: delay of the record's acquisition chain", [cor.record]))
        for ch, level in (rep.get("noise_floor") or {}).items():
            out.append(NotCarried(f"{ch} noise floor", level, "facility: the sensor noise of the record "
                                  "(median flat-top amplitude, N.m or N)", [cor.record]))
        lines = [u for u in rep.get("unexplained") or [] if isinstance(u, dict)]
        if lines:
            freqs = [round(float(u["freq_hz"]), 4) for u in lines if _finite(u.get("freq_hz"))]
            out.append(NotCarried(f"{len(lines)} unexplained residual(s) [Hz]", freqs,
                                  "no effect of the model explains them (correlation_report.md, Unexplained), so "
                                  "the flight model does not hold them", [cor.record]))
    return out
