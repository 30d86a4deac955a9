"""Bad scenarios and bad records (issue #8).

Scenario errors: an :class:`InputError` naming the file and the line, raised before any FMU is
instantiated (``Unit.instantiate`` and the extraction are booby-trapped here).  Record errors:
an InputError naming the file and the line.  From the command line: exit status 2 and one line
``error: ...`` on stderr, no traceback."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import ROOT
from fixtures_hostile import model_description, rewrite_fmu

from cosim.analysis.records import read_record
from cosim.errors import InputError
from cosim.model.scenario import load_scenario
from cosim.model.system import System

BASE = """\
[experiment]
start = 0.0
stop = 0.01
step = 1e-4

[units.motor]
fmu = "{fmus}/StepperMotor.fmu"

[units.hd]
fmu = "{fmus}/HarmonicDrive.fmu"

[[bonds]]
from = "motor"
to = "hd"
"""


@pytest.fixture(autouse=True)
def no_instantiation(monkeypatch):
    """Nothing in this file may instantiate or extract an FMU."""
    def trap(*a, **k):
        raise AssertionError("an FMU was instantiated/extracted while checking bad input")

    monkeypatch.setattr("cosim.fmi.unit.Unit.instantiate", trap)
    monkeypatch.setattr("cosim.fmi.unit.safe_extract", trap)
    monkeypatch.setattr("cosim.fmi.archive.safe_extract", trap)


def check(path: Path) -> InputError:
    with pytest.raises(InputError) as info:
        System(load_scenario(path))
    err = info.value
    assert "\n" not in str(err), str(err)
    return err


def write(tmp_path: Path, text: str, name: str = "s.toml") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


def line_of(text: str, needle: str) -> int:
    return next(i for i, ln in enumerate(text.splitlines(), 1) if needle in ln)


# (id, change to BASE, expected message part, needle on the expected line (None: no line))
SCENARIO_CASES = [
    # unknown names, with the closest one suggested
    ("unknown unit in connection", ('+', '[[connections]]\nfrom = "motr.housing_tz"\nto = "hd.shaft_out_tau"\n'),
     "unknown unit 'motr' (did you mean 'motor'?)", "[[connections]]"),
    ("unknown variable in connection", ('+', '[[connections]]\nfrom = "motor.housing_t"\nto = "hd.shaft_out_tau"\n'),
     "no variable 'housing_t' (did you mean 'housing_tz'?)", "[[connections]]"),
    ("unknown parameter", ('+', '[units.hd.parameters]\nstifness = 1.0\n'), "did you mean 'stiffness'?",
     "stifness"),
    ("unknown unit in bond", ('s', 'to = "hd"', 'to = "hdd"'), "unknown unit 'hdd' (did you mean 'hd'?)",
     "[[bonds]]"),
    ("unknown unit in record", ('+', '[record]\nvariables = ["motr.housing_tz"]\n'),
     "unknown unit 'motr' in 'motr.housing_tz' (did you mean 'motor'?)", "variables"),
    ("unknown variable in record", ('+', '[record]\nvariables = ["motor.housing_t"]\n'),
     "did you mean 'housing_tz'?", "variables"),
    ("record of a parameter", ('+', '[record]\nvariables = ["hd.stiffness"]\n'),
     "only Real outputs can be recorded", "variables"),
    ("unknown unit in order", ('s', 'step = 1e-4', 'step = 1e-4\norder = ["motor", "hdd"]'),
     "unknown unit 'hdd' (did you mean 'hd'?)", "order"),
    # types and causality
    ("type mismatch", ('+', '[[connections]]\nfrom = "motor.housing_tz"\nto = "hd.shaft_out_tau"\n'
                            'factor = 1.0\n[units.hd.parameters]\nratio = 100.5\n'), "is Integer, got 100.5", "ratio"),
    ("causality: from an input", ('+', '[[connections]]\nfrom = "hd.shaft_out_tau"\nto = "motor.coil1_v"\n'),
     "hd.shaft_out_tau is an input, not an output", "[[connections]]"),
    ("causality: to an output", ('+', '[[connections]]\nfrom = "motor.housing_tz"\nto = "hd.housing_tz"\n'),
     "is an output, not an input", "[[connections]]"),
    ("causality: to a parameter", ('+', '[[connections]]\nfrom = "motor.housing_tz"\nto = "hd.stiffness"\n'),
     "is a parameter, not an input", "[[connections]]"),
    ("output set as parameter", ('+', '[units.hd.parameters]\nshaft_out_phi = 1.0\n'),
     "is an output variable, not a parameter", "shaft_out_phi"),
    ("unit mismatch", ('+', '[[connections]]\nfrom = "motor.coil1_i"\nto = "hd.shaft_out_tau"\n'),
     "unit mismatch 'A' -> 'N.m'; declare factor/offset", "[[connections]]"),
    ("string for a Real parameter", ('+', '[units.hd.parameters]\nstiffness = "stiff"\n'),
     "is Real, got 'stiff'", "stiffness"),
    # duplicates
    ("duplicate unit", ('+', '[units.hd]\nfmu = "x.fmu"\n'), "TOML syntax error", None),
    ("duplicate key", ('s', 'stop = 0.01', 'stop = 0.01\nstop = 0.02'), "TOML syntax error", "stop = 0.02"),
    ("input connected twice", ('+', '[[connections]]\nfrom = "hd.shaft_out_w"\nto = "hd.shaft_in_w"\n'),
     "input hd.shaft_in_w is connected twice (lines ", "[[bonds]]"),
    ("duplicate record variable", ('+', '[record]\nvariables = ["hd.deflection", "hd.deflection"]\n'),
     "names 'hd.deflection' twice", "variables"),
    ("duplicate unit in order", ('s', 'step = 1e-4', 'step = 1e-4\norder = ["motor", "hd", "hd"]'),
     "names unit 'hd' twice", "order"),
    # bad numbers
    ("negative step", ('s', 'step = 1e-4', 'step = -1e-4'), "step must be positive", "step = -1e-4"),
    ("zero step", ('s', 'step = 1e-4', 'step = 0'), "step must be positive", "step = 0"),
    ("stop before start", ('s', 'stop = 0.01', 'stop = -0.01'), "must be after start", "stop = -0.01"),
    ("stop equal to start", ('s', 'stop = 0.01', 'stop = 0.0'), "must be after start", "stop = 0.0"),
    ("nan step", ('s', 'step = 1e-4', 'step = nan'), "finite number", "step = nan"),
    ("infinite stop", ('s', 'stop = 0.01', 'stop = inf'), "finite number", "stop = inf"),
    ("step longer than the run", ('s', 'step = 1e-4', 'step = 1.0'), "shorter than one step", "step = 1.0"),
    ("absurd number of steps", ('s', 'step = 1e-4', 'step = 1e-15'), "steps from start to stop", "step = 1e-15"),
    ("step as a string", ('s', 'step = 1e-4', 'step = "1e-4"'), "must be a number", 'step = "1e-4"'),
    ("max_iterations 0", ('s', 'step = 1e-4', 'step = 1e-4\nmax_iterations = 0'), "at least 1", "max_iterations"),
    ("negative tolerance", ('s', 'step = 1e-4', 'step = 1e-4\ntolerance = -1e-6'), "must be positive",
     "tolerance"),
    ("theta out of range", ('s', 'step = 1e-4', 'step = 1e-4\ncoupling_theta = 2.0'), "in [0, 1]",
     "coupling_theta"),
    ("ecco min above max", ('s', 'step = 1e-4', 'step = 1e-4\necco_min_step = 1e-2\necco_max_step = 1e-3'),
     "below ecco_min_step", "ecco_max_step"),
    ("rate zero", ('s', 'step = 1e-4', 'step = 1e-4\nrates = { hd = 0 }'), "positive integer", "rates"),
    ("decimation zero", ('+', '[record]\ndecimation = 0\n'), "at least 1", "decimation"),
    ("decimation fractional", ('+', '[record]\ndecimation = 2.5\n'), "must be an integer", "decimation"),
    ("nan parameter", ('+', '[units.hd.parameters]\nstiffness = nan\n'), "finite number", "stiffness"),
    ("infinite parameter", ('+', '[units.hd.parameters]\nstiffness = -inf\n'), "finite number", "stiffness"),
    ("date parameter", ('+', '[units.hd.parameters]\nstiffness = 2024-01-01\n'), "number, string or boolean",
     "stiffness"),
    ("nan factor", ('+', '[[connections]]\nfrom = "motor.housing_tz"\nto = "hd.shaft_out_tau"\nfactor = nan\n'),
     "factor must be a finite number", "[[connections]]"),
    # unknown keys and wrong kinds of values
    ("unknown top-level key", ('+', '[experimnt]\nstop = 1.0\n'), "unknown key 'experimnt' in the scenario "
     "(did you mean 'experiment'?)", "[experimnt]"),
    ("unknown experiment key", ('s', 'step = 1e-4', 'step = 1e-4\nalgoritm = "jacobi"'),
     "did you mean 'algorithm'?", "algoritm"),
    ("unknown algorithm", ('s', 'step = 1e-4', 'step = 1e-4\nalgorithm = "gauss_seidel"'),
     "(did you mean 'gauss-seidel'?)", "algorithm"),
    ("unknown unit key", ('s', '[units.hd]\n', '[units.hd]\nfmuu = "x"\n'), "unknown key 'fmuu' in [units.hd]",
     "fmuu"),
    ("unknown connection key", ('+', '[[connections]]\nfrom = "motor.housing_tz"\nto = "hd.shaft_out_tau"\n'
                                     'gain = 2.0\n'), "unknown key 'gain' in a connection", "[[connections]]"),
    ("unknown bond key", ('s', 'to = "hd"', 'to = "hd"\ntype = "shaft"'), "unknown key 'type' in a bond",
     "[[bonds]]"),
    ("unknown bond kind", ('s', 'to = "hd"', 'to = "hd"\nkind = "hydraulic"'), "bond kind 'hydraulic' unknown",
     "[[bonds]]"),
    ("bond unit as a list", ('s', 'to = "hd"', 'to = ["hd"]'), "a bond needs to = \"unit name\"", "[[bonds]]"),
    ("unknown record key", ('+', '[record]\nvariable = ["hd.deflection"]\n'), "did you mean 'variables'?",
     "variable ="),
    ("unknown analysis key", ('+', '[analysis]\nsettle = 1.0\n'), "did you mean 'settle_time'?", "settle ="),
    ("bad analysis bands", ('+', '[analysis]\nbands = [[10, 1]]\n'), "f_lo < f_hi", "bands"),
    ("negative settle time", ('+', '[analysis]\nsettle_time = -1\n'), "settle_time must be", "settle_time"),
    ("missing requirement file", ('+', '[analysis]\nrequirement = "nowhere.toml"\n'), "requirement file not found",
     None),
    ("progress not a boolean", ('s', 'step = 1e-4', 'step = 1e-4\nprogress = "yes"'), "true or false", "progress"),
    ("order not a list", ('s', 'step = 1e-4', 'step = 1e-4\norder = "motor"'), "list of unit names", "order"),
    ("parameter_set not a string", ('s', '[units.hd]\n', '[units.hd]\nparameter_set = 3\n'),
     "parameter_set must be a file path", "parameter_set"),
    ("parameter_set missing", ('s', '[units.hd]\n', '[units.hd]\nparameter_set = "none.toml"\n'), "file not found",
     None),
    ("section without set", ('s', '[units.hd]\n', '[units.hd]\nparameter_section = "hd"\n'),
     "parameter_section needs parameter_set", "parameter_section"),
    ("nul in fmu path", ('s', 'HarmonicDrive.fmu"', 'Harmonic\\u0000Drive.fmu"'), "NUL character", "Harmonic"),
    ("missing fmu", ('s', 'HarmonicDrive.fmu', 'NoSuchUnit.fmu'), "not found", "NoSuchUnit.fmu"),
    ("no units", ('=', '[experiment]\nstop = 1.0\n'), "has no [units.NAME] table", None),
    ("units not a table", ('=', 'units = 3\n'), "has no [units.NAME] table", None),
    ("not TOML", ('=', 'this is = = not toml\n'), "TOML syntax error", "this is"),
]


def apply(base: str, change) -> str:
    op = change[0]
    if op == "+":
        return base + "\n" + change[1]
    if op == "s":
        assert change[1] in base, change
        return base.replace(change[1], change[2], 1)
    return change[1]


@pytest.mark.parametrize("case", SCENARIO_CASES, ids=[c[0] for c in SCENARIO_CASES])
def test_scenario_error_names_file_and_line_before_any_instantiation(tmp_path, all_fmus, case):
    _, change, message, needle = case
    text = apply(BASE.format(fmus=all_fmus), change)
    p = write(tmp_path, text)
    err = check(p)
    assert message in str(err), str(err)
    if message == "requirement file not found" or message == "file not found":
        assert err.file and Path(err.file).name in ("nowhere.toml", "none.toml")
        return
    assert err.file == str(p), str(err)
    assert str(err).startswith(f"{p}:" if needle else str(p))
    if needle is not None:
        assert err.line == line_of(text, needle), (str(err), err.line, line_of(text, needle))


def test_type_mismatch_real_to_integer(tmp_path, all_fmus):
    # a Harmonic Drive whose shaft_out_tau input is declared Integer
    src = all_fmus / "HarmonicDrive.fmu"
    xml = model_description(src)
    xml = re.sub(r'(name="shaft_out_tau"[^>]*?)variability="continuous"(.*?>\s*)<Real [^>]*/>',
                 r'\1variability="discrete"\2<Integer start="0"/>', xml, count=1, flags=re.S)
    rewrite_fmu(src, tmp_path / "HarmonicDrive.fmu", replace={"modelDescription.xml": xml.encode()})
    text = BASE.format(fmus=all_fmus).replace(f"{all_fmus}/HarmonicDrive.fmu", f"{tmp_path}/HarmonicDrive.fmu")
    text += '[[connections]]\nfrom = "motor.housing_tz"\nto = "hd.shaft_out_tau"\n'
    err = check(write(tmp_path, text))
    assert "type mismatch Real -> Integer" in str(err) and err.line == line_of(text, "[[connections]]")


def test_unconnected_input_without_a_value(tmp_path, all_fmus, monkeypatch):
    src = all_fmus / "HarmonicDrive.fmu"
    xml = model_description(src)
    xml = re.sub(r'(name="shaft_out_tau".*?<Real) start="[^"]*"', r"\1", xml, count=1, flags=re.S)
    rewrite_fmu(src, tmp_path / "HarmonicDrive.fmu", replace={"modelDescription.xml": xml.encode()})
    text = BASE.format(fmus=all_fmus).replace(f"{all_fmus}/HarmonicDrive.fmu", f"{tmp_path}/HarmonicDrive.fmu")
    # FMI 2.0 requires a start value on inputs: the model description check refuses the FMU ...
    err = check(write(tmp_path, text))
    assert f"units.hd: {tmp_path}/HarmonicDrive.fmu: modelDescription.xml fails the FMI schema" in str(err)
    assert 'Variable "shaft_out_tau"' in str(err) and "has no start value" in str(err)
    # ... and an FMU read without that check meets the system check: connect it or give it a value
    import fmpy

    monkeypatch.setattr("cosim.fmi.description.read_model_description",
                        lambda f, validate=True: fmpy.read_model_description(f, validate=False))
    err = check(write(tmp_path, text))
    assert "input hd.shaft_out_tau is not connected and has no start value" in str(err)
    assert err.line == line_of(text, "[units.hd]")
    System(load_scenario(write(tmp_path, text + "[units.hd.parameters]\nshaft_out_tau = 0.0\n", "ok.toml")))


@pytest.mark.parametrize("overrides, message", [
    ({"experiment.step": -1.0}, "step must be positive"),
    ({"experiment.stop": "soon"}, "expected a number"),
    ({"experiment.algorithm": "gauss_seidel"}, "did you mean 'gauss-seidel'?"),
    ({"experiment.stpo": 1.0}, "did you mean 'experiment.stop'?"),
    ({"experiment.max_iterations": 2.5}, "expected an integer"),
    ({"hd.stiffness": float("nan")}, "finite number"),
    ({"hdd.stiffness": 1.0}, "did you mean 'hd'?"),
    ({"stiffness": 1.0}, "must be 'unit.parameter'"),
])
def test_overrides_are_checked_like_the_file(tmp_path, all_fmus, overrides, message):
    p = write(tmp_path, BASE.format(fmus=all_fmus))
    with pytest.raises(InputError) as info:
        load_scenario(p, overrides)
    assert message in str(info.value) and "\n" not in str(info.value)


def test_cli_bad_scenarios_exit_2_with_one_line(tmp_path, all_fmus):
    cases = [
        (BASE.format(fmus=all_fmus).replace("step = 1e-4", "step = -1e-4"), [], "step must be positive", 4),
        (BASE.format(fmus=all_fmus) + '[units.hd.parameters]\nstifness = 1.0\n', [], "did you mean 'stiffness'",
         BASE.count("\n") + 2),
        (BASE.format(fmus=all_fmus), ["--set", "experiment.stop=abc"], "expected a number", None),
        (BASE.format(fmus=all_fmus), ["--algorithm", "leapfrog"], "choose from", None),
        (BASE.format(fmus=all_fmus), ["--step", "nan"], "finite number", None),
        (BASE.format(fmus=all_fmus), ["--bogus"], "unrecognized arguments", None),
    ]
    for i, (text, extra, message, line) in enumerate(cases):
        p = write(tmp_path, text, f"c{i}.toml")
        cmd = [sys.executable, "-m", "cosim", "run", str(p), "-o", str(tmp_path / f"o{i}"), "--no-progress"] + extra
        r = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
        lines = r.stderr.strip().splitlines()
        assert r.returncode == 2, (cmd, r.stderr)
        assert len(lines) == 1 and lines[0].startswith("error: ") and message in lines[0], r.stderr
        assert "Traceback" not in r.stderr
        if line is not None:
            assert f"{p}:{line}:" in lines[0]
        assert not (tmp_path / f"o{i}").exists()


# --- records ---------------------------------------------------------------------------
SIDECAR = """\
[test]
description = "unit test record"
configuration = "breadboard"
channels = { Tz = "N.m" }
sampling_rate = 1000.0
drive_time_at_first_sample = 3.0
axis = "z"
extra_key_kept = "yes"

