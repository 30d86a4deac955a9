"""Property-based tests (hypothesis) of the scenario loader and the record reader (issue #8).

Any input either loads or gives the documented error, an :class:`InputError` whose message
starts with the file it names, never another exception (no traceback for the user).

Scenario texts come from a grammar of plausible keys and values (real FMUs, real variable
names, numbers including NaN/Inf, wrong types, unknown keys) with random damage and random
garbage; those that load are also checked against the FMUs (``System``), still without
instantiating anything.  Record texts come from a grammar of CSV files (headers, uniform or
broken time, numbers and garbage, blank lines, quotes, BOM, CRLF) with optional sidecars."""

from __future__ import annotations

import json
import math
import tempfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from cosim.analysis.records import read_record
from cosim.errors import InputError
from cosim.model.scenario import ALGORITHMS, EXPERIMENT_KEYS, load_scenario
from cosim.model.system import System

EXAMPLES = 150
SETTINGS = settings(max_examples=EXAMPLES, deadline=None, derandomize=True, database=None,
                    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])

UNIT_NAMES = ["motor", "hd", "ring"]
BAD_UNIT_NAMES = ["a", "bad name", "1x", ""]
FMU_FILES = ["StepperMotor.fmu", "HarmonicDrive.fmu", "SlipRing.fmu"]
VARS = ["shaft_out_phi", "shaft_out_w", "shaft_out_tau", "shaft_in_phi", "shaft_in_w", "shaft_in_tau",
        "coil1_v", "coil1_i", "housing_tz", "stiffness", "ratio", "inductance", "nope", ""]
PARAMS = ["stiffness", "ratio", "inductance", "rotor_teeth", "coulomb", "noise_seed", "shaft_out_tau",
          "shaft_out_w", "stifness", "x"]


# --- TOML values ----------------------------------------------------------------------
def toml_float(x: float) -> str:
    if math.isnan(x):
        return "nan"
    if math.isinf(x):
        return "inf" if x > 0 else "-inf"
    return repr(x)


def toml_str(s: str) -> str:
    return json.dumps(s, ensure_ascii=False)


scalars = st.one_of(
    st.integers(-10**6, 10**6).map(str),
    st.floats(allow_nan=True, allow_infinity=True).map(toml_float),
    st.sampled_from(["0.0", "1e-4", "-1e-4", "1e-300", "1e300", "0.01", "2.5", "1", "0", "-1"]),
    st.sampled_from(list(ALGORITHMS) + ["zoh", "linear", "leapfrog", "", "motor", "hd.stiffness"]).map(toml_str),
    st.text(max_size=12).map(toml_str),
    st.sampled_from(["true", "false", "2024-01-01", "07:32:00", "1979-05-27T07:32:00Z"]),
)
values = st.recursive(scalars, lambda inner: st.one_of(
    st.lists(inner, max_size=3).map(lambda xs: "[" + ", ".join(xs) + "]"),
    st.dictionaries(st.sampled_from(["hd", "motor", "x", "f_lo"]), inner, max_size=2).map(
        lambda d: "{" + ", ".join(f"{k} = {v}" for k, v in d.items()) + "}")), max_leaves=4)


def rarely(draw, good, bad, one_in: int = 8):
    """``good`` most of the time, ``bad`` one time in ``one_in`` (explore deep, still hit the errors)."""
    return draw(bad) if draw(st.integers(0, one_in - 1)) == 0 else draw(good)


def key(name: str) -> str:
    return name if name.replace("_", "").replace("-", "").isalnum() and name.isascii() else toml_str(name)


