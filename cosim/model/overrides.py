"""``--set KEY=VALUE`` overrides of a loaded scenario: parsing, routing, checks, and what was applied.

``KEY`` is one of

- ``UNIT.PARAMETER``: a start value of the unit's FMU (its parameters, or any variable it lets be
  set), as in ``[units.UNIT.parameters]``;
- ``experiment.KEY``: a key of ``[experiment]`` (:data:`cosim.model.scenario.EXPERIMENT_KEYS`);
- ``analysis.KEY``: :data:`ANALYSIS_SET_KEYS` (``settle_time`` s, ``bands`` ``[[f_lo, f_hi], ...]``
  Hz, ``channels``, ``requirement``: a mask TOML, a relative path taken from the current folder);
- ``record.KEY``: :data:`RECORD_SET_KEYS` (``decimation``, ``variables``).

The section names come first: a unit named ``experiment``, ``analysis`` or ``record`` cannot be
overridden.  Every override is checked when it is applied, before any FMU is instantiated: an
unknown key or a bad value is an :class:`InputError` that names the override (exit status 2).
What was applied is kept in ``Scenario.overrides`` (key, the text given, the value applied), which
``results.meta.json`` and ``report.json`` record (:mod:`cosim.analysis.provenance`).
"""

from __future__ import annotations

import difflib
import json
import math
from pathlib import Path

from cosim.errors import InputError
from cosim.model.scenario import ALGORITHMS, EXPERIMENT_KEYS, EXTRAPOLATIONS, check_experiment, check_value
from cosim.model.steady_start import INITIAL_STATES, apply_initial_state

SECTIONS = ("experiment", "analysis", "record")
# analysis keys --set accepts (those that change the analysis), with what they take
ANALYSIS_SET_KEYS = {
    "settle_time": "seconds >= 0 left out at the start of the record (s)",
    "bands": "JSON list of [f_lo, f_hi] pairs (Hz), e.g. [[1,10],[10,100]]",
    "channels": "recorded columns or load names, comma-separated or a JSON list",
    "requirement": "requirement mask TOML (a relative path is taken from the current folder)",
}
RECORD_SET_KEYS = {
    "decimation": "record every n-th step (integer >= 1)",
    "variables": "unit.variable columns to record, comma-separated or a JSON list",
}


def parse_value(text: str) -> object:
    """The value of ``--set KEY=TEXT``: an integer, a number, ``true``/``false``, a JSON list, else the text."""
    text = text.strip()
    try:
        return int(text)
    except ValueError:
        pass
    try:
        return float(text)
    except ValueError:
        pass
    if text.lower() in ("true", "false"):
        return text.lower() == "true"
    if text.startswith("["):
        try:
            return json.loads(text)
        except ValueError:
            raise InputError(f"--set value {text!r}: not a JSON list") from None
    return text


def parse_set(items: list[str] | None) -> tuple[dict[str, object], dict[str, str]]:
    """``--set`` options -> ``({key: value}, {key: the option as given})``.

    Raises
    ------
    InputError
        For an option without ``=`` or with an empty key.
    """
    values: dict[str, object] = {}
    given: dict[str, str] = {}
    for item in items or []:
        if "=" not in item:
            raise InputError(f"--set {item!r}: expected unit.parameter=value (or experiment., analysis., record.)")
        key, text = (s.strip() for s in item.split("=", 1))
        if not key:
            raise InputError(f"--set {item!r}: no key before '='")
        try:
            values[key] = parse_value(text)
        except InputError as exc:
            raise InputError(f"--set {key}: {exc}") from None
        given[key] = f"--set {item}"
    return values, given


def _hint(name: str, choices) -> str:
    close = difflib.get_close_matches(name, list(choices), n=1)
    return f" (did you mean {close[0]!r}?)" if close else ""


def _names(value, key: str) -> list[str]:
    """A list of names from a JSON list or a comma-separated text."""
    if isinstance(value, str):
        value = [v.strip() for v in value.split(",") if v.strip()]
    if not isinstance(value, list) or not value or not all(isinstance(v, str) and v for v in value):
        raise InputError(f"override {key!r}: expected names, comma-separated or a JSON list, got {value!r}")
    if len(set(value)) != len(value):
        dup = next(v for v in value if value.count(v) > 1)
        raise InputError(f"override {key!r}: names {dup!r} twice")
    return value


def _seconds(value, key: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value) or value < 0:
        raise InputError(f"override {key!r}: expected a number of seconds >= 0, got {value!r}")
    return float(value)


def _analysis(sc, name: str, value, key: str) -> object:
    """Check and apply ``analysis.NAME = value``; return the value applied."""
    if name not in ANALYSIS_SET_KEYS:
        raise InputError(f"override {key!r}: unknown analysis key{_hint(name, ANALYSIS_SET_KEYS)}; --set accepts "
                         + ", ".join(f"analysis.{k}" for k in ANALYSIS_SET_KEYS))
    if name == "settle_time":
        value = _seconds(value, key)
        sc.settle_source = "--set"
    elif name == "bands":
        ok = isinstance(value, list) and value and all(
            isinstance(b, list) and len(b) == 2 and all(isinstance(x, int | float) and not isinstance(x, bool)
                                                        and math.isfinite(x) for x in b) and 0 <= b[0] < b[1]
            for b in value)
        if not ok:
            raise InputError(f"override {key!r}: expected a JSON list of [f_lo, f_hi] pairs with 0 <= f_lo < f_hi "
                             f"(Hz), got {value!r}")
        value = [[float(lo), float(hi)] for lo, hi in value]
    elif name == "channels":
        from cosim.analysis.records import LOAD_CHANNELS

        value = _names(value, key)
        for ch in value:
            unit = ch.split(".", 1)[0]
            if ("." in ch and unit not in sc.units and unit != "bond") or ("." not in ch and ch not in LOAD_CHANNELS):
                raise InputError(f"override {key!r}: {ch!r} is neither a load ({', '.join(LOAD_CHANNELS)}) nor "
                                 f"'unit.variable' of a unit of the scenario{_hint(unit, sc.units)}")
    else:  # requirement: checked now, kept as an absolute path (the analysis takes it from the scenario's folder)
        from cosim.analysis.requirements import load_requirement

        if not isinstance(value, str) or not value.strip():
            raise InputError(f"override {key!r}: expected the path of a requirement mask TOML, got {value!r}")
        path = Path(value).expanduser().resolve()
        try:
            load_requirement(path)
        except InputError as exc:
            raise InputError(f"override {key!r}: {exc}") from None
        value = str(path)
    sc.analysis[name] = value
    return value


