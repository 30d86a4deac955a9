"""Scenario files (TOML, docs/architecture.md section 5): loading, validation, line-numbered errors.

A scenario is::

    [experiment]            start, stop, step, algorithm, order, extrapolation, ...
    [units.NAME]            fmu = "path.fmu", parameter_set = "file.toml", parameter_section = "motor"
    [units.NAME.parameters] name = value, ...
    [units.NAME.ports.PORT] angle, speed, torque | voltage, current = "variable" (port map, cosim.model.ports)
    [[bonds]]               from = "unit", to = "unit", kind = "shaft" | "coils"
    [[connections]]         from = "unit.output", to = "unit.input", factor = 1.0, offset = 0.0
    [record]                variables = ["unit.var", ...], decimation = 1
    [analysis]              channels, bands, window, requirement

Paths (``fmu``, ``parameter_set``, ``analysis.requirement``) are relative to the folder of the
scenario file (``load_scenario``: ``path.parent``), not to the current folder.  ``--set`` overrides:
:mod:`cosim.model.overrides`.  Every error is an :class:`InputError` naming the
file and the line, raised before any FMU is instantiated.
"""

from __future__ import annotations

import copy
import datetime
import difflib
import math
import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

from cosim.errors import InputError
from cosim.model.files import read_text_bounded
from cosim.model.ports import Direction, Kind, Port, classify, expand_bond, parse_bond, parse_port_maps, unit_ports
from cosim.model.steady_start import INITIAL_STATES, apply_initial_state, derived_settle_time
from cosim.model.workdir import TemporaryFolders

ALGORITHMS = ("jacobi", "gauss-seidel", "iterative", "ecco")
EXTRAPOLATIONS = ("zoh", "linear")

EXPERIMENT_KEYS = {
    "start": float, "stop": float, "step": float, "algorithm": str, "order": list,
    "extrapolation": str, "rates": dict, "tolerance": float, "max_iterations": int,
    "coupling_theta": float, "ecco_tolerance": float, "ecco_abs_tolerance": float, "ecco_min_step": float,
    "ecco_max_step": float,
    "ecco_safety": float, "progress": bool, "description": str, "initial_state": str,
    "real_time": float,
}
UNIT_KEYS = {"fmu", "sha256", "parameters", "parameter_set", "parameter_section", "ports", "description"}
CONNECTION_KEYS = {"from", "to", "factor", "offset", "description"}
RECORD_KEYS = {"variables", "decimation"}
ANALYSIS_KEYS = {"bands", "requirement", "settle_time", "channels", "window", "description"}
MAX_STEPS = 10**10  # macro steps of one run (beyond: a typo in step or stop)
MAX_FILE_BYTES = 16 * 1024 * 1024
TOP_KEYS = {"experiment", "units", "connections", "bonds", "record", "analysis", "title", "description",
            "metadata"}
@dataclass
class UnitSpec:
    name: str
    fmu: Path
    parameters: dict = field(default_factory=dict)
    line: int | None = None
    sha256: str | None = None  # the FMU file's pinned SHA-256 (hex): a run refuses any other file


@dataclass
class Connection:
    """``dst = factor * src + offset``, with its direction and kind (cosim.model.ports).

    ``bond``: the name of the declared bond it belongs to (a ``[[bonds]]`` entry), else None."""

    src_unit: str
    src_var: str
    dst_unit: str
    dst_var: str
    factor: float = 1.0
    offset: float = 0.0
    line: int | None = None
    direction: Direction = Direction.FORWARD
    kind: Kind = Kind.SIGNAL
    bond: str | None = None

    @property
    def label(self) -> str:
        return f"{self.src_unit}.{self.src_var} -> {self.dst_unit}.{self.dst_var}"


