"""Reading time records: measured test records (``examples/measured/README.md`` format)
and the platform's own ``results.csv``.

A record is a CSV file with a header row whose first column is ``time`` (s, uniform,
increasing).  Load channels are the columns named (or ending in ``.``) ``Fx, Fy, Fz``
(N) and ``Tx, Ty, Tz`` (N.m).  A column name may carry its unit, ``loads.Tz [N.m]`` (the header
``cosim run`` writes, :func:`split_column`); a load channel or ``time`` in another unit is refused.
A TOML sidecar of the same stem describes a measured test; unknown sidecar keys are kept and
ignored.  Every problem is an :class:`InputError` that names the file and the line.
"""

from __future__ import annotations

import csv
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from cosim.errors import InputError
from cosim.model.files import read_text_bounded

LOAD_CHANNELS = ("Fx", "Fy", "Fz", "Tx", "Ty", "Tz")
CHANNEL_UNITS = {"Fx": "N", "Fy": "N", "Fz": "N", "Tx": "N.m", "Ty": "N.m", "Tz": "N.m"}

SIDECAR_REQUIRED = {
    "test": ("configuration", "sampling_rate", "drive_time_at_first_sample"),
    "operating_point": ("mode", "microsteps", "peak_current", "step_rate", "direction", "temperature"),
}


def column_label(name: str, unit: str | None) -> str:
    """``name [unit]``, or ``name`` when no unit is declared (headers of ``results.csv``, ``summary.csv``)."""
    return f"{name} [{unit}]" if unit else name


def split_column(header: str) -> tuple[str, str | None]:
    """``"loads.Tz [N.m]"`` -> ``("loads.Tz", "N.m")``; ``"loads.Tz"`` -> ``("loads.Tz", None)``."""
    h = header.strip()
    if h.endswith("]") and " [" in h:
        name, unit = h[:-1].rsplit(" [", 1)
        return name.strip(), unit.strip() or None
    return h, None


@dataclass
class Record:
    """A record: time (s), channels by their name without unit, the units the header or sidecar gives."""

    path: Path
    time: np.ndarray
    channels: dict[str, np.ndarray]  # channel name (as in the header, without its unit) -> samples
    sidecar: dict = field(default_factory=dict)
    units: dict[str, str] = field(default_factory=dict)  # channel -> unit (header, else sidecar)

    def unit_of(self, channel: str) -> str | None:
        """The unit of a channel (``Tz`` or a column name): the record's, else the format's for a load."""
        if channel in self.units:
            return self.units[channel]
        col = next((c for c in self.channels if c.rsplit(".", 1)[-1] == channel and c in self.units), None)
        return self.units[col] if col is not None else CHANNEL_UNITS.get(channel)

    @property
    def fs(self) -> float:
        """Hz: the sampling rate, from the record's span (the median step of times printed to a few
        digits is off by their rounding: 3000 Hz printed to 1 us has a median step of 334 us)."""
        return (len(self.time) - 1) / float(self.time[-1] - self.time[0])

    def load_channels(self) -> dict[str, np.ndarray]:
        """Channels that are interface loads, keyed by their load name (``Tz``...)."""
        out = {}
        for name, x in self.channels.items():
            short = name.rsplit(".", 1)[-1]
            if short in LOAD_CHANNELS and short not in out:
                out[short] = x
        return out


MAX_ABS_VALUE = 1.0e100  # its square (1e200) summed over any record length still fits in a double (1.8e308)


