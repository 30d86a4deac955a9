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
    ("motor.inductance=-1", "StepperMotor: inductance must be positive, got -1.0"),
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
