"""`cosim correlate` reports each phase and round as it ends: model runs so far and the best dBIC so far
(cosim.correlation.loop.Progress, given to a callback; the command line prints it)."""

from __future__ import annotations

import pytest

from cosim.correlation import Progress, Settings, correlate
from cosim.testbench import TestPoint, make_record

pytestmark = pytest.mark.slow  # one short correlation: about 35 s with one worker


def test_progress_per_phase_with_runs_and_best_dbic(tmp_path, all_fmus):
    rec = make_record(tmp_path / "rec", TestPoint(duration=2.0, drive_time=0.5), hidden={"sade.offset_coil1": 0.008},
                      fmu_dir=all_fmus)
    seen: list[Progress] = []
    rep = correlate(rec, tmp_path / "out", fmu_dir=all_fmus, figures=False, progress=seen.append,
                    settings=Settings(fit_window=0.0, workers=1, max_rounds=1, identify=False))
    assert [p.phase for p in seen] == ["baseline", "transfer error", "round 1"]
    runs = [p.runs for p in seen]
    assert runs == sorted(runs) and runs[0] >= 1 and runs[-1] == rep["model_runs"]
    assert seen[0].best_dbic is None and "nothing kept yet" in seen[0].line()
    added = rep["effects_added"]
    assert [e["name"] for e in added] == ["phase_current_offset"]
    assert seen[-1].best_dbic == pytest.approx(added[0]["delta_bic"]) and seen[-1].best_dbic < -6.0
    line = seen[-1].line()
    assert line.startswith(f"correlate: round 1 done, {rep['model_runs']} model runs, ") and "best dBIC so far" in line