def read_record(path: str | Path, require_sidecar: bool = False, uniform_rtol: float = 1e-3) -> Record:
    """Read a CSV record and its optional TOML sidecar; validate time and values.

    Errors (each an :class:`InputError` naming the file and, where there is one, the line):
    no file, not UTF-8 text, NUL bytes or malformed CSV, no header, first column not ``time``,
    empty or duplicate column names, a row with the wrong number of values, a value that is
    not a number, NaN or Inf, a value beyond 1e100 in magnitude, fewer than two samples, time
    not increasing or not uniform, and the sidecar's problems (see :func:`read_sidecar`, channel
    units, sampling rate)."""
    path = Path(path)
    name = str(path)
    try:
        is_file = path.is_file()
    except (OSError, ValueError):
        is_file = False
    if not is_file:
        raise InputError("record file not found", file=name)
    rows: list[list[float]] = []
    lines: list[int] = []
    reader = None
    try:
        with open(path, newline="", encoding="utf-8-sig") as fh:
            reader = csv.reader(fh, strict=True)
            try:
                header = next(reader)
            except StopIteration:
                raise InputError("empty file (no header row)", file=name, line=1) from None
            split = [split_column(h) for h in header]
            header = [h for h, _ in split]
            if not header or header[0] != "time":
                raise InputError(f"first column must be 'time', got {header[0] if header else ''!r}",
                                 file=name, line=1)
            units = {h: u for h, u in split if u is not None}
            for h, u in units.items():
                expected = "s" if h == "time" else CHANNEL_UNITS.get(h.rsplit(".", 1)[-1])
                if expected is not None and u != expected:
                    raise InputError(f"column {h!r} is in {u!r}; the analysis needs {expected!r}", file=name, line=1)
            if len(header) < 2:
                raise InputError("no channel columns after 'time'", file=name, line=1)
            for j, h in enumerate(header):
                if not h:
                    raise InputError(f"column {j + 1} of the header has no name", file=name, line=1)
            if len(set(header)) != len(header):
                dup = next(h for h in header if header.count(h) > 1)
                raise InputError(f"duplicate column name {dup!r} in the header", file=name, line=1)
            n = len(header)
            quantum = 0.0  # s: the coarsest resolution the time column is printed with
            for row in reader:
                lineno = reader.line_num
                if not row or all(not c.strip() for c in row):
                    continue
                if len(row) != n:
                    raise InputError(f"expected {n} values, got {len(row)}", file=name, line=lineno)
                try:
                    vals = [float(c) for c in row]
                except ValueError:
                    j, bad = next((j, c) for j, c in enumerate(row) if not _is_float(c))
                    raise InputError(f"{header[j]}: not a number: {bad[:40]!r}", file=name, line=lineno) from None
                if not all(map(math.isfinite, vals)):
                    j = next(j for j, v in enumerate(vals) if not math.isfinite(v))
                    raise InputError(f"{header[j]} is {vals[j]} (NaN/Inf not allowed)", file=name, line=lineno)
                rows.append(vals)
                lines.append(lineno)
                quantum = max(quantum, _printed_quantum(row[0]))
    except UnicodeDecodeError as exc:
        raise InputError(f"not a UTF-8 text CSV file: {exc.reason} at byte {exc.start}", file=name) from None
    except csv.Error as exc:
        raise InputError(f"malformed CSV: {exc}", file=name, line=max(reader.line_num, 1) if reader else None) from None
    except OSError as exc:
        raise InputError(f"cannot read: {exc}", file=name) from None
    if len(rows) < 2:
        raise InputError(f"record has {len(rows)} sample(s), at least two are needed (empty channels)", file=name,
                         line=lines[0] if rows else None)
    data = np.asarray(rows)
    big = np.abs(data[:, 1:]) > MAX_ABS_VALUE
    if big.any():
        i, j = (int(k) for k in np.argwhere(big)[0])
        raise InputError(f"{header[j + 1]} is {data[i, j + 1]:.6g}: beyond {MAX_ABS_VALUE:.0e} in magnitude its "
                         "power overflows double precision (a unit or scale error?)", file=name, line=lines[i])
    t = data[:, 0]
    dt = np.diff(t)
    if np.any(dt <= 0):
        i = int(np.flatnonzero(dt <= 0)[0])
        raise InputError(f"time is not increasing ({t[i]} then {t[i + 1]})", file=name, line=lines[i + 1])
    med = float(np.median(dt))
    # printed steps are the true step rounded down or up to a unit of the last printed digit (3000 Hz
    # printed to 1 us: steps of 333 and 334 us): one unit from the median, allowed up to 1 % of a step
    # (a phase error of 0.025 rad at 0.4 fs); the rounding of a coarser print cannot be told from jitter
    tol = max(uniform_rtol * med, min(1.01 * quantum, 0.01 * med))
    dev = np.abs(dt - med) > tol
    if np.any(dev):
        i = int(np.flatnonzero(dev)[0])
        coarse = f" (time printed to {quantum:.3g} s: print more decimals)" if quantum > 0.01 * med else ""
        raise InputError(f"time is not uniformly sampled: step {dt[i]:.9g} s at t = {t[i]:.9g} s, "
                         f"expected {med:.9g} s{coarse}", file=name, line=lines[i + 1])
    channels = {h: data[:, j] for j, h in enumerate(header) if j > 0}
    sidecar = read_sidecar(path, required=require_sidecar)
    units.pop("time", None)
    if sidecar:
        from cosim.model.scenario import find_line

        side = path.with_suffix(".toml")
        text = _sidecar_text(side)
        declared = sidecar.get("test", {}).get("channels", {})
        for ch, unit in declared.items():
            line = find_line(text, "test", "channels", ch)
            if ch not in channels:
                raise InputError(f"sidecar declares channel {ch!r} that the CSV does not have "
                                 f"(CSV channels: {', '.join(header[1:])})", file=str(side), line=line)
            expected = CHANNEL_UNITS.get(ch)
            if expected and unit != expected:
                raise InputError(f"channel {ch!r} has unit {unit!r}, expected {expected!r}", file=str(side),
                                 line=line)
            if ch in units and units[ch] != unit:
                raise InputError(f"channel {ch!r} has unit {unit!r} here and {units[ch]!r} in the CSV header",
                                 file=str(side), line=line)
            units.setdefault(ch, unit)
        fs_side = sidecar.get("test", {}).get("sampling_rate")
        span = float(t[-1] - t[0]) / (len(t) - 1)  # the mean step: free of the print's rounding
        if fs_side and abs(fs_side * span - 1.0) > 1e-3:
            raise InputError(f"sidecar sampling_rate {fs_side} Hz disagrees with the time column "
                             f"({1 / span:.6g} Hz)", file=str(side), line=find_line(text, "test", "sampling_rate"))
    return Record(path, t, channels, sidecar, units)


