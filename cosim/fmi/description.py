"""The one model-description reader: hardened, typed start values, nominal values.

Every module that needs what an FMU declares (variables, start values, model name, default
experiment) reads it here, never with fmpy directly: an FMU is untrusted input, and the
archive checks and the hardened XML parse of :mod:`cosim.fmi.archive` come before fmpy's
schema validation.  Start values come typed (``float``, ``int``, ``bool``, ``str``), and
:func:`nominal_values` is the single rule "nominal value = the scenario's parameter, else the
FMU's start value".
"""

from __future__ import annotations

import zipfile
from dataclasses import dataclass
from pathlib import Path

from fmpy import read_model_description
from fmpy.model_description import ModelDescription

from cosim.errors import InputError
from cosim.fmi.archive import check_archive, read_model_description_xml

REAL_TYPES = ("Real", "Float64", "Float32")


@dataclass(frozen=True)
class Description:
    """What one FMU declares.

    Attributes
    ----------
    path : the FMU file.
    md : fmpy's model description (schema-validated).
    entries : the archive's checked table of contents (for :func:`cosim.fmi.archive.check_binary`).
    starts : variable name -> typed start value (variables without one are absent).
    """

    path: Path
    md: ModelDescription
    entries: tuple[zipfile.ZipInfo, ...]
    starts: dict[str, object]

    @property
    def model_name(self) -> str:
        return self.md.modelName

    @property
    def model_identifier(self) -> str | None:
        cs = self.md.coSimulation
        return cs.modelIdentifier if cs is not None else None

    def causality(self, name: str) -> str | None:
        v = next((v for v in self.md.modelVariables if v.name == name), None)
        return None if v is None else v.causality

    @property
    def guid(self) -> str | None:
        """FMI 2.0 ``guid`` or FMI 3.0 ``instantiationToken``."""
        return getattr(self.md, "guid", None) or getattr(self.md, "instantiationToken", None)

    @property
    def platforms(self) -> list[str]:
        """Platforms the archive has a binary for (``binaries/PLATFORM/``), plus ``sources`` if it ships them."""
        found = []
        for info in self.entries:
            parts = info.filename.split("/")
            if len(parts) > 2 and parts[0] == "binaries" and parts[1] and parts[1] not in found:
                found.append(parts[1])
        if any(i.filename.startswith("sources/") and not i.is_dir() for i in self.entries):
            found.append("sources")
        return found


def variable_unit(v) -> str | None:
    """The unit a model variable declares: its own ``unit``, else its declared type's (None: no unit)."""
    unit = getattr(v, "unit", None)
    if unit:
        return unit
    declared = getattr(v, "declaredType", None)
    return getattr(declared, "unit", None) or None


def read_description(path: str | Path) -> Description:
    """Archive checks, hardened XML parse (no DTD/entities), then fmpy's schema validation.

    Every problem is one :class:`InputError` line naming the FMU."""
    from fmpy.model_description import ValidationError

    path = Path(path)
    infos = check_archive(path)
    read_model_description_xml(path, infos)
    try:
        md = read_model_description(str(path), validate=True)
    except ValidationError as exc:
        problems = [" ".join(str(p).split()) for p in exc.problems] or ["unknown problem"]
        more = f" (and {len(problems) - 1} more)" if len(problems) > 1 else ""
        raise InputError(f"modelDescription.xml fails the FMI schema: {problems[0]}{more}", file=str(path)) from None
    except Exception as exc:  # fmpy raises many types on malformed content
        text = " ".join(str(exc).split()) or type(exc).__name__
        raise InputError(f"invalid modelDescription.xml: {text}", file=str(path)) from None
    starts = {}
    for v in md.modelVariables:
        if v.start is not None:
            starts[v.name] = typed_start(v.start, v.type, v.name, path)
    return Description(path, md, tuple(infos), starts)


def typed_start(start, vtype: str, name: str = "", path: Path | None = None):
    """A start value as the Python type of its FMI type (fmpy keeps the XML text).

    ``vtype``: FMI 2 (``Real``, ``Integer``, ``Boolean``, ``String``, ``Enumeration``) or FMI 3
    (``Float64``, ``Int32``, ...) type name."""
    if not isinstance(start, str):
        return start
    try:
        if vtype in REAL_TYPES:
            return float(start)
        if vtype.startswith(("Int", "UInt")) or vtype == "Enumeration":
            return int(start)
        if vtype == "Boolean":
            if start.strip().lower() in ("true", "1"):
                return True
            if start.strip().lower() in ("false", "0"):
                return False
            raise ValueError(start)
    except ValueError:
        raise InputError(f"variable {name!r}: start value {start!r} is not a valid {vtype}",
                         file=str(path) if path else None) from None
    return start


def nominal_values(parameters: dict, description: Description, causalities: tuple[str, ...] | None = None) -> dict:
    """Nominal values of one unit: its FMU start values, overridden by the scenario's ``parameters``.

    ``causalities``: keep only the start values of variables of these causalities (e.g.
    ``("parameter",)``); the scenario's values are always kept."""
    if causalities is None:
        out = dict(description.starts)
    else:
        keep = {v.name for v in description.md.modelVariables if v.causality in causalities}
        out = {k: v for k, v in description.starts.items() if k in keep}
    out.update(parameters)
    return out


def nominal(parameters: dict, description: Description, name: str, default=None):
    """One nominal value: the scenario's parameter ``name``, else the FMU's start value, else ``default``."""
    if name in parameters:
        return parameters[name]
    return description.starts.get(name, default)


def scenario_nominal(scenario, unit: str, name: str, default=None):
    """:func:`nominal` for unit ``unit`` of a loaded scenario (reads its FMU's description)."""
    spec = scenario.units[unit]
    return nominal(spec.parameters, read_description(spec.fmu), name, default)
