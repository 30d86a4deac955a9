"""What made a result is recorded (results.meta.json, report.json, DoE run folders), and ``--set``
routes unit parameters and the experiment, analysis and record sections, each checked before the
run (cosim/model/overrides.py, cosim/analysis/provenance.py)."""

from __future__ import annotations

import hashlib
import json
import textwrap

import pytest
from conftest import ROOT

from cosim.cli import main
from cosim.errors import InputError
from cosim.fmi.description import read_description
from cosim.model.scenario import load_scenario

BREADBOARD = ROOT / "scenarios" / "breadboard.toml"


@pytest.fixture(scope="module")
def overridden_run(tmp_path_factory, all_fmus):
    """A 0.05 s breadboard run with a unit, an analysis, a record and an experiment override."""
    out = tmp_path_factory.mktemp("record") / "run"
    rc = main(["run", str(BREADBOARD), "-o", str(out), "--fmu-dir", str(all_fmus), "--stop", "0.05",
               "--no-progress", "--no-figures", "--set", "motor.temperature=40", "--set", "analysis.settle_time=0.02",
               "--set", "record.decimation=5"])
    assert rc == 0
    return out, all_fmus


def test_every_override_is_recorded_as_given_and_applied(overridden_run):
    out, fmus = overridden_run
    meta = json.loads((out / "results.meta.json").read_text())
    report = json.loads((out / "report.json").read_text())
    assert report["run"]["overrides"] == meta["overrides"]
    by_key = {o["key"]: o for o in meta["overrides"]}
    assert set(by_key) == {"motor.temperature", "analysis.settle_time", "record.decimation", "experiment.stop"}
    temp = by_key["motor.temperature"]
    # given as typed (an integer), applied as the FMU's Real, with the variable it sets and its unit
    assert temp["given"] == "--set motor.temperature=40"
    assert temp["value"] == 40.0 and isinstance(temp["value"], float)
    assert (temp["instance"], temp["variable"], temp["unit"], temp["type"], temp["causality"]) == \
        ("motor", "temperature", "degC", "Real", "parameter")
    assert by_key["experiment.stop"] == {"key": "experiment.stop", "given": "--stop 0.05", "section": "experiment",
                                         "value": 0.05, "unit": "s"}
    assert meta["settle_time"] == {"value": 0.02, "unit": "s", "source": "--set"}
    assert meta["record"]["decimation"] == 5 and meta["decimation"] == 5
    for dist in ("cosim", "python", "fmpy", "numpy"):
        assert meta["versions"][dist], dist
    for name, unit in meta["units"].items():
        fmu = fmus / f"{unit['model']}.fmu"
        assert unit["sha256"] == hashlib.sha256(fmu.read_bytes()).hexdigest(), name
        assert unit["guid"] == read_description(fmu).guid
    assert meta["scenario_sha256"] == hashlib.sha256(BREADBOARD.read_bytes()).hexdigest()


def test_analysis_and_record_overrides_take_effect(overridden_run):
    out, _ = overridden_run
    analysis = json.loads((out / "report.json").read_text())["analysis"]
    assert analysis["meta"]["settle_time_s"] == 0.02  # the scenario file says 1.0 s
    rows = (out / "results.csv").read_text().splitlines()[1:]
    assert len(rows) == 500 // 5 + 1  # 0.05 s of 1e-4 s steps, every 5th recorded, plus t = 0


@pytest.mark.parametrize("option, names", [
    ("analysis.setle_time=1", ["analysis.setle_time", "did you mean 'settle_time'?"]),
    ("analysis.window=2", ["analysis.window", "analysis.settle_time, analysis.bands"]),
    ("analysis.settle_time=-1", ["analysis.settle_time", "seconds >= 0"]),
    ("analysis.bands=[[10,1]]", ["analysis.bands", "0 <= f_lo < f_hi"]),
    ("analysis.requirement=nowhere.toml", ["analysis.requirement", "requirement file not found"]),
    ("record.decimation=0", ["record.decimation", "integer >= 1"]),
    ("record.variables=motr.coil1_i", ["record.variables", "did you mean 'motor'?"]),
    ("motor.temperatur=40", ["motor.temperatur", "StepperMotor.fmu", "did you mean 'temperature'?"]),
])
def test_a_bad_override_exits_2_naming_it_before_the_run(tmp_path, all_fmus, capsys, option, names):
    out = tmp_path / "o"
    rc = main(["run", str(BREADBOARD), "-o", str(out), "--fmu-dir", str(all_fmus), "--stop", "0.01",
               "--no-progress", "--set", option])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and err[0].startswith("error: override "), err
    for name in names:
        assert name in err[0], err
    assert not out.exists() and not list(tmp_path.glob("o.*"))  # refused before the run: nothing written