def _printed_quantum(text: str) -> float:
    """s: one unit of the last digit ``text`` is printed with (``"0.000333"``: 1e-6, ``"3.33e-04"``: 1e-6)."""
    t = text.strip().lower()
    mant, _, exp = t.partition("e")
    decimals = len(mant.partition(".")[2])
    try:
        return 10.0 ** ((int(exp) if exp else 0) - decimals)
    except (ValueError, OverflowError):
        return 0.0


def _is_float(s: str) -> bool:
    try:
        float(s)
        return True
    except ValueError:
        return False


def _sidecar_text(side: Path) -> str:
    try:
        return side.read_text(encoding="utf-8-sig")
    except (OSError, UnicodeDecodeError, ValueError):
        return ""


def _is_number(v) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)


MODES = ("microstep", "fullstep_current", "fullstep_voltage")
TEMPERATURE_RANGE_C = (-150.0, 250.0)  # degC: where the motor model's linear temperature laws hold
# Sidecar values: key -> (check, what it must be).  Checked whenever the key is present.
SIDECAR_TYPES = {
    ("test", "description"): (lambda v: isinstance(v, str), "a string"),
    ("test", "configuration"): (lambda v: isinstance(v, str) and v.strip() != "", "a non-empty string"),
    ("test", "channels"): (lambda v: isinstance(v, dict) and all(isinstance(u, str) for u in v.values()),
                           "a table channel = \"unit\""),
    ("test", "sampling_rate"): (lambda v: _is_number(v) and v > 0, "a positive number (Hz)"),
    ("test", "drive_time_at_first_sample"): (lambda v: _is_number(v) and v >= 0, "a number of seconds >= 0"),
    ("test", "axis"): (lambda v: isinstance(v, str) and v.lower() in ("x", "y", "z"), "\"x\", \"y\" or \"z\""),
    ("operating_point", "mode"): (lambda v: v in MODES, " | ".join(MODES)),
    ("operating_point", "microsteps"): (lambda v: isinstance(v, int) and not isinstance(v, bool) and v >= 1,
                                        "a positive integer"),
    ("operating_point", "peak_current"): (lambda v: _is_number(v) and v > 0, "a positive number (A)"),
    ("operating_point", "step_rate"): (lambda v: _is_number(v) and v > 0, "a positive number (full steps/s)"),
    ("operating_point", "direction"): (lambda v: v in (1, -1) and not isinstance(v, bool), "1 or -1"),
    # the motor's temperature laws are linear (copper resistance, SmCo magnet Km tempco): about -150..+250 degC;
    # a space mechanism is qualified over about -40..+85 degC, and 293.15 is 20 degC in kelvin, not a test
    ("operating_point", "temperature"): (
        lambda v: _is_number(v) and TEMPERATURE_RANGE_C[0] <= v <= TEMPERATURE_RANGE_C[1],
        "a temperature in degC within the motor model's range [-150, 250] (a value in kelvin?)"),
    ("load", "dummy_inertia"): (lambda v: _is_number(v) and v > 0, "a positive number (kg m^2)"),
    ("facility", "torque_noise_floor"): (lambda v: _is_number(v) and v >= 0, "a number >= 0 (N.m rms)"),
}