@st.composite
def scenario_texts(draw, fmu_dir: Path) -> str:
    """A scenario text.  ``noise`` 0 makes a well-formed scenario of real units (it reaches the
    checks against the FMUs); otherwise about one choice in ``noise`` is wrong, and the text
    may be damaged at the end."""
    out = []
    noise = draw(st.sampled_from([0, 3, 8, 20]))

    def pick(good, bad):
        return draw(good) if noise == 0 else rarely(draw, good, bad, noise)

    def sometimes(one_in: int) -> bool:  # a wrong thing, only with noise
        return noise > 0 and draw(st.integers(0, one_in - 1)) == 0

    good_values = {
        "start": st.just("0.0"), "stop": st.sampled_from(["0.003", "0.005", "0.01"]),
        "step": st.sampled_from(["1e-3", "1e-4", "5e-4"]),
        "algorithm": st.sampled_from(ALGORITHMS).map(toml_str),
        "extrapolation": st.sampled_from(["zoh", "linear"]).map(toml_str),
        "order": st.just('["motor", "hd", "ring"]'), "rates": st.just("{ hd = 2 }"),
        "tolerance": st.just("1e-6"), "max_iterations": st.just("20"), "coupling_theta": st.just("0.5"),
        "progress": st.just("false"), "description": st.just('"d"'), "ecco_tolerance": st.just("1e-3"),
        "ecco_abs_tolerance": st.just("1e-10"), "ecco_min_step": st.just("1e-6"), "ecco_max_step": st.just("1e-3"),
        "ecco_safety": st.just("0.9"),
    }
    if draw(st.integers(0, 5)) > 0:
        out.append("[experiment]")
        keys = draw(st.lists(st.sampled_from(list(EXPERIMENT_KEYS)), max_size=6, unique=True))
        if sometimes(4):
            keys.append(draw(st.sampled_from(["algoritm", "stpo", "x"])))
        for k in keys:
            out.append(f"{key(k)} = {pick(good_values.get(k, values), values)}")
    unit_name = st.sampled_from(UNIT_NAMES) if noise == 0 else st.one_of(
        *[st.sampled_from(UNIT_NAMES)] * noise, st.sampled_from(BAD_UNIT_NAMES))
    names = draw(st.lists(unit_name, min_size=1 if noise == 0 else 0, max_size=3, unique=True))
    real = {"motor": "StepperMotor.fmu", "hd": "HarmonicDrive.fmu", "ring": "SlipRing.fmu"}
    for n in names:
        out.append(f"[units.{key(n)}]")
        fmu = pick(st.just(str(fmu_dir / real.get(n, "SlipRing.fmu"))),
                   st.one_of(st.sampled_from([str(fmu_dir / f) for f in FMU_FILES]),
                             st.sampled_from(["nowhere.fmu", "", "../../etc/passwd", str(fmu_dir)]),
                             st.text(max_size=8)))
        if not sometimes(16):
            out.append(f"fmu = {toml_str(fmu)}")
        if sometimes(8):
            out.append(f"{draw(st.sampled_from(['parameter_set', 'parameter_section', 'fmuu', 'description']))} = "
                       f"{draw(values)}")
        if draw(st.booleans()):
            out.append(f"[units.{key(n)}.parameters]")
            for p in draw(st.lists(st.sampled_from(PARAMS), max_size=3, unique=True)):
                out.append(f"{p} = {pick(st.sampled_from(['1.5', '2', '100', '0.0', 'true']), values)}")
    refs = [f"{u}.{v}" for u in names for v in VARS] or ["motr.x"]
    for _ in range(draw(st.integers(0, 3))):
        out.append("[[connections]]")
        for k in ("from", "to"):
            if not sometimes(10):
                out.append(f"{k} = {toml_str(pick(st.sampled_from(refs), st.text(max_size=6)))}")
        for k in draw(st.lists(st.sampled_from(["factor", "offset"]), max_size=2, unique=True)):
            out.append(f"{k} = {pick(st.sampled_from(['2.0', '0.5', '-1', '1e-3']), values)}")
        if sometimes(10):
            out.append(f"gain = {draw(values)}")
    for _ in range(draw(st.integers(0, 2))):
        out.append("[[bonds]]")
        for k in ("from", "to"):
            if not sometimes(10):
                out.append(f"{k} = {pick(st.sampled_from(names or ['x']).map(toml_str), values)}")
        if draw(st.booleans()):
            out.append(f"kind = {pick(st.sampled_from(['shaft', 'coils']).map(toml_str), values)}")
        if sometimes(10):
            out.append(f"type = {draw(values)}")
    if draw(st.booleans()):
        out.append("[record]")
        if draw(st.booleans()):
            vs = draw(st.lists(st.sampled_from(refs), max_size=3))
            out.append("variables = [" + ", ".join(toml_str(v) for v in vs) + "]")
        if draw(st.booleans()):
            out.append(f"decimation = {pick(st.sampled_from(['1', '2', '10']), values)}")
    if draw(st.booleans()):
        out.append("[analysis]")
        good = {"bands": st.just("[[1.0, 10.0], [10.0, 100.0]]"), "settle_time": st.just("0.001"),
                "channels": st.just('["ring.housing_tz"]'), "requirement": st.just('"nowhere.toml"'),
                "settle": values}
        for k in draw(st.lists(st.sampled_from(list(good)), max_size=3, unique=True)):
            out.append(f"{k} = {pick(good[k], values)}")
    text = "\n".join(out) + "\n"
    damage = draw(st.integers(0, 7)) if noise else 0
    if damage == 1 and text:  # cut a slice out
        i = draw(st.integers(0, len(text) - 1))
        j = draw(st.integers(i, min(len(text), i + 20)))
        text = text[:i] + text[j:]
    elif damage == 2:  # insert garbage
        i = draw(st.integers(0, len(text)))
        text = text[:i] + draw(st.text(max_size=10)) + text[i:]
    return text