@dataclass
class Experiment:
    start: float = 0.0
    stop: float = 1.0
    step: float = 1.0e-4
    algorithm: str = "gauss-seidel"
    order: list[str] | None = None
    extrapolation: str = "zoh"
    rates: dict[str, int] = field(default_factory=dict)
    tolerance: float = 1.0e-6
    max_iterations: int = 50
    coupling_theta: float = 1.0
    ecco_tolerance: float = 1.0e-3
    ecco_abs_tolerance: float = 1.0e-10
    ecco_min_step: float = 1.0e-6
    ecco_max_step: float = 1.0e-3
    ecco_safety: float = 0.9
    progress: bool = True
    initial_state: str = "rest"  # "steady": units start in equilibrium at the commanded speed (steady_start.py)
    real_time: float = 0.0  # real-time factor (simulated s per wall s); 0: as fast as possible (observers/real_time.py)


@dataclass
class Scenario:
    path: Path
    experiment: Experiment
    units: dict[str, UnitSpec]
    connections: list[Connection]
    record: list[str] | None
    decimation: int
    analysis: dict
    raw: dict
    text: str
    ports: dict[str, dict[str, Port]] = field(default_factory=dict)  # unit -> port name -> Port
    derived: set[tuple[str, str]] = field(default_factory=set)  # (unit, parameter) set by the steady start
    temporary: TemporaryFolders | None = None  # folders it owns (an SSP's extraction): removed by close()
    overrides: dict[str, dict] = field(default_factory=dict)  # key -> what apply_overrides applied (the record)
    settle_source: str = "default"  # where analysis.settle_time comes from: scenario, --set, derived, default

    def line_of(self, *keys: str) -> int | None:
        return find_line(self.text, *keys)

    def copy(self) -> Scenario:
        return copy.deepcopy(self)  # a copy shares (keeps alive) the temporary folders

    def close(self) -> None:
        """Remove the temporary folders the scenario owns (idempotent; nothing for a TOML scenario)."""
        if self.temporary is not None:
            self.temporary.cleanup()

    def __enter__(self) -> Scenario:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def find_line(text: str, *keys: str) -> int | None:
    """Best-effort line number (1-based) of a table/key path in TOML ``text``.

    ``find_line(text, "units", "motor", "parameters", "inductance")`` finds the line that
    sets ``inductance`` inside ``[units.motor.parameters]`` (or a dotted/inline form).
    """
    lines = text.splitlines()
    header = None
    # the deepest table header that is a prefix of the key path
    for depth in range(len(keys), 0, -1):
        name = ".".join(keys[:depth])
        pat = re.compile(r"^\s*\[\[?\s*" + re.escape(name) + r"\s*\]\]?\s*(#.*)?$")
        for i, ln in enumerate(lines):
            if pat.match(ln):
                header = (i, depth)
                break
        if header:
            break
    if header is None:
        start, rest = 0, keys
    else:
        start, rest = header[0], keys[header[1]:]
        if not rest:
            return start + 1
    key = rest[-1] if rest else None
    if key is None:
        return None
    pat = re.compile(r"^\s*(?:[\w.\"-]+\.)?\"?" + re.escape(key) + r"\"?\s*=")
    for i in range(start, len(lines)):
        if i > start and header is not None and re.match(r"^\s*\[", lines[i]):
            break
        if pat.match(lines[i]) or re.search(r"[{,]\s*" + re.escape(key) + r"\s*=", lines[i]):
            return i + 1
    return header[0] + 1 if header else None


def _read_toml(path: Path) -> tuple[dict, str]:
    try:
        text = read_text_bounded(path, "file", MAX_FILE_BYTES)  # counted as read: /dev/zero is refused
    except ValueError as exc:  # a path with a NUL byte
        raise InputError(f"cannot read: {' '.join(str(exc).split())}", file=str(path)) from None
    try:
        return tomllib.loads(text), text
    except tomllib.TOMLDecodeError as exc:
        m = re.search(r"line (\d+)", str(exc))
        raise InputError(f"TOML syntax error: {exc}", file=str(path),
                         line=int(m.group(1)) if m else None) from None
    except RecursionError:
        raise InputError("TOML nesting too deep", file=str(path)) from None