def _record(sc, name: str, value, key: str) -> object:
    """Check and apply ``record.NAME = value``; return the value applied."""
    if name not in RECORD_SET_KEYS:
        raise InputError(f"override {key!r}: unknown record key{_hint(name, RECORD_SET_KEYS)}; --set accepts "
                         + ", ".join(f"record.{k}" for k in RECORD_SET_KEYS))
    if name == "decimation":
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise InputError(f"override {key!r}: expected an integer >= 1, got {value!r}")
        sc.decimation = value
        return value
    refs = _names(value, key)
    for ref in refs:
        unit = ref.split(".", 1)[0]
        if "." not in ref or unit not in sc.units:
            raise InputError(f"override {key!r}: {ref!r} is not 'unit.variable' of a unit of the scenario"
                             f"{_hint(unit, sc.units)}")
    sc.record = refs
    return refs


def _experiment(sc, name: str, value, key: str) -> object:
    if name not in EXPERIMENT_KEYS:
        close = difflib.get_close_matches(name, EXPERIMENT_KEYS, n=1)
        hint = f" (did you mean 'experiment.{close[0]}'?)" if close else ""
        raise InputError(f"override {key!r}: unknown experiment key{hint}")
    kind = EXPERIMENT_KEYS[name]
    if kind in (float, int):
        what = "an integer" if kind is int else "a number"
        if isinstance(value, bool) or (kind is int and isinstance(value, float) and not value.is_integer()):
            raise InputError(f"override {key!r}: expected {what}, got {value!r}")
        try:
            value = kind(value)
        except (TypeError, ValueError, OverflowError):
            raise InputError(f"override {key!r}: expected {what}, got {value!r}") from None
    elif kind is str:
        value = str(value)
    setattr(sc.experiment, name, value)
    return value


def apply_overrides(sc, overrides: dict[str, object], given: dict[str, str] | None = None) -> None:
    """Apply ``{"unit.param" | "experiment.key" | "analysis.key" | "record.key": value}`` to a loaded scenario.

    The values are checked like the file's (an :class:`InputError` names the override); the
    experiment is checked again as a whole.  Each override applied is kept in ``sc.overrides``
    (``key``, ``given``: the option as typed, else the value's repr; ``value``: as applied).

    Parameters
    ----------
    sc : a loaded :class:`cosim.model.scenario.Scenario`.
    overrides : key -> value.
    given : key -> the command-line text it came from (:func:`parse_set`), for the record.
    """
    exp_changed = False
    for key, value in overrides.items():
        if not isinstance(key, str) or "." not in key:
            raise InputError(f"override {key!r} must be 'unit.parameter', 'experiment.key', 'analysis.key' "
                             "or 'record.key'")
        head, name = key.split(".", 1)
        entry = {"key": key, "given": (given or {}).get(key, repr(value)), "section": head}
        if head == "experiment":
            entry["value"] = _experiment(sc, name, value, key)
            exp_changed = True
        elif head == "analysis":
            entry["value"] = _analysis(sc, name, value, key)
        elif head == "record":
            entry["value"] = _record(sc, name, value, key)
        elif head in sc.units:
            check_value(value, f"override {key!r}", sc.path, None)
            sc.units[head].parameters[name] = value
            entry.update(section="units", instance=head, variable=name, value=value)
        else:
            raise InputError(f"override {key!r}: unknown unit {head!r}{_hint(head, sc.units)} (or section: "
                             f"{', '.join(SECTIONS)})")
        sc.overrides[key] = entry
    if exp_changed:
        exp = sc.experiment
        if exp.order is not None and (not isinstance(exp.order, list) or not all(isinstance(u, str) and u in sc.units
                                                                                 for u in exp.order)):
            raise InputError(f"override experiment.order: {exp.order!r} must be a list of unit names")
        if not isinstance(exp.rates, dict) or any(u not in sc.units for u in exp.rates):
            raise InputError(f"override experiment.rates: {exp.rates!r} must map unit names to integers")
        check_experiment(exp, sc.path, "", origin="after the overrides")
    apply_initial_state(sc)


def settable_keys() -> dict[str, dict[str, str]]:
    """The section keys ``--set`` accepts, with what each takes (``cosim inspect SCENARIO``)."""
    kinds = {float: "number", int: "integer", str: "text", bool: "true | false", list: "JSON list of unit names"}
    choices = {"algorithm": ALGORITHMS, "extrapolation": EXTRAPOLATIONS, "initial_state": INITIAL_STATES}
    experiment = {k: " | ".join(choices[k]) if k in choices else kinds[v] for k, v in EXPERIMENT_KEYS.items()
                  if v in kinds and k != "description"}
    return {"experiment": experiment, "analysis": dict(ANALYSIS_SET_KEYS), "record": dict(RECORD_SET_KEYS)}
