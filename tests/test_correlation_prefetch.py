"""With parallel workers the loop runs what it already knows beside the run it waits for
(``Settings.prefetch``): the identification's sensitivity runs beside the baseline, and the joint
refit's beside an accepted candidate's verification run.  Each refit then finds its sensitivity runs
made; only its chord steps (which need the fit) are new."""

from __future__ import annotations

import pytest

import cosim.correlation.identify as identify
from cosim.correlation import Settings, correlate
from cosim.testbench import TestPoint, make_record

pytestmark = pytest.mark.slow  # one short correlation on two workers


def test_the_stages_sensitivity_runs_are_made_beside_the_runs_they_wait_for(tmp_path, all_fmus, monkeypatch):
    rec = make_record(tmp_path / "rec", TestPoint(duration=2.0, drive_time=0.5), hidden={"sade.offset_coil1": 0.008},
                      off_nominal={"motor.torque_constant": 0.95}, fmu_dir=all_fmus)
    calls: list[tuple[int, int]] = []  # per batch of the stage: runs asked, runs not made yet
    real = identify.run_batch

    def spy(requests):
        new = {r._key(p, d) for r, p, d in requests if r._key(p, d) not in r.cache}
        calls.append((len(requests), len(new)))
        real(requests)

    monkeypatch.setattr(identify, "run_batch", spy)
    rep = correlate(rec, tmp_path / "out", fmu_dir=all_fmus, figures=False,
                    settings=Settings(fit_window=0.0, workers=2, max_rounds=1))
    assert [e["name"] for e in rep["effects_added"]] == ["phase_current_offset"], rep["log"]
    assert any("joint refit with phase_current_offset" in line for line in rep["log"]), rep["log"]
    sensitivity = [c for c in calls if c[0] > 1]  # the chord steps and verifications are single runs
    assert len(sensitivity) >= 2, calls  # the identification's and the joint refit's
    assert all(new == 0 for _, new in sensitivity), calls
