"""The roles registry: which unit of a scenario is the SADE, the motor, the Harmonic Drive, ...

Clients that reason about the physics of the chain (motorization margins, the monolithic
reference, the correlation, the test-bench records, the composite FMU) find a unit by its
role, never by the name a scenario gives it.  A role is recognised from the FMU's model name
or model identifier (our units, ``fmus_src/``), so a user scenario may name its units as it
likes; a foreign FMU has no role unless it declares one of these model names.
"""

from __future__ import annotations

from dataclasses import dataclass
from types import MappingProxyType

from cosim.errors import InputError
from cosim.fmi.description import Description, read_description


@dataclass(frozen=True)
class Role:
    """One role of the SADA chain: its key, the model names that play it, and what it is."""

    key: str
    models: tuple[str, ...]
    title: str


# Read-only: the registry is data, not state.
ROLES = MappingProxyType({r.key: r for r in (
    Role("sade", ("Sade",), "SADE (drive electronics)"),
    Role("motor", ("StepperMotor",), "stepper motor"),
    Role("hd", ("HarmonicDrive",), "Harmonic Drive"),
    Role("slip_ring", ("SlipRing",), "slip ring"),
    Role("solar_array", ("SolarArray",), "solar array"),
    Role("loads", ("InterfaceLoads",), "interface loads"),
)})


def role_of(description: Description) -> str | None:
    """The role of an FMU from its model identifier or model name (None: no role)."""
    names = {description.model_identifier, description.model_name}
    return next((r.key for r in ROLES.values() if names & set(r.models)), None)


def unit_roles(scenario, *, descriptions: dict[str, Description] | None = None) -> dict[str, str]:
    """Role -> scenario unit name (the first unit of each role, in scenario order).

    An FMU that cannot be read has no role (the run itself reports it); a missing file is an
    :class:`InputError` naming the unit and the path.  ``descriptions``: already read ones.
    """
    roles: dict[str, str] = {}
    for name, desc in _descriptions(scenario, descriptions).items():
        role = role_of(desc) if desc is not None else None
        if role is not None and role not in roles:
            roles[role] = name
    return roles


def units_by_role(scenario, *, descriptions: dict[str, Description] | None = None) -> dict[str, str]:
    """Unit name -> role, for every unit that has one."""
    return {name: role_of(desc) for name, desc in _descriptions(scenario, descriptions).items()
            if desc is not None and role_of(desc) is not None}


def _descriptions(scenario, given: dict[str, Description] | None) -> dict[str, Description | None]:
    out: dict[str, Description | None] = {}
    for name, spec in scenario.units.items():
        if given is not None and name in given:
            out[name] = given[name]
            continue
        if not spec.fmu.is_file():
            raise InputError(f"unit {name!r}: FMU file {spec.fmu} does not exist (build the FMUs with "
                             f"`python3 build_fmus.py`, or pass the folder that holds them)",
                             file=str(scenario.path), line=spec.line)
        try:
            out[name] = read_description(spec.fmu)
        except InputError:  # a foreign or unreadable FMU simply has no role
            out[name] = None
    return out
