"""Joint correlation of test campaigns on emulated hardware (records our FMUs did not make).

The campaigns are those of ``benchmarks/campaign_benchmark.py`` (one hardware emulated by
:mod:`cosim.testbench.emulator`, off its datasheet, with modelling choices of its own):

- two operating points where one record alone adds a false effect (at 8 microsteps, 0.3 A, 80/s a
  torque harmonic wins over the true phase-current offset: leave-one-record-out benchmark,
  docs/correlation.md); jointly the offset must be found within 25 % and nothing else added;
- three operating points, one of which puts the gain imbalance's 2 f_e line on the output-body
  resonance, with a facility tone at one frequency in every record: the gain error within 25 %,
  nothing else added, and the tone listed as a fixed tone in every record, never fitted.
"""

from __future__ import annotations

import sys

import numpy as np
import pytest
from conftest import ROOT

sys.path.insert(0, str(ROOT / "benchmarks"))
import campaign_benchmark as cb  # noqa: E402
import correlation_benchmark as bench  # noqa: E402

from cosim.correlation import Settings, correlate  # noqa: E402

pytestmark = pytest.mark.slow


def _campaign(name: str) -> dict:
    return next(c for c in cb.plan() if c["name"] == name)


def _correlate(cases: list[dict], tmp_path, fmu_dir) -> dict:
    recs = [bench.emulate_case(c, tmp_path, f"rec{c['index']:02d}") for c in cases]
    return correlate(recs, tmp_path / "joint", settings=Settings(fit_window=0.0, workers=2), fmu_dir=fmu_dir,
                     figures=True)


def _check_effects(cases: list[dict], rep: dict) -> None:
    for case, own in zip(cases, rep["per_record"], strict=True):
        s = bench.score(case, own)
        assert not s["false"], (s["false"], "\n".join(rep["log"]))
        for eff, r in s["effects"].items():
            assert r["found"] and r["sized"], (eff, r, "\n".join(rep["log"]))


def test_two_operating_points_find_the_offset_one_record_alone_mistakes(tmp_path, all_fmus):
    camp = _campaign("offset")
    rep = _correlate(camp["records"], tmp_path, all_fmus)
    assert [e["name"] for e in rep["effects_added"]] == ["phase_current_offset"], rep["effects_added"]
    _check_effects(camp["records"], rep)
    e = rep["effects_added"][0]
    assert set(e["per_record"]) == {"rec04.csv", "rec05.csv"}  # each record's own estimate, reported
    lo, hi = e["intervals"]["offset_coil1"]
    assert lo < e["parameters"]["offset_coil1"] < hi
    # the shared model is better on both records than the nominal one
    for r in rep["records"]:
        err = rep["errors"][r]
        assert err["after"]["Tz"]["log_spectral_distance_db"] < err["before"]["Tz"]["log_spectral_distance_db"] - 3
    out = tmp_path / "joint"
    for name in ("correlation_report.json", "correlation_report.md", "correlated_scenario.toml",
                 "records/rec04/correlation_report.md", "records/rec05/spectra_before_after.png"):
        assert (out / name).is_file(), name


def test_three_operating_points_with_a_resonant_line_and_a_fixed_tone(tmp_path, all_fmus):
    camp = _campaign("gain_on_resonance")
    a, b = camp["records"]
    c = {**b, "index": 99, "step_rate": 60.0, "drive_time": 1.3, "facility_seed": 881}
    cases = [a, b, c]
    rng = np.random.default_rng(7)
    f_tone, amp = cb.fixed_tone(rng, [(x["step_rate"], x["microsteps"]) for x in cases])
    cases = [{**x, "tones": [(f_tone, amp, float(rng.uniform(0, 6.28)))]} for x in cases]
    rep = _correlate(cases, tmp_path, all_fmus)
    assert [e["name"] for e in rep["effects_added"]] == ["phase_gain_imbalance"], (rep["effects_added"],
                                                                                  "\n".join(rep["log"]))
    _check_effects(cases, rep)
    # the tone: no effect's signature on it in any record, listed as fixed across the campaign
    for sig in rep["effects_added"][0]["signature_hz"].values():
        assert all(abs(f - f_tone) > 0.5 for f in sig)
    assert cb.tone_verdict(rep["missed_lines"], f_tone) == "fixed", rep["missed_lines"]
    for own in rep["per_record"]:
        assert any(u["freq_hz"] is not None and abs(u["freq_hz"] - f_tone) < 0.5 and u["kind"] == "fixed"
                   for u in own["unexplained"]), own["unexplained"]
