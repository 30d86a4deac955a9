"""What made a result: the record written into ``results.meta.json`` and ``report.json``.

:func:`provenance` gives the scenario file (path and SHA-256), every override as given and as
applied (a unit parameter with the FMU variable it sets: type, causality, unit), the parameters the
steady start derived, the settle time and where it comes from, the recorded variables and their
decimation, the versions of the software that ran, and each FMU's GUID and SHA-256.

:func:`resolved_overrides` reads each overridden unit's FMU description (the hardened reader), so
an override of a variable the FMU does not have is refused before the run, naming the override.
"""

from __future__ import annotations

import platform
from pathlib import Path

from cosim.errors import InputError
from cosim.fmi.archive import file_sha256 as sha256


def versions() -> dict[str, str | None]:
    """Versions of this package (the code that ran, ``cosim.__version__``), Python and the libraries."""
    from importlib.metadata import PackageNotFoundError, version

    import cosim

    out: dict[str, str | None] = {"cosim": cosim.__version__, "python": platform.python_version()}
    for dist in ("fmpy", "numpy", "scipy", "pythonfmu"):
        try:
            out[dist] = version(dist)
        except PackageNotFoundError:
            out[dist] = None
    return out


SECONDS = ("analysis.settle_time", "experiment.start", "experiment.stop", "experiment.step",
           "experiment.ecco_min_step", "experiment.ecco_max_step")  # overrides whose value is in s


def _typed(value, vtype: str):
    """The value an FMU variable of type ``vtype`` receives (cosim.fmi.unit.Unit.set_value)."""
    if vtype in ("Real", "Float64", "Float32") and isinstance(value, int | float) and not isinstance(value, bool):
        return float(value)
    if (vtype.startswith(("Int", "UInt")) or vtype == "Enumeration") and isinstance(value, float) \
            and value.is_integer():
        return int(value)
    return value


def resolved_overrides(sc) -> list[dict]:
    """The scenario's overrides (``Scenario.overrides``), unit parameters with the FMU variable they set.

    Raises
    ------
    InputError
        For an override of a variable the unit's FMU does not declare (with the closest name).
    """
    import difflib

    from cosim.fmi.description import read_description, variable_unit

    descriptions: dict = {}

    def variable(key: str, unit: str, name: str):
        spec = sc.units[unit]
        if unit not in descriptions:
            descriptions[unit] = read_description(spec.fmu)
        md = descriptions[unit].md
        var = next((v for v in md.modelVariables if v.name == name), None)
        if var is None:
            close = difflib.get_close_matches(name, [v.name for v in md.modelVariables], n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            raise InputError(f"override {key!r}: unit {unit!r} ({Path(spec.fmu).name}) has no variable "
                             f"{name!r}{hint}")
        return var

    out = []
    for key, entry in sc.overrides.items():
        entry = dict(entry)
        unit = entry.get("instance")
        if key in ("record.variables", "analysis.channels"):  # recorded columns: variables of the units' FMUs
            for ref in entry["value"]:
                if "." in ref and ref.split(".", 1)[0] in sc.units:
                    variable(key, *ref.split(".", 1))
        if unit is not None and unit in sc.units:
            spec = sc.units[unit]
            var = variable(key, unit, entry["variable"])
            entry.update(value=_typed(spec.parameters.get(entry["variable"], entry["value"]), var.type),
                         unit=variable_unit(var), type=var.type, causality=var.causality, fmu=str(spec.fmu))
        elif key in SECONDS:
            entry["unit"] = "s"
        elif key == "analysis.bands":
            entry["unit"] = "Hz"
        out.append(entry)
    return out


def provenance(sc, overrides: list[dict] | None = None) -> dict:
    """The record of what made a run of scenario ``sc`` (module docstring); JSON-ready.

    ``overrides``: :func:`resolved_overrides` of ``sc`` if already computed."""
    settle = sc.analysis.get("settle_time")
    return {
        "scenario": str(sc.path),
        "scenario_sha256": sha256(sc.path),
        "overrides": resolved_overrides(sc) if overrides is None else overrides,
        "derived_parameters": {f"{u}.{p}": sc.units[u].parameters.get(p) for u, p in sorted(sc.derived)},
        "settle_time": {"value": float(settle) if settle is not None else 0.0, "unit": "s",
                        "source": sc.settle_source if settle is not None else "default"},
        "record": {"variables": sc.record, "decimation": sc.decimation},
        "versions": versions(),
        "fmus": {n: {"fmu": str(u.fmu), "guid": _guid(u.fmu), "sha256": sha256(u.fmu)} for n, u in sc.units.items()},
    }


def _guid(fmu: Path) -> str | None:
    from cosim.fmi.description import read_description

    try:
        return read_description(fmu).guid
    except InputError:  # refused with its reason when the run loads the unit
        return None
