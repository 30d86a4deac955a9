"""The ringing check in a DoE run (issue 16): a DoE run's report carries the stationarity check of
``cosim run``'s ``report.json`` (``analysis.meta.warnings``), and ``summary.json`` counts the runs that ring.

Signals: the flight chain's Tz at the paper's DoE point, reduced to its two low lines: the detent
line (2.8 Hz, 0.04 N.m, stationary) and the array mode from rest (1.06 Hz, 0.5 N.m, time constant
30 s).  Over a 9 s window (1 s settling of 10 s) the halves' centres are 4.5 s apart: the free mode
changes by exp(-4.5/30) - 1 = -13.9 %, above the 5 % tolerance.
"""

from __future__ import annotations

import json
import math
import textwrap

import numpy as np
import pytest
from conftest import ROOT

from cosim.analysis.report import write_analysis
from cosim.doe import DoeOptions, run_doe
from cosim.engine.execution import RunResult
from cosim.pipeline import analyse

BANDS = [(0.0, 5.0), (5.0, 20.0)]
SETTLE = 1.0  # s


def tz(decaying: bool) -> tuple[np.ndarray, np.ndarray]:
    """Time (s) and Tz (N.m): the detent line, plus the array mode ringing down when ``decaying``."""
    t = np.arange(0.0, 10.0, 1e-3)
    x = 0.04 * np.sin(2 * math.pi * 2.8 * t)
    if decaying:
        x = x + 0.5 * np.exp(-t / 30.0) * np.sin(2 * math.pi * 1.06 * t)
    return t, x


def run_result(decaying: bool) -> RunResult:
    t, x = tz(decaying)
    return RunResult(time=t, columns=["loads.Tz"], data=x[:, None], completed=True, stop_reason="stop time")


def test_doe_run_analysis_carries_the_ringing_check_of_cosim_run(tmp_path):
    settings = (BANDS, None, SETTLE, ["Tz"])
    steady = analyse(run_result(False), settings).report["meta"]
    assert steady["ringing"] == [] and steady["warnings"] == []
    rest = analyse(run_result(True), settings).report["meta"]
    assert len(rest["ringing"]) == 1 and rest["ringing"][0]["f_lo"] == 0.0
    assert rest["ringing"][0]["change"] == pytest.approx(math.exp(-4.5 / 30.0) - 1.0, abs=0.01)
    # what cosim run writes in report.json for the same samples (cosim.analysis.report.write_analysis)
    t, x = tz(True)
    run = write_analysis(t, {"Tz": x}, tmp_path, BANDS, None, SETTLE, figures=False)
    assert rest["warnings"] == run["meta"]["warnings"]
    assert rest["ringing"] == run["meta"]["ringing"]


def synthetic_run(task: dict, env) -> dict:
    """Task function of a sweep: run 1 rings (the array mode from rest), the others are stationary;
    the analysis is the DoE's own (cosim.pipeline.analyse)."""
    ana = analyse(run_result(task["run_id"] == 1), task["analysis"], spectra=True)
    return {"run_id": task["run_id"], "status": "ok", "error": None, "worker": "test", "wall_time_s": 0.0,
            "report": {"run": task["run_id"], "parameters": task["values"], "analysis": ana.report},
            "spectra": ana.spectra}


def test_summary_counts_the_runs_that_ring(tmp_path, all_fmus):
    doe = tmp_path / "doe.toml"
    doe.write_text(textwrap.dedent(f"""
        scenario = "{ROOT}/scenarios/motor_fixed_load_microstep.toml"
        design = "full_factorial"
        [[factor]]
        parameter = "motor.inductance"
        levels = [0.020, 0.021, 0.022]
        [analysis]
        channels = ["Tz"]
        bands = [[0, 5], [5, 20]]
        settle_time = {SETTLE}
    """))
    out = tmp_path / "out"
    res = run_doe(doe, out, DoeOptions(workers=0, progress=False, figures=False, fmu_dir=all_fmus,
                                       run=synthetic_run))
    expected = {"runs_checked": 3, "runs_with_warnings": [1], "warnings": 1, "bands": {"Tz 0-5Hz": 1}}
    assert res.ringing == expected
    assert json.loads((out / "summary.json").read_text())["ringing"] == expected
    report = json.loads((out / "runs" / "0001" / "report.json").read_text())
    assert "not stationary" in report["analysis"]["meta"]["warnings"][0]
    # a resumed sweep reads the check back from the runs' report.json
    again = run_doe(doe, out, DoeOptions(workers=0, resume=True, progress=False, figures=False, fmu_dir=all_fmus,
                                         run=synthetic_run))
    assert again.ran == [] and again.ringing == expected
