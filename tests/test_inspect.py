"""``cosim inspect FMU|SCENARIO``: plain text and ``--json`` (cosim/fmi/inspection.py, cosim/model/inspection.py)."""

from __future__ import annotations

import json

from conftest import ROOT

from cosim.cli import main
from cosim.fmi.description import read_description
from cosim.model.scenario import load_scenario

FLIGHT = ROOT / "scenarios" / "septa24_flight_microstep.toml"


def test_inspect_an_fmu(all_fmus, capsys):
    fmu = all_fmus / "StepperMotor.fmu"
    desc = read_description(fmu)
    assert main(["inspect", str(fmu)]) == 0
    text = capsys.readouterr().out
    assert "StepperMotor (FMI 2.0, co-simulation)" in text and desc.guid in text
    assert "platforms    linux64" in text and "default experiment: start 0 s, stop 1 s, step 0.0001 s" in text
    row = next(ln.split() for ln in text.splitlines() if ln.split()[:1] == ["temperature"])
    assert row[:6] == ["temperature", "parameter", "fixed", "Real", "degC", "20"]
    assert main(["inspect", str(fmu), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert [v["name"] for v in info["variables"]] == [v.name for v in desc.md.modelVariables]
    temp = next(v for v in info["variables"] if v["name"] == "temperature")
    assert (temp["causality"], temp["variability"], temp["type"], temp["unit"], temp["start"]) == \
        ("parameter", "fixed", "Real", "degC", 20.0)
    assert info["default_experiment"]["step_s"] == 1e-4 and "linux64" in info["platforms"]


def test_inspect_a_scenario(all_fmus, capsys):
    args = ["inspect", str(FLIGHT), "--fmu-dir", str(all_fmus), "--set", "motor.temperature=55"]
    assert main(args + ["--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    sc = load_scenario(FLIGHT)
    assert list(info["units"]) == list(sc.units)
    motor = {p["name"]: p for p in info["units"]["motor"]["parameters"]}
    assert motor["temperature"]["unit"] == "degC" and motor["temperature"]["start"] == 20.0
    assert motor["temperature"]["nominal"] == 55 and motor["temperature"]["source"] == "scenario"
    assert motor["resistance"]["nominal"] == sc.units["motor"].parameters["resistance"]
    assert motor["steady_speed"]["source"] == "steady start"  # derived by the steady start (initial_state)
    assert len(info["bonds"]) == 5 and {b["kind"] for b in info["bonds"]} == {"electrical", "mechanical"}
    assert {"from": "motor.housing_tz", "to": "loads.housing_tz_1"}.items() <= info["connections"][0].items()
    assert info["analysis"]["settle_time"] == 1.0 and info["settle_time_source"] == "scenario"
    assert "settle_time" in info["set_keys"]["analysis"] and "decimation" in info["set_keys"]["record"]
    assert "rest | steady" in info["set_keys"]["experiment"]["initial_state"]
    assert main(args) == 0
    text = capsys.readouterr().out
    assert "unit motor:" in text and "motor.temperature" in text and "--set also accepts:" in text
    assert "the 3 tau rule" in text and "analysis.settle_time" in text


def test_inspect_a_scenario_whose_fmu_is_missing_exits_2(tmp_path, capsys):
    p = tmp_path / "s.toml"
    p.write_text('[experiment]\nstop = 1.0\n[units.a]\nfmu = "missing.fmu"\n')
    assert main(["inspect", str(p)]) == 2
    out = capsys.readouterr()
    assert "unit a:" in out.out and out.err.startswith("error: unit 'a':") and "missing.fmu" in out.err
