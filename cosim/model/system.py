"""System graph: units and connections of a scenario, checked before anything runs.

Checks (each an :class:`InputError` naming the file, line, unit and variable):
connections join an output to an input of the same type; units match, or the connection
declares a linear transformation (``factor``/``offset``); every input is connected or has
a start value; parameters exist and are parameters.  From the model descriptions' output
dependencies it finds direct feed-through, orders the feed-through graph, reports
algebraic loops, derives a Gauss-Seidel order from the connections' declared directions, and
builds the power bonds of docs/architecture.md section 3 from the declared ports
(:mod:`cosim.model.ports`): a bond whose port a unit lacks, or two units coupled through a port
without a bond, is refused naming the unit and the missing port.
"""

from __future__ import annotations

import dataclasses
import difflib
from pathlib import Path

from cosim.errors import InputError
from cosim.fmi.archive import SharedExtraction, file_sha256
from cosim.fmi.unit import Unit
from cosim.model.ports import (
    CONVENTION,
    EFFORT,
    FLOW,
    Bond,
    Direction,
    Port,
    classify,
    find_bonds,
    lost_bond,
    unit_ports,
)
from cosim.model.scenario import Scenario

__all__ = ["Bond", "System", "scenario_dir"]


class System:
    """Units (not yet instantiated) and checked connections of a scenario."""

    def __init__(self, scenario: Scenario):
        self.scenario = scenario
        self.file = str(scenario.path)
        self.units: dict[str, Unit] = {}
        shared = SharedExtraction()  # an FMU used by several units is extracted once per run
        for name, spec in scenario.units.items():
            if not spec.fmu.is_file():
                raise InputError(f"units.{name}: FMU {spec.fmu} not found"
                                 + (" (run `python build_fmus.py` first)" if "build" in spec.fmu.parts else ""),
                                 file=self.file, line=scenario.line_of("units", name, "fmu"))
            if spec.sha256 and (digest := file_sha256(spec.fmu)) != spec.sha256:
                raise InputError(f"units.{name}: FMU {spec.fmu} has SHA-256 {digest}, not the pinned {spec.sha256}: "
                                 "refused (an FMU runs code; pin the new file's hash if it is meant)",
                                 file=self.file, line=scenario.line_of("units", name, "sha256"))
            try:
                self.units[name] = unit = Unit(name, spec.fmu, extract=shared.extract)
                unit.release = shared.release
            except InputError as exc:
                raise InputError(f"units.{name}: {exc}", file=self.file,
                                 line=scenario.line_of("units", name, "fmu")) from None
        # a scenario from SSP or one built in code may carry no port table: the naming convention
        self.ports = {n: scenario.ports.get(n) or unit_ports(n, {}) for n in self.units}
        # connections of declared bonds carry their direction; any other is classified by its ports
        self.connections = [c if c.bond else classify(c, self.ports) for c in scenario.connections]
        self._check_parameters()
        self._check_ports()
        self._check_bond_ports()
        self._check_connections()
        self._check_inputs()
        self._check_record()
        self.feedthrough = self._feedthrough_graph()
        self.loops = self._algebraic_loops()
        if self.loops:
            cycle = " -> ".join(self.loops[0] + [self.loops[0][0]])
            raise InputError(f"algebraic loop through direct feed-through: {cycle}; the master refuses an "
                             "algebraic loop under every algorithm (the iterative one as well): break it with a "
                             "unit that has no direct feed-through on one of these connections", file=self.file)
        self.topo_order = self._topological_order()
        self.order = self._order()
        self.bonds = self._bonds()

    # --- checks ------------------------------------------------------------------------
    def _var(self, unit: str, var: str, line: int | None):
        u = self.units[unit]
        if var not in u.variables:
            close = difflib.get_close_matches(var, u.variables, n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            raise InputError(f"unit {unit!r} has no variable {var!r}{hint}", file=self.file, line=line)
        return u.variables[var]

    def _check_parameters(self) -> None:
        for name, spec in self.scenario.units.items():
            for p, value in spec.parameters.items():
                line = self.scenario.line_of("units", name, "parameters", p) or spec.line
                v = self._var(name, p, line)
                if v.causality not in ("parameter", "input") and v.variability not in ("tunable", "fixed"):
                    raise InputError(f"units.{name}.{p} is {_a(v.causality)} variable, not a parameter",
                                     file=self.file, line=line)
                if v.type == "Real" and (isinstance(value, bool) or not isinstance(value, int | float)):
                    raise InputError(f"units.{name}.{p} is Real, got {value!r}", file=self.file, line=line)
                if v.type == "Integer" and (isinstance(value, bool) or not isinstance(value, int | float)
                                            or not float(value).is_integer()):
                    raise InputError(f"units.{name}.{p} is Integer, got {value!r}", file=self.file, line=line)
                if v.type == "String" and not isinstance(value, str):
                    raise InputError(f"units.{name}.{p} is String, got {value!r}", file=self.file, line=line)
                if v.type == "Boolean" and not isinstance(value, bool):
                    raise InputError(f"units.{name}.{p} is Boolean, got {value!r}", file=self.file, line=line)
                if why := v.out_of_range(value):
                    unit = f" {v.unit}" if v.unit else ""
                    raise InputError(f"units.{name}.{p}: {why}{unit} ({self.units[name].path.name})",
                                     file=self.file, line=line)

    def _check_connections(self) -> None:
        for c in self.connections:
            src = self._var(c.src_unit, c.src_var, c.line)
            dst = self._var(c.dst_unit, c.dst_var, c.line)
            if src.causality != "output":
                raise InputError(f"connection {c.label}: {c.src_unit}.{c.src_var} is {_a(src.causality)}, "
                                 "not an output", file=self.file, line=c.line)
            if dst.causality != "input":
                raise InputError(f"connection {c.label}: {c.dst_unit}.{c.dst_var} is {_a(dst.causality)}, "
                                 "not an input", file=self.file, line=c.line)
            if src.type != dst.type:
                raise InputError(f"connection {c.label}: type mismatch {src.type} -> {dst.type}",
                                 file=self.file, line=c.line)
            if src.type != "Real":
                raise InputError(f"connection {c.label}: only Real connections are supported",
                                 file=self.file, line=c.line)
            identity = c.factor == 1.0 and c.offset == 0.0
            if (src.unit or "") != (dst.unit or "") and identity:
                raise InputError(f"connection {c.label}: unit mismatch {src.unit or 'none'!r} -> "
                                 f"{dst.unit or 'none'!r}; declare factor/offset to convert",
                                 file=self.file, line=c.line)

    def _check_inputs(self) -> None:
        connected = {(c.dst_unit, c.dst_var) for c in self.connections}
        for name, u in self.units.items():
            for v in u.variables.values():
                if v.causality == "input" and (name, v.name) not in connected and v.start is None \
                        and v.name not in self.scenario.units[name].parameters:
                    raise InputError(f"input {name}.{v.name} is not connected and has no start value",
                                     file=self.file, line=self.scenario.units[name].line)

    def _check_record(self) -> None:
        """Every recorded variable exists and is a Real output (what the master records)."""
        line = self.scenario.line_of("record", "variables")
        for ref in self.scenario.record or []:
            unit, _, var = ref.partition(".")
            v = self._var(unit, var, line)
            if v.causality != "output" or v.type != "Real":
                raise InputError(f"record.variables: {ref!r} is {_a(v.causality)} {v.type} variable; only Real "
                                 "outputs can be recorded", file=self.file, line=line)

    # --- graph -------------------------------------------------------------------------
    def _feedthrough_graph(self) -> dict[str, set[str]]:
        """Unit -> units that must be refreshed after it (an input with direct feed-through)."""
        graph: dict[str, set[str]] = {n: set() for n in self.units}
        for c in self.connections:
            deps = self.units[c.dst_unit].dependencies
            if any(d is None or c.dst_var in d for d in deps.values()):
                graph[c.src_unit].add(c.dst_unit)
        return graph

    def feedthrough_units(self) -> set[str]:
        """Units whose outputs depend directly on at least one connected input."""
        out = set()
        for c in self.connections:
            deps = self.units[c.dst_unit].dependencies
            if any(d is None or c.dst_var in d for d in deps.values()):
                out.add(c.dst_unit)
        return out

    def _algebraic_loops(self) -> list[list[str]]:
        """Cycles of the feed-through graph (Tarjan's strongly connected components)."""
        index: dict[str, int] = {}
        low: dict[str, int] = {}
        stack: list[str] = []
        on: set[str] = set()
        loops: list[list[str]] = []
        counter = [0]

        def strong(v: str) -> None:
            index[v] = low[v] = counter[0]
            counter[0] += 1
            stack.append(v)
            on.add(v)
            for w in self.feedthrough[v]:
                if w not in index:
                    strong(w)
                    low[v] = min(low[v], low[w])
                elif w in on:
                    low[v] = min(low[v], index[w])
            if low[v] == index[v]:
                comp = []
                while True:
                    w = stack.pop()
                    on.discard(w)
                    comp.append(w)
                    if w == v:
                        break
                if len(comp) > 1 or v in self.feedthrough[v]:
                    loops.append(comp[::-1])

        for v in self.units:
            if v not in index:
                strong(v)
        return loops

    def _topological_order(self) -> list[str]:
        """Units ordered so that feed-through sources come before their consumers."""
        indeg = {n: 0 for n in self.units}
        for dsts in self.feedthrough.values():
            for d in dsts:
                indeg[d] += 1
        ready = [n for n in self.units if indeg[n] == 0]
        out: list[str] = []
        while ready:
            n = ready.pop(0)
            out.append(n)
            for d in sorted(self.feedthrough[n], key=list(self.units).index):
                indeg[d] -= 1
                if indeg[d] == 0:
                    ready.append(d)
        return out

    def _order(self) -> list[str]:
        """Gauss-Seidel order: the scenario's, else upstream first along the forward ports."""
        exp = self.scenario.experiment
        if exp.order:
            missing = [u for u in self.units if u not in exp.order]
            if missing:
                raise InputError(f"experiment.order misses units {missing}", file=self.file,
                                 line=self.scenario.line_of("experiment", "order"))
            return list(exp.order)
        # forward edges: connections that carry states (not torques/currents) downstream, by the
        # direction each connection declares (cosim.model.ports.classify)
        fwd: dict[str, set[str]] = {n: set() for n in self.units}
        for c in self.connections:
            if c.direction != Direction.BACKWARD:
                fwd[c.src_unit].add(c.dst_unit)
        order: list[str] = []
        indeg = {n: 0 for n in self.units}
        for s, ds in fwd.items():
            for d in ds:
                if d != s:
                    indeg[d] += 1
        names = list(self.units)
        ready = [n for n in names if indeg[n] == 0]
        while ready:
            n = ready.pop(0)
            order.append(n)
            for d in sorted(fwd[n], key=names.index):
                indeg[d] -= 1
                if indeg[d] == 0:
                    ready.append(d)
        order += [n for n in names if n not in order]  # cycles of forward edges: declaration order
        return order

    # --- ports and bonds -----------------------------------------------------------------
    def _check_ports(self) -> None:
        """Every variable of a port map exists, with the causality a port end needs."""
        for name, ports in self.ports.items():
            for p in ports.values():
                if not p.declared:
                    continue
                for role, pv in p.variables:
                    if pv.name not in self.units[name].variables:
                        close = difflib.get_close_matches(pv.name, self.units[name].variables, n=1)
                        hint = f" (did you mean {close[0]!r}?)" if close else ""
                        raise InputError(f"units.{name}.ports.{p.name}.{role}: unit {name!r} has no variable "
                                         f"{pv.name!r}{hint}", file=self.file, line=p.line)
                    v = self.units[name].variables[pv.name]
                    if v.causality not in ("input", "output"):
                        raise InputError(f"units.{name}.ports.{p.name}.{role}: {name}.{pv.name} is "
                                         f"{_a(v.causality)} variable; a port joins inputs and outputs",
                                         file=self.file, line=p.line)

    def _check_bond_ports(self) -> None:
        """A declared bond whose unit lacks a variable of the port: the unit and the missing port."""
        for c in self.connections:
            if c.bond is None:
                continue
            for unit, var in ((c.src_unit, c.src_var), (c.dst_unit, c.dst_var)):
                if var in self.units[unit].variables:
                    continue
                port = next((p for p in self.ports[unit].values() if p.role_of(var)), None)
                pname = port.name if port is not None else "?"
                role = port.role_of(var) if port is not None else "?"
                model = self.units[unit].md.modelName
                hint = "" if port is not None and port.declared else (
                    f"; its variables are not named after docs/architecture.md section 3: declare its port map "
                    f"[units.{unit}.ports.{pname}] with {', '.join(_roles(port))}")
                raise InputError(f"bond {c.bond}: unit {unit!r} (model {model}) has no port {pname!r}: no variable "
                                 f"{var!r} for its {role}{hint}", file=self.file, line=c.line)

    def _bonds(self) -> list[Bond]:
        """The bonds of the connections; two units coupled through a port without one are refused."""
        bonds = []
        # upstream first along the chain (the system's unit order), whatever the order of declaration;
        # the sort is stable, so a unit's bonds keep the order of their connections (coil1, coil2)
        pos = {n: i for i, n in enumerate(self.order)}
        for b in sorted(find_bonds(self.connections, self.ports), key=lambda b: pos[b.up]):
            pos = b.position
            if pos is not None:
                v = self.units[b.up].variables.get(pos)
                if v is None or v.causality != "output" or v.type != "Real":
                    pos = None  # a unit without a shaft angle output: the monitor uses speed * h
            bonds.append(dataclasses.replace(b, position=pos))
        lost = lost_bond(self.connections, self.ports, bonds)
        if lost is not None:
            flow, effort, port = lost
            other = effort.src_unit
            model = self.units[other].md.modelName
            want = "shaft_in" if port.kind == "shaft" else port.name
            raise InputError(
                f"units {port.unit!r} and {other!r} exchange {FLOW[port.kind]} ({flow.label}, line {flow.line}) "
                f"and {EFFORT[port.kind]} ({effort.label}) through port {port.unit}.{port.name} but form no power "
                f"bond: unit {other!r} (model {model}) has no {port.kind} port with {flow.dst_var!r} and "
                f"{effort.src_var!r}; declare its port map [units.{other}.ports.{want}] "
                f"({', '.join(_roles(port))}) and a [[bonds]] entry (docs/architecture.md section 3)",
                file=self.file, line=effort.line)
        return bonds

    def describe(self) -> dict:
        return {
            "units": {n: {"fmu": str(u.path), "guid": u.guid, "fmi_version": u.fmi_version,
                          "model": u.md.modelName, "version": u.md.version,
                          "generation_tool": u.md.generationTool} for n, u in self.units.items()},
            "order": self.order,
            "feedthrough": {n: sorted(d) for n, d in self.feedthrough.items() if d},
            "bonds": [b.name for b in self.bonds],
        }


def _a(word: str) -> str:
    """``word`` with its indefinite article ("an output", "a parameter")."""
    return f"{'an' if word[:1].lower() in 'aeiou' else 'a'} {word}"


def _roles(port: Port | None) -> list[str]:
    """``angle = "..."``-style hints: the roles a port of this kind needs."""
    kind = port.kind if port is not None else "shaft"
    example = next(roles for k, roles in CONVENTION.values() if k == kind)
    return [f'{r} = "..."' for r in example]


def scenario_dir(sc: Scenario) -> Path:
    return sc.path.parent