[operating_point]
mode = "microstep"
microsteps = 16
peak_current = 0.4
step_rate = 50.0
direction = 1
temperature = 20.0

[facility]
torque_noise_floor = 1e-4
"""


def csv_text(n: int = 6, fs: float = 1000.0) -> str:
    rows = "".join(f"{k / fs:.6f},{0.01 * k:.6e}\n" for k in range(n))
    return "time,Tz\n" + rows


def rec(tmp_path: Path, text: str, sidecar: str | None = None, name: str = "R") -> Path:
    p = tmp_path / f"{name}.csv"
    p.write_bytes(text.encode() if isinstance(text, str) else text)
    if sidecar is not None:
        (tmp_path / f"{name}.toml").write_text(sidecar)
    return p


def rec_error(path: Path, required: bool = False) -> InputError:
    with pytest.raises(InputError) as info:
        read_record(path, require_sidecar=required)
    assert "\n" not in str(info.value)
    return info.value


def test_good_record_loads_and_keeps_unknown_sidecar_keys(tmp_path):
    r = read_record(rec(tmp_path, csv_text(), SIDECAR), require_sidecar=True)
    assert abs(r.fs - 1000.0) < 1e-6 and r.sidecar["test"]["extra_key_kept"] == "yes"
    bom = read_record(rec(tmp_path, "\ufeff" + csv_text(), None, "bom"))  # Excel's byte order mark
    assert list(bom.channels) == ["Tz"]


CSV_CASES = [
    ("empty file", "", "empty file", 1),
    ("header only (empty channels)", "time,Tz\n", "0 sample(s)", None),
    ("one sample", "time,Tz\n0,1\n", "1 sample(s)", 2),
    ("no time column", "t,Tz\n0,1\n0.001,2\n", "first column must be 'time'", 1),
    ("no channel", "time\n0\n0.001\n", "no channel columns", 1),
    ("empty column name", "time,,Tz\n0,1,2\n0.001,1,2\n", "column 2 of the header has no name", 1),
    ("duplicate column", "time,Tz,Tz\n0,1,2\n0.001,1,2\n", "duplicate column name 'Tz'", 1),
    ("missing value", csv_text().replace("0.003000,3.000000e-02", "0.003000"), "expected 2 values, got 1", 5),
    ("extra value", csv_text().replace("0.003000,3.000000e-02", "0.003000,1,2"), "expected 2 values, got 3", 5),
    ("not a number", csv_text().replace("3.000000e-02", "3,0e-02x"), "expected 2 values", 5),
    ("text value", csv_text().replace("3.000000e-02", "abc"), "Tz: not a number: 'abc'", 5),
    ("empty value", csv_text().replace("3.000000e-02", ""), "Tz: not a number: ''", 5),
    ("NaN", csv_text().replace("3.000000e-02", "nan"), "Tz is nan (NaN/Inf not allowed)", 5),
    ("NaN in time", csv_text().replace("0.003000,", "NaN,"), "time is nan", 5),
    ("Inf", csv_text().replace("3.000000e-02", "-inf"), "Tz is -inf", 5),
    ("overflow", csv_text().replace("3.000000e-02", "1e999"), "Tz is inf", 5),
    ("time not increasing", csv_text().replace("0.003000", "0.002000"), "time is not increasing", 5),
    ("time going back", csv_text().replace("0.003000", "0.001000"), "time is not increasing", 5),
    ("non-uniform time", csv_text().replace("0.003000", "0.003100"), "not uniformly sampled", 5),
    ("blank lines keep line numbers", csv_text().replace("0.003000", "\n\n0.003100"), "not uniformly", 7),
    ("unterminated quote", csv_text().replace("0.003000", '"0.003000'), "malformed CSV", None),
]


@pytest.mark.parametrize("case", CSV_CASES, ids=[c[0] for c in CSV_CASES])
def test_record_errors_name_file_and_line(tmp_path, case):
    _, text, message, line = case
    p = rec(tmp_path, text)
    err = rec_error(p)
    assert message in str(err) and err.file == str(p), str(err)
    if line is not None:
        assert err.line == line, str(err)
        assert str(err).startswith(f"{p}:{line}: ")


def test_binary_and_nul_records(tmp_path):
    err = rec_error(rec(tmp_path, b"time,Tz\n0,\xff\xfe\n"))
    assert "not a UTF-8 text CSV file" in str(err)
    err = rec_error(rec(tmp_path, "time,Tz\n0,1\n0.001,\x002\n", name="nul"))
    assert "not a number" in str(err) and err.line == 3
    assert "record file not found" in str(rec_error(tmp_path / "absent.csv"))


SIDECAR_CASES = [
    ("missing section", SIDECAR.split("[operating_point]")[0], True, "missing section [operating_point]", None),
    ("missing key", SIDECAR.replace("peak_current = 0.4\n", ""), True, "missing key operating_point.peak_current",
     "[operating_point]"),
    ("missing sampling rate", SIDECAR.replace("sampling_rate = 1000.0\n", ""), True, "missing key test.sampling_rate",
     "[test]"),
    ("section not a table", "facility = 3\n" + SIDECAR.replace("[facility]\n", "").replace(
        "torque_noise_floor = 1e-4\n", ""), False, "[facility] must be a table", "facility = 3"),
    ("rate as a string", SIDECAR.replace("1000.0", '"1 kHz"'), False, "test.sampling_rate must be a positive number",
     "sampling_rate"),
    ("negative rate", SIDECAR.replace("1000.0", "-1000.0"), False, "must be a positive number", "sampling_rate"),
    ("unknown mode", SIDECAR.replace('"microstep"', '"halfstep"'), False, "operating_point.mode must be microstep",
     "mode ="),
    ("fractional microsteps", SIDECAR.replace("microsteps = 16", "microsteps = 16.5"), False,
     "microsteps must be a positive integer", "microsteps"),
    ("direction", SIDECAR.replace("direction = 1", "direction = 2"), False, "direction must be 1 or -1",
     "direction"),
    ("temperature in kelvin", SIDECAR.replace("temperature = 20.0", "temperature = 293.15"), False,
     "operating_point.temperature must be a temperature in degC within the motor model's range", "temperature"),
    ("temperature far off", SIDECAR.replace("temperature = 20.0", "temperature = 400.0"), False,
     "[-150, 250]", "temperature"),
    ("wrong unit", SIDECAR.replace('Tz = "N.m"', 'Tz = "N"'), False, "channel 'Tz' has unit 'N', expected 'N.m'",
     "channels"),
    ("unit not a string", SIDECAR.replace('Tz = "N.m"', "Tz = 1"), False, "test.channels must be a table",
     "channels"),
    ("channel not in CSV", SIDECAR.replace('Tz = "N.m"', 'Tz = "N.m", Fx = "N"'), False,
     "declares channel 'Fx' that the CSV does not have", "channels"),
    ("rate disagrees", SIDECAR.replace("1000.0", "2000.0"), False, "disagrees with the time column",
     "sampling_rate"),
    ("TOML syntax", SIDECAR.replace("axis = \"z\"", "axis = = z"), False, "TOML syntax error", "axis"),
]


@pytest.mark.parametrize("case", SIDECAR_CASES, ids=[c[0] for c in SIDECAR_CASES])
def test_sidecar_errors_name_file_and_line(tmp_path, case):
    _, side, required, message, needle = case
    p = rec(tmp_path, csv_text(), side)
    err = rec_error(p, required)
    side_path = str(p.with_suffix(".toml"))
    assert message in str(err) and err.file == side_path, str(err)
    if needle is not None:
        assert err.line == line_of(side, needle), (str(err), line_of(side, needle))


def test_missing_sidecar_only_when_required(tmp_path):
    p = rec(tmp_path, csv_text())
    assert read_record(p).sidecar == {}
    assert "sidecar TOML file not found" in str(rec_error(p, required=True))


def test_cli_bad_records_exit_2_with_one_line(tmp_path):
    cases = [
        (["analyze", str(rec(tmp_path, csv_text().replace("3.000000e-02", "nan"), None, "a"))], "Tz is nan"),
        (["analyze", str(rec(tmp_path, "", None, "b"))], "empty file"),
        (["analyze", str(rec(tmp_path, csv_text(64), None, "c")), "--bands", "[[1,"], "not JSON"),
        (["analyze", str(tmp_path / "absent.csv")], "record file not found"),
    ]
    for args, message in cases:
        r = subprocess.run([sys.executable, "-m", "cosim", *args, "-o", str(tmp_path / "out"), "--no-figures"],
                           capture_output=True, text=True, cwd=ROOT)
        lines = r.stderr.strip().splitlines()
        assert r.returncode == 2, r.stderr
        assert len(lines) == 1 and lines[0].startswith("error: ") and message in lines[0], r.stderr


def test_measured_record_of_the_test_team_loads():
    measured = Path(__file__).resolve().parents[1] / "examples" / "measured" / "E1.csv"
    r = read_record(measured, require_sidecar=True)
    assert abs(r.fs - 2000.0) < 1e-6 and "Tz" in r.channels


@pytest.mark.parametrize("fs", [3000.0, 6000.0, 1024.0])
def test_time_printed_to_the_microsecond_is_uniform_at_rates_that_are_not_a_whole_number_of_it(tmp_path, fs):
    """A facility that prints time to 1 us writes steps of 333 and 334 us at 3000 Hz: uniform sampling
    rounded by the print (up to 1 % of a step), with the rate read from the record's span, not from the
    median step (3003 Hz).  A sample that is missing is still refused."""
    t = np.arange(int(2 * fs)) / fs
    text = "time,Tz\n" + "".join(f"{ti:.6f},{1e-3 * np.sin(40 * ti):.6e}\n" for ti in t)
    path = tmp_path / "rec.csv"
    path.write_text(text)
    rec = read_record(path)
    assert rec.fs == pytest.approx(fs, rel=1e-6)
    gap = text.splitlines(keepends=True)
    del gap[100]  # one sample lost at line 100 of the file
    path.write_text("".join(gap))
    with pytest.raises(InputError, match="not uniformly sampled") as err:
        read_record(path)
    assert err.value.line == 101  # the sample after the gap