def sidecar_warnings(rec: Record) -> list[str]:
    """One line per key of a known section of the record's sidecar that is not a key of the format
    but close to one (``dummy_inerta``): a misspelling, ignored like any unknown key, so the run uses
    the scenario's value.  Unknown keys that resemble no key (``operator``) pass without a word."""
    import difflib

    from cosim.model.scenario import find_line

    side = rec.path.with_suffix(".toml")
    text = _sidecar_text(side)
    known: dict[str, set[str]] = {}
    for section, key in SIDECAR_TYPES:
        known.setdefault(section, set()).add(key)
    out = []
    for section, keys in known.items():
        table = rec.sidecar.get(section)
        if not isinstance(table, dict):
            continue
        for key in table:
            if key in keys:
                continue
            close = difflib.get_close_matches(key, sorted(keys), n=1, cutoff=0.8)
            if close:
                line = find_line(text, section, key)
                where = f"{side}:{line}" if line else str(side)
                out.append(f"{where}: unknown key {key!r} in [{section}] (did you mean {close[0]!r}?): ignored, "
                           f"the scenario's value is used")
    return out


def read_sidecar(csv_path: Path, required: bool = False) -> dict:
    """The TOML sidecar of a record (same stem), validated for the keys a correlation needs.

    Unknown keys are kept and ignored.  Known keys must have the documented type whenever they
    are present; with ``required`` the keys of :data:`SIDECAR_REQUIRED` must be present."""
    from cosim.model.scenario import find_line

    side = Path(csv_path).with_suffix(".toml")
    try:
        exists = side.is_file()
    except (OSError, ValueError):
        exists = False
    if not exists:
        if required:
            raise InputError("sidecar TOML file not found (needed to know the test)", file=str(side))
        return {}
    try:
        text = read_text_bounded(side, "sidecar")
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        import re

        m = re.search(r"line (\d+)", str(exc))
        raise InputError(f"TOML syntax error: {exc}", file=str(side), line=int(m.group(1)) if m else None) from None
    except UnicodeDecodeError as exc:
        raise InputError(f"not a UTF-8 text file: {exc.reason} at byte {exc.start}", file=str(side)) from None
    except RecursionError:
        raise InputError("TOML nesting too deep", file=str(side)) from None
    except (OSError, ValueError) as exc:
        raise InputError(f"cannot read: {exc}", file=str(side)) from None
    for section in {s for s, _ in SIDECAR_TYPES} | set(SIDECAR_REQUIRED):
        if section in data and not isinstance(data[section], dict):
            raise InputError(f"[{section}] must be a table", file=str(side), line=find_line(text, section))
    if required:
        for section, keys in SIDECAR_REQUIRED.items():
            if section not in data:
                raise InputError(f"missing section [{section}] (needs {', '.join(keys)})", file=str(side))
            for k in keys:
                if k not in data[section]:
                    raise InputError(f"missing key {section}.{k}", file=str(side),
                                     line=find_line(text, section))
    for (section, key), (ok, what) in SIDECAR_TYPES.items():
        if key in data.get(section, {}):
            v = data[section][key]
            if not ok(v):
                raise InputError(f"{section}.{key} must be {what}, got {v!r}", file=str(side),
                                 line=find_line(text, section, key))
    return data
