"""Ports and power bonds, declared (docs/architecture.md section 3).

A **port** is one end of a power bond on one unit: the variables that carry its position
(shaft angle, optional), flow (shaft speed, coil voltage) and effort (shaft torque, coil
current).  Our units follow the naming convention of section 3 (:data:`CONVENTION`: ports
``shaft_in``, ``shaft_out``, ``coil1``, ``coil2``); a foreign FMU whose variables are named
otherwise declares a **port map** in its scenario::

    [units.slip_ring.ports.shaft_in]
    angle = { variable = "angle_in_deg", factor = 57.29577951308232 }   # FMU value = factor x SI (deg/rad)
    speed = "speed_in"
    torque = "reaction_torque"

A **bond** joins the upstream port's (motion, voltage) outputs to the downstream port's inputs
and the downstream port's effort output back to the upstream port's effort input.  Bonds are
declared by ``[[bonds]]`` tables, which expand into these connections (:func:`expand_bond`);
connections written one by one between two ports (an SSP from another tool, a scenario written
by the correlation) form the same bond (:func:`find_bonds`).  Every connection carries its
direction and kind (:func:`classify`), taken from the ports it joins, never from a name suffix.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
from dataclasses import dataclass
from enum import StrEnum
from pathlib import Path

from cosim.errors import InputError


class Direction(StrEnum):
    """Which way a connection carries its value along the chain."""

    FORWARD = "forward"    # states downstream: angle, speed, coil voltage (and plain signals)
    BACKWARD = "backward"  # generalized forces upstream: torque, coil current


class Kind(StrEnum):
    """What a connection carries."""

    MOTION = "mechanical motion"   # shaft angle (rad) or speed (rad/s)
    TORQUE = "mechanical torque"   # N.m
    VOLTAGE = "electrical voltage"  # V
    CURRENT = "electrical current"  # A
    SIGNAL = "signal"               # anything that is not part of a port (housing loads, commands)


# port kind -> (role -> connection kind); the first role of a kind with a flow is its flow
PORT_ROLES: dict[str, dict[str, Kind]] = {
    "shaft": {"angle": Kind.MOTION, "speed": Kind.MOTION, "torque": Kind.TORQUE},
    "coil": {"voltage": Kind.VOLTAGE, "current": Kind.CURRENT},
}
FLOW = {"shaft": "speed", "coil": "voltage"}
EFFORT = {"shaft": "torque", "coil": "current"}
POSITION = {"shaft": "angle"}
BOND_KIND = {"shaft": "mechanical", "coil": "electrical"}

# The naming convention of our own units (docs/architecture.md section 3): port -> (kind, role -> variable).
CONVENTION: dict[str, tuple[str, dict[str, str]]] = {
    "shaft_in": ("shaft", {"angle": "shaft_in_phi", "speed": "shaft_in_w", "torque": "shaft_in_tau"}),
    "shaft_out": ("shaft", {"angle": "shaft_out_phi", "speed": "shaft_out_w", "torque": "shaft_out_tau"}),
    "coil1": ("coil", {"voltage": "coil1_v", "current": "coil1_i"}),
    "coil2": ("coil", {"voltage": "coil2_v", "current": "coil2_i"}),
}
# [[bonds]] kind -> (upstream port, downstream port) pairs, in the order their connections are written
BOND_KINDS: dict[str, tuple[tuple[str, str], ...]] = {
    "shaft": (("shaft_out", "shaft_in"),),
    "coils": (("coil1", "coil1"), ("coil2", "coil2")),
}
BOND_KEYS = {"from", "to", "kind", "description"}


@dataclass(frozen=True)
class PortVariable:
    """One variable of a port: its FMU name and ``factor`` = FMU value per SI unit (deg: 180/pi)."""

    name: str
    factor: float = 1.0


@dataclass(frozen=True)
class Port:
    """One end of a power bond on one unit.

    Attributes
    ----------
    unit, name : the unit and the port's name (``shaft_in``, ``shaft_out``, ``coil1``, ...).
    kind : ``shaft`` (angle rad, speed rad/s, torque N.m) or ``coil`` (voltage V, current A).
    variables : role -> :class:`PortVariable`.
    line : line of its port map in the scenario (None: the convention, or a port map from SSP).
    declared : from a port map (True) or from the naming convention of section 3 (False).
    """

    unit: str
    name: str
    kind: str
    variables: tuple[tuple[str, PortVariable], ...]
    line: int | None = None
    declared: bool = True

    def get(self, role: str) -> PortVariable | None:
        return dict(self.variables).get(role)

    @property
    def flow(self) -> PortVariable:
        return dict(self.variables)[FLOW[self.kind]]

    @property
    def effort(self) -> PortVariable:
        return dict(self.variables)[EFFORT[self.kind]]

    def role_of(self, variable: str) -> str | None:
        return next((r for r, v in self.variables if v.name == variable), None)

    def describe(self) -> dict:
        return {r: (v.name if v.factor == 1.0 else {"variable": v.name, "factor": v.factor})
                for r, v in self.variables}


@dataclass(frozen=True)
class Bond:
    """A power bond between an upstream and a downstream unit, with its explicit variables.

    ``flow`` (speed rad/s, voltage V) goes forward from ``up`` to ``down``, ``effort`` (torque
    N.m, current A) back.  Mechanical: P = tau * w; electrical: P = v * i.

    Attributes
    ----------
    up_flow, down_flow : upstream flow output, downstream flow input.
    down_effort, up_effort : downstream effort output, upstream effort input.
    position : upstream output of the shaft angle in rad (the bond monitor's displacement), or
        None (electrical bonds, a port without an angle or with one not in rad: flow * h is used).
    up_port, down_port : the port names; ``line``: the scenario line that declares it.
    """

    name: str
    kind: str  # "mechanical" | "electrical"
    up: str
    down: str
    up_flow: str
    down_flow: str
    down_effort: str
    up_effort: str
    position: str | None = None
    up_port: str = ""
    down_port: str = ""
    line: int | None = None


# --- port maps ----------------------------------------------------------------------------------
def parse_port_maps(unit: str, table, file: Path, line_of) -> dict[str, Port]:
    """The ``[units.NAME.ports.PORT]`` tables of one unit.

    ``line_of(*keys)`` gives the line of a key path in the scenario."""

    def err(msg: str, *keys: str) -> InputError:
        return InputError(f"units.{unit}.ports{'.' if keys else ''}{'.'.join(keys)}: {msg}", file=str(file),
                          line=line_of("units", unit, "ports", *keys) or line_of("units", unit))

    if not isinstance(table, dict):
        raise err("must be a table of ports, e.g. [units.NAME.ports.shaft_in]")
    ports: dict[str, Port] = {}
    for pname, entries in table.items():
        if not isinstance(entries, dict) or not entries:
            raise err("must be a table role = \"variable\" (roles: angle, speed, torque for a shaft; "
                      "voltage, current for a coil)", pname)
        kinds = {k for k, roles in PORT_ROLES.items() if set(entries) <= set(roles)}
        if not kinds:
            allowed = sorted({r for roles in PORT_ROLES.values() for r in roles})
            bad = next((r for r in entries if r not in allowed), None) or sorted(entries)[0]
            close = difflib.get_close_matches(str(bad), allowed, n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            raise err(f"role {bad!r} does not fit a shaft (angle, speed, torque) or a coil (voltage, current) "
                      f"port{hint}", pname, str(bad))
        kind = kinds.pop()
        for need in (FLOW[kind], EFFORT[kind]):
            if need not in entries:
                raise err(f"a {kind} port needs its {need} variable", pname)
        variables = []
        for role in PORT_ROLES[kind]:
            if role in entries:
                pv = _port_variable(entries[role], lambda m, r=role, q=pname: err(m, q, r))
                # the energy ledger multiplies flow and effort as the units publish them: SI only
                if pv.factor != 1.0 and role not in POSITION.values():
                    raise err(f"a factor is supported on the angle only (the bond's energy needs its {role} "
                              "in SI units)", pname, role)
                variables.append((role, pv))
        ports[pname] = Port(unit, pname, kind, tuple(variables), line_of("units", unit, "ports", pname))
    return ports


def _port_variable(value, err) -> PortVariable:
    if isinstance(value, str) and value:
        return PortVariable(value)
    if isinstance(value, dict) and set(value) <= {"variable", "factor"} and isinstance(value.get("variable"), str):
        f = value.get("factor", 1.0)
        if isinstance(f, bool) or not isinstance(f, int | float) or not math.isfinite(f) or f == 0:
            raise err(f"factor must be a finite non-zero number (FMU value per SI unit), got {f!r}")
        return PortVariable(value["variable"], float(f))
    raise err(f"must be \"variable\" or {{ variable = \"name\", factor = F }}, got {value!r}")


def unit_ports(unit: str, declared: dict[str, Port]) -> dict[str, Port]:
    """Every port of a unit: the naming convention, overridden by its port map."""
    ports = {name: Port(unit, name, kind, tuple((r, PortVariable(v)) for r, v in roles.items()), declared=False)
             for name, (kind, roles) in CONVENTION.items()}
    ports.update(declared)
    return ports


def port_of(ports: dict[str, Port], variable: str) -> tuple[Port, str] | None:
    """The port (and role) a variable belongs to, declared ports first."""
    for p in sorted(ports.values(), key=lambda p: not p.declared):
        role = p.role_of(variable)
        if role is not None:
            return p, role
    return None


# --- connections --------------------------------------------------------------------------------
def classify(c, ports: dict[str, dict[str, Port]]):
    """Connection ``c`` with its direction and kind from the ports it joins.

    Into a port's effort input (torque, coil current): backward.  Everything else forward; the
    kind comes from the port role of either end, else it is a plain signal."""
    dst = port_of(ports.get(c.dst_unit, {}), c.dst_var)
    src = port_of(ports.get(c.src_unit, {}), c.src_var)
    role = dst or src
    if role is None:
        return dataclasses.replace(c, direction=Direction.FORWARD, kind=Kind.SIGNAL)
    port, r = role
    backward = dst is not None and r == EFFORT[port.kind]
    return dataclasses.replace(c, direction=Direction.BACKWARD if backward else Direction.FORWARD,
                               kind=PORT_ROLES[port.kind][r])


def parse_bond(b, line: int | None, units, file: Path) -> tuple[tuple[str, str], tuple[str, str], str]:
    """A ``[[bonds]]`` table: ``((up unit, up port or ''), (down unit, down port or ''), kind)``.

    ``from`` / ``to`` name a unit (its ports by the bond kind: ``shaft_out`` -> ``shaft_in``,
    ``coil1``/``coil2`` -> ``coil1``/``coil2``) or, for a shaft, ``unit.port``."""
    if not isinstance(b, dict):
        raise InputError("each bond must be a table", file=str(file), line=line)
    for k in b:
        if k not in BOND_KEYS:
            raise InputError(f"unknown key {k!r} in a bond (allowed: {', '.join(sorted(BOND_KEYS))})",
                             file=str(file), line=line)
    kind = b.get("kind", "shaft")
    if not isinstance(kind, str) or kind not in BOND_KINDS:
        raise InputError(f"bond kind {kind!r} unknown; choose from {', '.join(BOND_KINDS)}", file=str(file), line=line)
    ends = []
    for key in ("from", "to"):
        ref = b.get(key)
        if not isinstance(ref, str):
            raise InputError(f"a bond needs {key} = \"unit name\", got {ref!r}", file=str(file), line=line)
        unit, _, port = ref.partition(".")
        if unit not in units:
            close = difflib.get_close_matches(unit, units, n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            raise InputError(f"bond names unknown unit {unit!r}{hint}", file=str(file), line=line)
        if port and kind != "shaft":
            raise InputError(f"bond {key} = {ref!r}: only a shaft bond names its port (kind {kind!r} joins "
                             "coil1 and coil2)", file=str(file), line=line)
        ends.append((unit, port))
    return ends[0], ends[1], kind


def expand_bond(up: tuple[str, str], down: tuple[str, str], kind: str, ports: dict[str, dict[str, Port]],
                line: int | None, file: Path, connection) -> list:
    """The connections of one ``[[bonds]]`` entry (``connection``: the Connection class).

    Forward connections first (angle, speed; voltages), then backward ones (torque; currents),
    as they were always written.  A port variable with a ``factor`` gets the transformation that
    converts between the two ends (``factor_down / factor_up`` on a forward connection)."""
    fwd, back = [], []
    for up_name, down_name in BOND_KINDS[kind]:
        up_port = _bond_port(ports, up[0], up[1] or up_name, kind, line, file)
        down_port = _bond_port(ports, down[0], down[1] or down_name, kind, line, file)
        name = bond_name(BOND_KIND[up_port.kind], up[0], down[0], up_port.name)
        for role in PORT_ROLES[up_port.kind]:
            a, b = up_port.get(role), down_port.get(role)
            if a is None or b is None:  # only the angle is optional (parse_port_maps requires the others)
                continue  # a port without an angle: the bond carries speed and torque only
            if role == EFFORT[up_port.kind]:
                back.append(connection(down[0], b.name, up[0], a.name, a.factor / b.factor, 0.0, line,
                                       Direction.BACKWARD, PORT_ROLES[up_port.kind][role], name))
            else:
                fwd.append(connection(up[0], a.name, down[0], b.name, b.factor / a.factor, 0.0, line,
                                      Direction.FORWARD, PORT_ROLES[up_port.kind][role], name))
    return fwd + back


def _bond_port(ports, unit: str, name: str, kind: str, line, file: Path) -> Port:
    p = ports.get(unit, {}).get(name)
    want = "coil" if kind == "coils" else "shaft"
    if p is None or p.kind != want:
        have = ", ".join(sorted(n for n, q in ports.get(unit, {}).items() if q.kind == want)) or "none"
        raise InputError(f"bond: unit {unit!r} has no {want} port {name!r} (its {want} ports: {have}); declare its "
                         f"port map [units.{unit}.ports.{name}]", file=str(file), line=line)
    return p


def bond_name(kind: str, up: str, down: str, up_port: str) -> str:
    """``motor-hd`` (mechanical), ``sade-motor.coil1`` (electrical: one bond per coil)."""
    return f"{up}-{down}" if kind == "mechanical" else f"{up}-{down}.{up_port}"


def find_bonds(connections, ports: dict[str, dict[str, Port]]) -> list[Bond]:
    """The bonds the connections form, in the order of their flow connections.

    A bond: a connection from a port's flow output to another port's flow input (same kind)
    with the connection back from the second port's effort output to the first one's effort
    input.  Declared bonds and bonds written connection by connection are found alike."""
    by_dst = {(c.dst_unit, c.dst_var): c for c in connections}
    bonds: list[Bond] = []
    for c in connections:
        src = port_of(ports.get(c.src_unit, {}), c.src_var)
        dst = port_of(ports.get(c.dst_unit, {}), c.dst_var)
        if src is None or dst is None:
            continue
        (up, r_up), (down, r_down) = src, dst
        if up.kind != down.kind or r_up != FLOW[up.kind] or r_down != FLOW[down.kind]:
            continue
        back = by_dst.get((c.src_unit, up.effort.name))
        if back is None or back.src_unit != c.dst_unit or back.src_var != down.effort.name:
            continue
        kind = BOND_KIND[up.kind]
        pos = up.get(POSITION[up.kind]) if up.kind in POSITION else None
        # the monitor integrates torque over the angle change in rad: an angle in other units is not used
        position = pos.name if pos is not None and pos.factor == 1.0 else None
        bonds.append(Bond(c.bond or bond_name(kind, c.src_unit, c.dst_unit, up.name), kind, c.src_unit, c.dst_unit,
                          c.src_var, c.dst_var, down.effort.name, up.effort.name, position, up.name, down.name,
                          c.line))
    return bonds


def lost_bond(connections, ports: dict[str, dict[str, Port]], bonds: list[Bond]):
    """``(flow connection, effort connection, port)`` of two units coupled through a port without
    a bond (the other unit declares no matching port), or None.

    Such a pair is a power bond the energy ledger and ECCO would silently miss."""
    in_bond = {(b.up, b.up_effort) for b in bonds}
    for c in connections:
        if c.direction != Direction.BACKWARD or (c.dst_unit, c.dst_var) in in_bond:
            continue
        hit = port_of(ports.get(c.dst_unit, {}), c.dst_var)
        if hit is None:
            continue
        port = hit[0]
        flow = next((f for f in connections if f.src_unit == c.dst_unit and f.src_var == port.flow.name
                     and f.dst_unit == c.src_unit), None)
        if flow is not None:
            return flow, c, port
    return None


# --- carrying ports and bonds through formats that have no such concept (SSP) --------------------
def declared_ports(ports: dict[str, dict[str, Port]]) -> dict[str, dict[str, dict]]:
    """The port maps of a scenario as plain data (``unit -> port -> role -> variable``)."""
    return {u: {p.name: p.describe() for p in ps.values() if p.declared} for u, ps in ports.items()
            if any(p.declared for p in ps.values())}


def bond_declarations(connections, ports: dict[str, dict[str, Port]]) -> list[dict]:
    """The bonds the connections form, as plain data (name, kind, ``unit.port`` ends)."""
    return [{"name": b.name, "kind": b.kind, "from": f"{b.up}.{b.up_port}", "to": f"{b.down}.{b.down_port}"}
            for b in find_bonds(connections, ports)]


def attach_bonds(connections, ports: dict[str, dict[str, Port]], declared: list[dict], file: str) -> list:
    """Mark the connections of each ``declared`` bond (:func:`bond_declarations`) as that bond's.

    A declared bond the connections do not form is an :class:`InputError` naming it."""
    found = {b.name: b for b in find_bonds(connections, ports)}
    member: dict[tuple[str, str, str, str], str] = {}
    for d in declared:
        if not isinstance(d, dict):
            raise InputError(f"a bond declaration must be a table (name, kind, from, to), got {d!r}", file=file)
        b = found.get(d.get("name"))
        if b is None or f"{b.up}.{b.up_port}" != d.get("from") or f"{b.down}.{b.down_port}" != d.get("to"):
            raise InputError(f"bond {d.get('name')!r} ({d.get('from')} -> {d.get('to')}) is declared but its "
                             "connections do not form it", file=file)
        up, down = ports[b.up][b.up_port], ports[b.down][b.down_port]
        for role, pv in up.variables:
            other = down.get(role)
            if other is not None:
                member[(b.up, pv.name, b.down, other.name)] = b.name
                member[(b.down, other.name, b.up, pv.name)] = b.name
    return [dataclasses.replace(c, bond=member[k]) if (k := (c.src_unit, c.src_var, c.dst_unit, c.dst_var)) in member
            else c for c in connections]