def test_settle_time_source_is_recorded_for_the_file_and_the_derived_rule(tmp_path):
    from cosim.analysis.provenance import provenance
    from cosim.model.steady_start import derived_settle_time

    assert provenance(load_scenario(BREADBOARD))["settle_time"] == {"value": 1.0, "unit": "s", "source": "scenario"}
    text = BREADBOARD.read_text().replace("settle_time = 1.0", "")
    p = tmp_path / "no_settle.toml"
    p.write_text(text)  # its relative paths are taken from its own folder (README): now tmp_path
    with pytest.raises(InputError, match=f"{tmp_path}/params/septa24_nominal.toml: file not found"):
        load_scenario(p)
    p.write_text(text.replace('"../build/', f'"{ROOT}/build/').replace('"params/', f'"{ROOT}/scenarios/params/')
                 .replace('"requirements/', f'"{ROOT}/scenarios/requirements/'))
    sc = load_scenario(p)
    rec = provenance(sc)["settle_time"]
    assert rec["source"] == "derived" and rec["value"] == pytest.approx(derived_settle_time(sc)) and rec["value"] > 0


def test_doe_runs_record_what_made_them_and_set_overrides_the_doe_analysis(tmp_path, all_fmus, capsys):
    doe = tmp_path / "doe.toml"
    doe.write_text(textwrap.dedent(f"""
        scenario = "{ROOT}/scenarios/motor_fixed_load_microstep.toml"
        design = "full_factorial"
        [base]
        experiment.stop = 0.12
        [[factor]]
        parameter = "motor.temperature"
        levels = [20.0, 60.0]
        [analysis]
        channels = ["Tz"]
        bands = [[0, 50], [50, 500]]
        settle_time = 0.05
    """))
    rc = main(["doe", str(doe), "-o", str(tmp_path / "out"), "--fmu-dir", str(all_fmus), "--workers", "1",
               "--no-progress", "--no-figures", "--set", "analysis.settle_time=0.04"])
    assert rc == 0, capsys.readouterr()
    rep = json.loads((tmp_path / "out" / "runs" / "0001" / "report.json").read_text())
    prov = rep["provenance"]
    assert prov["settle_time"] == {"value": 0.04, "unit": "s", "source": "--set"}
    assert rep["analysis"]["meta"]["settle_time_s"] == 0.04
    temp = next(o for o in prov["overrides"] if o["key"] == "motor.temperature")
    assert temp["value"] == 60.0 and temp["unit"] == "degC"
    assert all(f["sha256"] and f["guid"] for f in prov["fmus"].values())
    header = (tmp_path / "out" / "summary.csv").read_text().splitlines()[0].split(",")
    assert "motor.temperature [degC]" in header and "Tz_rms [N.m]" in header
    assert "Tz_0-50Hz_peak [N.m]" in header and "run" in header and "status" in header


def test_overrides_api_keeps_the_given_text_and_refuses_a_section_typo():
    from cosim.model.overrides import parse_set

    values, given = parse_set(["motor.temperature=40", "analysis.bands=[[1, 10]]", "sade.mode=microstep"])
    assert values == {"motor.temperature": 40, "analysis.bands": [[1, 10]], "sade.mode": "microstep"}
    assert given["analysis.bands"] == "--set analysis.bands=[[1, 10]]"
    with pytest.raises(InputError, match="unknown unit 'analysys'.*section: experiment, analysis, record"):
        load_scenario(BREADBOARD, {"analysys.settle_time": 1.0})
