"""A unit that refuses its parameters says why, in its own words, with exit status 2.

It used to print "fmi2ExitInitializationMode failed ...: unknown error" (pythonfmu's generic
fatal message hid the model's own error message) and exit with status 1, as for a failure in the
middle of a run.
"""

from __future__ import annotations

import pytest
from conftest import ROOT

from cosim.cli import main
from cosim.errors import UnitFailure, UnitRefused
from cosim.model.scenario import load_scenario, use_fmu_dir
from cosim.pipeline import simulate


@pytest.mark.parametrize("override, words", [
    ("sade.mode=bogus", "Sade: mode 'bogus' is not valid; choose one of: microstep, fullstep_current"),
    ("motor.inductance=0", "StepperMotor: inductance must be positive, got 0.0"),  # inside min 0: the FMU says
])
def test_refused_parameter_exit_2_with_the_units_words(all_fmus, tmp_path, capsys, override, words):
    out = tmp_path / "o"
    code = main(["run", str(ROOT / "scenarios" / "breadboard.toml"), "-o", str(out), "--stop", "0.01",
                 "--set", override, "--fmu-dir", str(all_fmus), "--no-progress"])
    err = capsys.readouterr().err
    assert code == 2, err
    assert words in err and "unknown error" not in err
    assert err.count("\n") == 1 and "breadboard.toml" in err
    assert not out.exists() and not list(tmp_path.glob("o.*"))  # nothing was written


def test_refusal_is_still_a_unit_failure(all_fmus):
    sc = load_scenario(ROOT / "scenarios" / "breadboard.toml", {"experiment.stop": 0.01, "sade.mode": "bogus"})
    use_fmu_dir(sc, all_fmus)
    with pytest.raises(UnitRefused) as info:
        simulate(sc)
    assert isinstance(info.value, UnitFailure) and info.value.unit == "sade"


@pytest.mark.parametrize("override, words", [
    ("motor.inductance=-1", "units.motor.inductance: -1 is below its declared min 0 H (StepperMotor.fmu)"),
    ("sade.microsteps=512", "units.sade.microsteps: 512 is above its declared max 256 (Sade.fmu)"),
    ("sade.peak_current=-3", "units.sade.peak_current: -3 is below its declared min 0 A"),
])
def test_value_outside_the_fmus_declared_range_is_refused_before_the_run(all_fmus, tmp_path, capsys, override,
                                                                         words):
    code = main(["run", str(ROOT / "scenarios" / "breadboard.toml"), "-o", str(tmp_path / "o"), "--stop", "0.01",
                 "--set", override, "--fmu-dir", str(all_fmus), "--no-progress"])
    err = capsys.readouterr().err
    assert code == 2 and words in err, err
    assert not (tmp_path / "o").exists()


def test_doe_level_outside_the_declared_range_is_refused_at_plan(all_fmus, tmp_path):
    from cosim.doe.plan import plan_doe
    from cosim.errors import InputError

    doe = tmp_path / "bad.toml"
    doe.write_text(f"""scenario = "{ROOT / 'scenarios' / 'breadboard.toml'}"
design = "full_factorial"

[[factor]]
parameter = "sade.peak_current"
levels = [0.4, -3.0]
""")
    with pytest.raises(InputError, match=r"bad.toml:5: factor sade.peak_current: run 1 sets -3.0, outside the "
                                         r"declared range \[0, inf\]"):
        plan_doe(doe, fmu_dir=all_fmus)