def assert_documented(err: InputError) -> None:
    msg = str(err)
    assert err.file, msg
    assert msg.startswith(err.file), msg
    assert "\n" not in msg.replace(err.file, ""), msg
    assert "Traceback" not in msg


@pytest.fixture
def trap(monkeypatch):
    def no(*a, **k):
        raise AssertionError("instantiated/extracted an FMU while loading a scenario")

    monkeypatch.setattr("cosim.fmi.unit.Unit.instantiate", no)
    monkeypatch.setattr("cosim.fmi.unit.safe_extract", no)
    monkeypatch.setattr("cosim.fmi.archive.safe_extract", no)


def _load(text: str | bytes) -> str:
    """Load (and check against the FMUs) one scenario text; return 'ok' or 'error'."""
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "s.toml"
        p.write_bytes(text if isinstance(text, bytes) else text.encode("utf-8", "surrogatepass"))
        try:
            System(load_scenario(p))
        except InputError as err:
            assert_documented(err)
            return "error"
        return "ok"


def test_scenario_grammar_loads_or_gives_an_input_error(all_fmus, trap):
    outcomes = []

    @SETTINGS
    @given(scenario_texts(all_fmus))
    def prop(text):
        outcomes.append(_load(text))

    prop()
    assert "error" in outcomes  # the grammar does reach the error paths ...
    assert len(outcomes) >= EXAMPLES // 2


def test_valid_scenarios_from_the_grammar_load(all_fmus, trap):
    # ... and the loader accepts what is right: valid experiment values, real units and names
    @SETTINGS
    @given(step=st.floats(1e-6, 1e-2), n=st.integers(1, 10**6), alg=st.sampled_from(ALGORITHMS),
           k=st.floats(1.0, 1e6), dec=st.integers(1, 100))
    def prop(step, n, alg, k, dec):
        text = (f"[experiment]\nstop = {toml_float(n * step)}\nstep = {toml_float(step)}\nalgorithm = \"{alg}\"\n"
                f"[units.hd]\nfmu = \"{all_fmus / 'HarmonicDrive.fmu'}\"\n[units.hd.parameters]\n"
                f"stiffness = {toml_float(k)}\n[record]\nvariables = [\"hd.deflection\"]\ndecimation = {dec}\n")
        assert _load(text) == "ok"

    prop()


@SETTINGS
@given(st.one_of(st.text(max_size=200), st.binary(max_size=200)))
def test_garbage_scenarios_give_an_input_error(trap, text):
    assert _load(text) in ("ok", "error")


# --- records ----------------------------------------------------------------------------
def cell_float(x: float) -> str:
    return repr(x) if math.isfinite(x) else str(x)