def _unknown(keys, allowed, where: str, path: Path, text: str, *prefix: str) -> None:
    for k in keys:
        if k not in allowed:
            close = difflib.get_close_matches(k, allowed, n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            raise InputError(f"unknown key {k!r} in {where}{hint}", file=str(path),
                             line=find_line(text, *prefix, k))


def _number(value, key: str, path: Path, text: str, *prefix: str, kind=float):
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise InputError(f"{'.'.join(prefix + (key,))} must be a number, got {value!r}",
                         file=str(path), line=find_line(text, *prefix, key))
    if isinstance(value, float) and not math.isfinite(value):
        raise InputError(f"{'.'.join(prefix + (key,))} must be a finite number, got {value!r}",
                         file=str(path), line=find_line(text, *prefix, key))
    if kind is int and not float(value).is_integer():
        raise InputError(f"{'.'.join(prefix + (key,))} must be an integer, got {value!r}",
                         file=str(path), line=find_line(text, *prefix, key))
    return kind(value)


def _split_ref(ref, key: str, path: Path, text: str, line: int | None) -> tuple[str, str]:
    if not isinstance(ref, str) or "." not in ref:
        raise InputError(f"connection {key!r} must be 'unit.variable', got {ref!r}", file=str(path),
                         line=line)
    unit, var = ref.split(".", 1)
    return unit, var


def check_value(value, where: str, path: Path, line: int | None) -> None:
    """A parameter value: a finite number, a string or a boolean."""
    if isinstance(value, dict | list | datetime.date | datetime.time):
        raise InputError(f"{where} must be a number, string or boolean, got {value!r}", file=str(path), line=line)
    if isinstance(value, float) and not math.isfinite(value):
        raise InputError(f"{where} must be a finite number, got {value!r}", file=str(path), line=line)
    if isinstance(value, str) and "\x00" in value:
        raise InputError(f"{where} contains a NUL character", file=str(path), line=line)


def load_parameter_set(path: Path, section: str | None, where: str) -> dict:
    data, text = _read_toml(path)
    if section:
        if section not in data or not isinstance(data[section], dict):
            raise InputError(f"{where}: parameter set has no section [{section}]", file=str(path))
        data = data[section]
        prefix: tuple[str, ...] = (section,)
    else:
        prefix = ()
    out = {}
    for k, v in data.items():
        if isinstance(v, dict):
            continue
        check_value(v, f"{where}: parameter {k!r}", path, find_line(text, *prefix, k))
        out[k] = v
    return out


def _path(base: Path, value, where: str, path: Path, line: int | None) -> Path:
    """``base / value`` resolved, for a path written in a TOML file."""
    if not isinstance(value, str) or not value.strip():
        raise InputError(f"{where} must be a file path (string), got {value!r}", file=str(path), line=line)
    if "\x00" in value:
        raise InputError(f"{where} contains a NUL character", file=str(path), line=line)
    try:
        return (base / value).resolve()
    except (OSError, ValueError, RuntimeError) as exc:
        raise InputError(f"{where}: bad path {value!r}: {exc}", file=str(path), line=line) from None


STEP_GRID_TOLERANCE = 1.0e-6  # steps: (stop - start) / step may differ from a whole number by rounding only


def on_step_grid(start: float, stop: float, step: float) -> float:
    """The stop time (s) a run from ``start`` with steps of ``step`` really reaches for ``stop``: the
    nearest whole number of steps (what the engine runs).  For callers that derive a stop time from a
    record's length (correlation, test bench), so that :func:`check_experiment` accepts it."""
    return start + round((stop - start) / step) * step


def check_experiment(exp: Experiment, path: Path, text: str = "", origin: str = "") -> None:
    """Values of the experiment, after the file and again after overrides (``origin`` says which)."""
    src = f" ({origin})" if origin else ""

    def err(msg: str, key: str, *sub: str):
        return InputError(msg + src, file=str(path), line=find_line(text, "experiment", key, *sub) if text else None)

    for k, kind in EXPERIMENT_KEYS.items():
        v = getattr(exp, k, None)
        if kind in (float, int) and (isinstance(v, bool) or not isinstance(v, int | float)
                                     or not math.isfinite(v)):
            raise err(f"experiment.{k} must be a finite number, got {v!r}", k)
    if not isinstance(exp.algorithm, str) or exp.algorithm not in ALGORITHMS:
        close = difflib.get_close_matches(str(exp.algorithm), ALGORITHMS, n=1)
        hint = f" (did you mean {close[0]!r}?)" if close else ""
        raise err(f"experiment.algorithm {exp.algorithm!r} unknown; choose from {', '.join(ALGORITHMS)}{hint}",
                  "algorithm")
    if not isinstance(exp.extrapolation, str) or exp.extrapolation not in EXTRAPOLATIONS:
        raise err(f"experiment.extrapolation {exp.extrapolation!r} unknown; choose from "
                  f"{', '.join(EXTRAPOLATIONS)}", "extrapolation")
    if not exp.step > 0:
        raise err(f"experiment.step must be positive, got {exp.step}", "step")
    if not exp.stop > exp.start:
        raise err(f"experiment.stop ({exp.stop}) must be after start ({exp.start})", "stop")
    n_steps = (exp.stop - exp.start) / exp.step
    if round(n_steps) < 1:
        raise err(f"experiment: stop - start ({exp.stop - exp.start:g} s) is shorter than one step "
                  f"({exp.step:g} s)", "step")
    if abs(n_steps - round(n_steps)) > STEP_GRID_TOLERANCE:
        lo = exp.start + math.floor(n_steps) * exp.step
        raise err(f"experiment: stop - start ({exp.stop - exp.start:.12g} s) is not a whole number of steps of "
                  f"{exp.step:g} s ({n_steps:.6f}); a run ends on a step: use stop = {lo:.12g} or "
                  f"{lo + exp.step:.12g} s", "stop")
    if not n_steps <= MAX_STEPS:
        raise err(f"experiment: {n_steps:.3g} steps from start to stop (limit {MAX_STEPS:.0e}); check step and stop",
                  "step")
    if not isinstance(exp.max_iterations, int) or exp.max_iterations < 1:
        raise err("experiment.max_iterations must be at least 1", "max_iterations")
    for key in ("tolerance", "ecco_tolerance", "ecco_min_step", "ecco_max_step"):
        if not getattr(exp, key) > 0:
            raise err(f"experiment.{key} must be positive, got {getattr(exp, key)}", key)
    if exp.ecco_abs_tolerance < 0:
        raise err(f"experiment.ecco_abs_tolerance must not be negative, got {exp.ecco_abs_tolerance}",
                  "ecco_abs_tolerance")
    if exp.ecco_max_step < exp.ecco_min_step:
        raise err(f"experiment.ecco_max_step ({exp.ecco_max_step}) is below ecco_min_step ({exp.ecco_min_step})",
                  "ecco_max_step")
    if not 0.0 < exp.ecco_safety <= 1.0:
        raise err(f"experiment.ecco_safety must be in (0, 1], got {exp.ecco_safety}", "ecco_safety")
    if not 0.0 <= exp.coupling_theta <= 1.0:
        raise err(f"experiment.coupling_theta must be in [0, 1], got {exp.coupling_theta}", "coupling_theta")
    if not isinstance(exp.progress, bool):
        raise err(f"experiment.progress must be true or false, got {exp.progress!r}", "progress")
    if exp.real_time < 0:
        raise err(f"experiment.real_time must be 0 (as fast as possible) or a positive real-time factor, "
                  f"got {exp.real_time}", "real_time")
    if exp.initial_state not in INITIAL_STATES:
        raise err(f"experiment.initial_state {exp.initial_state!r} unknown; choose from "
                  f"{', '.join(INITIAL_STATES)}", "initial_state")
    if exp.order is not None:
        seen = set()
        for u in exp.order:
            if u in seen:
                raise err(f"experiment.order names unit {u!r} twice", "order")
            seen.add(u)
    for u, m in exp.rates.items():
        if isinstance(m, bool) or not isinstance(m, int) or m < 1:
            raise err(f"experiment.rates.{u} must be a positive integer", "rates", u)


def check_analysis(analysis: dict, base: Path, path: Path, text: str) -> None:
    """The [analysis] table: known keys, bands, requirement file, settle time, channels."""
    _unknown(analysis, ANALYSIS_KEYS, "[analysis]", path, text, "analysis")

    def err(msg: str, key: str):
        return InputError(msg, file=str(path), line=find_line(text, "analysis", key))

    bands = analysis.get("bands")
    if bands is not None:
        ok = isinstance(bands, list) and all(
            isinstance(b, list) and len(b) == 2 and all(isinstance(x, int | float) and not isinstance(x, bool)
                                                        and math.isfinite(x) for x in b) and 0 <= b[0] < b[1]
            for b in bands)
        if not ok:
            raise err("analysis.bands must be a list of [f_lo, f_hi] pairs with 0 <= f_lo < f_hi (Hz)", "bands")
    settle = analysis.get("settle_time")
    if settle is not None and (isinstance(settle, bool) or not isinstance(settle, int | float)
                               or not math.isfinite(settle) or settle < 0):
        raise err(f"analysis.settle_time must be a number of seconds >= 0, got {settle!r}", "settle_time")
    channels = analysis.get("channels")
    if channels is not None and (not isinstance(channels, list) or not all(isinstance(c, str) for c in channels)):
        raise err("analysis.channels must be a list of recorded column names", "channels")
    req = analysis.get("requirement")
    if req is not None:
        from cosim.analysis.requirements import load_requirement

        load_requirement(_path(base, req, "analysis.requirement", path, find_line(text, "analysis", "requirement")))


def load_scenario(path: str | Path, overrides: dict[str, object] | None = None,
                  given: dict[str, str] | None = None) -> Scenario:
    """Read and validate a scenario TOML file (structure and values, not the FMUs), then apply
    ``overrides`` (``given``: the command-line text of each, for the record; cosim.model.overrides)."""
    path = Path(path)
    raw, text = _read_toml(path)
    base = path.parent
    _unknown(raw, TOP_KEYS, "the scenario", path, text)

    exp_raw = raw.get("experiment", {})
    if not isinstance(exp_raw, dict):
        raise InputError("[experiment] must be a table", file=str(path), line=find_line(text, "experiment"))
    _unknown(exp_raw, EXPERIMENT_KEYS, "[experiment]", path, text, "experiment")
    exp = Experiment()
    for k, v in exp_raw.items():
        kind = EXPERIMENT_KEYS[k]
        if kind in (float, int):
            setattr(exp, k, _number(v, k, path, text, "experiment", kind=kind))
        elif kind is str:
            if not isinstance(v, str):
                raise InputError(f"experiment.{k} must be a string", file=str(path),
                                 line=find_line(text, "experiment", k))
            setattr(exp, k, v)
        elif kind is list:
            if not isinstance(v, list) or not all(isinstance(x, str) for x in v):
                raise InputError(f"experiment.{k} must be a list of unit names", file=str(path),
                                 line=find_line(text, "experiment", k))
            exp.order = list(v)
        elif kind is dict:
            if not isinstance(v, dict):
                raise InputError(f"experiment.{k} must be a table unit = integer", file=str(path),
                                 line=find_line(text, "experiment", k))
            exp.rates = {u: _number(m, u, path, text, "experiment", "rates", kind=int)
                         for u, m in v.items()}
        elif kind is bool:
            if not isinstance(v, bool):
                raise InputError(f"experiment.{k} must be true or false, got {v!r}", file=str(path),
                                 line=find_line(text, "experiment", k))
            exp.progress = v
    check_experiment(exp, path, text)

    units_raw = raw.get("units")
    if not isinstance(units_raw, dict) or not units_raw:
        raise InputError("the scenario has no [units.NAME] table", file=str(path))
    units: dict[str, UnitSpec] = {}
    ports: dict[str, dict[str, Port]] = {}
    for name, u in units_raw.items():
        line = find_line(text, "units", name)
        if not isinstance(u, dict):
            raise InputError(f"units.{name} must be a table", file=str(path), line=line)
        if not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", name):
            raise InputError(f"unit name {name!r} must be an identifier", file=str(path), line=line)
        _unknown(u, UNIT_KEYS, f"[units.{name}]", path, text, "units", name)
        if "fmu" not in u or not isinstance(u["fmu"], str):
            raise InputError(f"units.{name} needs fmu = \"path/to/unit.fmu\"", file=str(path), line=line)
        fmu = _path(base, u["fmu"], f"units.{name}.fmu", path, find_line(text, "units", name, "fmu") or line)
        params: dict = {}
        if "parameter_set" in u:
            ps_line = find_line(text, "units", name, "parameter_set") or line
            ps = _path(base, u["parameter_set"], f"units.{name}.parameter_set", path, ps_line)
            section = u.get("parameter_section")
            if section is not None and not isinstance(section, str):
                raise InputError(f"units.{name}.parameter_section must be a string, got {section!r}",
                                 file=str(path), line=find_line(text, "units", name, "parameter_section") or line)
            params.update(load_parameter_set(ps, section, f"units.{name}"))
        elif "parameter_section" in u:
            raise InputError(f"units.{name}.parameter_section needs parameter_set", file=str(path),
                             line=find_line(text, "units", name, "parameter_section") or line)
        p = u.get("parameters", {})
        if not isinstance(p, dict):
            raise InputError(f"units.{name}.parameters must be a table", file=str(path),
                             line=find_line(text, "units", name, "parameters"))
        for k, v in p.items():
            check_value(v, f"units.{name}.parameters.{k}", path, find_line(text, "units", name, "parameters", k))
        params.update(p)
        pin = u.get("sha256")
        if pin is not None and not (isinstance(pin, str) and re.fullmatch(r"[0-9a-fA-F]{64}", pin)):
            raise InputError(f"units.{name}.sha256 must be the 64 hex digits of a SHA-256, got {pin!r}",
                             file=str(path), line=find_line(text, "units", name, "sha256") or line)
        units[name] = UnitSpec(name, fmu, params, line, pin.lower() if pin else None)
        declared = parse_port_maps(name, u["ports"], path, lambda *k: find_line(text, *k)) if "ports" in u else {}
        ports[name] = unit_ports(name, declared)

    conns: list[Connection] = []
    conns_raw = raw.get("connections", [])
    if not isinstance(conns_raw, list):
        raise InputError("connections must be an array of tables [[connections]]", file=str(path),
                         line=find_line(text, "connections"))
    conn_lines = [i + 1 for i, ln in enumerate(text.splitlines()) if re.match(r"^\s*\[\[\s*connections\s*\]\]", ln)]
    for i, c in enumerate(conns_raw):
        line = conn_lines[i] if i < len(conn_lines) else find_line(text, "connections")
        if not isinstance(c, dict):
            raise InputError("each connection must be a table", file=str(path), line=line)
        for k in c:
            if k not in CONNECTION_KEYS:
                raise InputError(f"unknown key {k!r} in a connection", file=str(path), line=line)
        if "from" not in c or "to" not in c:
            raise InputError("a connection needs 'from' and 'to'", file=str(path), line=line)
        su, sv = _split_ref(c["from"], "from", path, text, line)
        du, dv = _split_ref(c["to"], "to", path, text, line)
        for unit in (su, du):
            if unit not in units:
                close = difflib.get_close_matches(unit, units, n=1)
                hint = f" (did you mean {close[0]!r}?)" if close else ""
                raise InputError(f"connection names unknown unit {unit!r}{hint}", file=str(path), line=line)
        factor = c.get("factor", 1.0)
        offset = c.get("offset", 0.0)
        for k, v in (("factor", factor), ("offset", offset)):
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
                raise InputError(f"connection {k} must be a finite number, got {v!r}", file=str(path), line=line)
        conns.append(Connection(su, sv, du, dv, float(factor), float(offset), line))
    bonds_raw = raw.get("bonds", [])
    if not isinstance(bonds_raw, list):
        raise InputError("bonds must be an array of tables [[bonds]]", file=str(path),
                         line=find_line(text, "bonds"))
    bond_lines = [i + 1 for i, ln in enumerate(text.splitlines()) if re.match(r"^\s*\[\[\s*bonds\s*\]\]", ln)]
    conns = [classify(c, ports) for c in conns]
    for i, b in enumerate(bonds_raw):
        line = bond_lines[i] if i < len(bond_lines) else find_line(text, "bonds")
        up, down, kind = parse_bond(b, line, units, path)
        conns += expand_bond(up, down, kind, ports, line, path, Connection)
    seen: dict[tuple[str, str], Connection] = {}
    for c in conns:
        key = (c.dst_unit, c.dst_var)
        if key in seen:
            raise InputError(f"input {c.dst_unit}.{c.dst_var} is connected twice (lines "
                             f"{seen[key].line} and {c.line})", file=str(path), line=c.line)
        seen[key] = c

    rec = raw.get("record", {})
    if not isinstance(rec, dict):
        raise InputError("[record] must be a table", file=str(path), line=find_line(text, "record"))
    _unknown(rec, RECORD_KEYS, "[record]", path, text, "record")
    record = rec.get("variables")
    if record is not None:
        if not isinstance(record, list) or not all(isinstance(x, str) and "." in x for x in record):
            raise InputError("record.variables must be a list of 'unit.variable'", file=str(path),
                             line=find_line(text, "record", "variables"))
        seen_refs: set[str] = set()
        for ref in record:
            unit = ref.split(".", 1)[0]
            if unit not in units:
                close = difflib.get_close_matches(unit, units, n=1)
                hint = f" (did you mean {close[0]!r}?)" if close else ""
                raise InputError(f"record.variables names unknown unit {unit!r} in {ref!r}{hint}", file=str(path),
                                 line=find_line(text, "record", "variables"))
            if ref in seen_refs:
                raise InputError(f"record.variables names {ref!r} twice", file=str(path),
                                 line=find_line(text, "record", "variables"))
            seen_refs.add(ref)
    decimation = _number(rec.get("decimation", 1), "decimation", path, text, "record", kind=int)
    if decimation < 1:
        raise InputError("record.decimation must be at least 1", file=str(path),
                         line=find_line(text, "record", "decimation"))
    analysis = raw.get("analysis", {})
    if not isinstance(analysis, dict):
        raise InputError("[analysis] must be a table", file=str(path), line=find_line(text, "analysis"))
    check_analysis(analysis, base, path, text)
    if exp.order is not None:
        for u in exp.order:
            if u not in units:
                close = difflib.get_close_matches(u, units, n=1)
                hint = f" (did you mean {close[0]!r}?)" if close else ""
                raise InputError(f"experiment.order names unknown unit {u!r}{hint}", file=str(path),
                                 line=find_line(text, "experiment", "order"))
    for u in exp.rates:
        if u not in units:
            raise InputError(f"experiment.rates names unknown unit {u!r}", file=str(path),
                             line=find_line(text, "experiment", "rates"))
    analysis = dict(analysis)  # overrides and the derived settle time change the copy, not sc.raw
    sc = Scenario(path, exp, units, conns, record, decimation, analysis, raw, text, ports)
    if "settle_time" in analysis:
        sc.settle_source = "scenario"
    if overrides:
        apply_overrides(sc, overrides, given)
    apply_initial_state(sc)
    if "settle_time" not in sc.analysis and (settle := derived_settle_time(sc)) is not None:
        sc.analysis["settle_time"] = settle
        sc.settle_source = "derived"
    return sc


def apply_overrides(sc: Scenario, overrides: dict[str, object], given: dict[str, str] | None = None) -> None:
    """Apply ``{"unit.param" | "experiment.key" | "analysis.key" | "record.key": value}`` to a loaded
    scenario, checked like the file's values (:func:`cosim.model.overrides.apply_overrides`)."""
    from cosim.model.overrides import apply_overrides as apply

    apply(sc, overrides, given)


def use_fmu_dir(sc: Scenario, fmu_dir: Path) -> None:
    """Take every unit's FMU from ``fmu_dir`` (same file name) instead of the scenario's path."""
    fmu_dir = Path(fmu_dir)
    if not fmu_dir.is_dir():
        raise InputError("--fmu-dir: folder not found", file=str(fmu_dir))
    for spec in sc.units.values():
        candidate = fmu_dir / spec.fmu.name
        if candidate.is_file():
            spec.fmu = candidate.resolve()
    apply_initial_state(sc)  # the derived parameters depend on what the new FMUs declare