garbage_cells = st.sampled_from(["", " ", "abc", "nan", "NaN", "inf", "-inf", "1e999", "0x10", "1_000", '"1"',
                                 '"', "1,2", "\x00", "1e", "--1", "١"])


@st.composite
def record_files(draw) -> tuple[str, str | None]:
    header = draw(st.one_of(
        st.just(["time", "Tz"]), st.just(["time", "Fx", "Tz"]),
        st.lists(st.sampled_from(["time", "Tz", "Fx", "Ty", "", " time", "x", "Tz "]), min_size=0, max_size=4)))
    n = draw(st.integers(0, 12))
    dt = draw(st.sampled_from([1e-3, 5e-4, 0.01]))
    t = [k * dt for k in range(n)]
    kind = draw(st.integers(0, 6))
    if kind == 1 and n > 2:  # jitter
        i = draw(st.integers(1, n - 1))
        t[i] += draw(st.floats(-2 * dt, 2 * dt))
    elif kind == 2 and n > 2:  # repeat / go back
        i = draw(st.integers(1, n - 1))
        t[i] = t[i - 1] - draw(st.sampled_from([0.0, dt]))
    lines = [",".join(header)]
    for k in range(n):
        row = [cell_float(t[k])] + [cell_float(draw(st.floats(-1e3, 1e3))) for _ in header[1:]]
        if draw(st.integers(0, 9)) == 0 and row:
            row[draw(st.integers(0, len(row) - 1))] = draw(garbage_cells)
        if draw(st.integers(0, 19)) == 0:
            row.append("1")
        lines.append(",".join(row))
        if draw(st.integers(0, 9)) == 0:
            lines.append("")
    eol = draw(st.sampled_from(["\n", "\r\n"]))
    text = eol.join(lines) + eol
    if draw(st.integers(0, 9)) == 0:
        text = "\ufeff" + text
    sidecar = None
    if draw(st.booleans()):
        fs = round(1 / dt, 6)
        entries = {
            "test": {"configuration": '"breadboard"', "channels": '{ Tz = "N.m" }', "sampling_rate": str(fs),
                     "drive_time_at_first_sample": "3.0", "axis": '"z"'},
            "operating_point": {"mode": '"microstep"', "microsteps": "16", "peak_current": "0.4",
                                "step_rate": "50.0", "direction": "1", "temperature": "20.0"},
        }
        out = []
        for section, kv in entries.items():
            if draw(st.integers(0, 9)) == 0:
                continue
            out.append(f"[{section}]")
            for k, v in kv.items():
                r = draw(st.integers(0, 14))
                if r == 0:
                    continue
                if r == 1:
                    v = draw(values)
                out.append(f"{k} = {v}")
        if draw(st.integers(0, 5)) == 0:
            out.append(f"[facility]\ntorque_noise_floor = {draw(values)}")
        sidecar = "\n".join(out) + "\n"
    return text, sidecar


def _read(text: str | bytes, sidecar: str | None, required: bool) -> str:
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "R.csv"
        p.write_bytes(text if isinstance(text, bytes) else text.encode("utf-8", "surrogatepass"))
        if sidecar is not None:
            (Path(d) / "R.toml").write_text(sidecar, encoding="utf-8", errors="surrogatepass")
        try:
            r = read_record(p, require_sidecar=required)
        except InputError as err:
            assert_documented(err)
            assert err.file in (str(p), str(p.with_suffix(".toml"))), str(err)
            return "error"
        # what loads is what the documentation promises
        assert len(r.time) >= 2 and np.all(np.diff(r.time) > 0)
        assert r.channels and all(np.all(np.isfinite(x)) and len(x) == len(r.time) for x in r.channels.values())
        return "ok"


def test_record_grammar_loads_or_gives_an_input_error():
    outcomes = []

    @SETTINGS
    @given(record_files(), st.booleans())
    def prop(files, required):
        outcomes.append(_read(*files, required))

    prop()
    assert "ok" in outcomes and "error" in outcomes


@SETTINGS
@given(st.one_of(st.text(max_size=300), st.binary(max_size=300)), st.booleans())
def test_garbage_records_give_an_input_error(text, required):
    assert _read(text, None, required) in ("ok", "error")
