"""`cosim validate`: the joint table over records and refusals before any model run
(the model runs themselves: tests/test_correlation.py, cross-validation at a second operating point)."""

from __future__ import annotations

import pytest
from conftest import ROOT

from cosim.cli import main
from cosim.correlation.validate import joint, markdown


def _ev(name: str, before: float, after: float, nb: float, na: float) -> dict:
    line = {"freq_hz": 12.5, "order": "f_e", "measured": 0.01, "error_pct": -40.0}
    return {"record": name, "scenario": "m.toml",
            "before": {"Tz": {"log_spectral_distance_db": before, "nrmse": nb, "lines": [line]}},
            "after": {"Tz": {"log_spectral_distance_db": after, "nrmse": na, "lines": [{**line, "error_pct": 5.0}]}}}


def test_joint_means_and_counts():
    per = [_ev("a.csv", 20.0, 10.0, 0.2, 0.1), _ev("b.csv", 10.0, 12.0, 0.1, 0.05)]
    j = joint(per)["Tz"]
    assert j["records"] == 2
    assert j["log_spectral_distance_db_before"] == pytest.approx(15.0)
    assert j["log_spectral_distance_db_after"] == pytest.approx(11.0)
    assert j["log_spectral_distance_db_improved_on"] == 1  # b got worse: it is counted, not hidden
    assert j["nrmse_improved_on"] == 2
    md = markdown({"model": "m.toml", "baseline": "nominal", "records": per, "joint": joint(per)})
    assert "| b.csv | Tz | 10.00 -> 12.00 |" in md and "| 12.500 | f_e | 0.01 | -40.0 | +5.0 |" in md


def test_missing_model_or_record_is_refused_before_any_run(tmp_path, capsys):
    out = tmp_path / "v"
    rec = ROOT / "examples" / "measured" / "E1.csv"
    assert main(["validate", str(tmp_path / "nope.toml"), str(rec), "-o", str(out)]) == 2
    assert "model scenario not found" in capsys.readouterr().err
    model = ROOT / "scenarios" / "breadboard.toml"
    assert main(["validate", str(model), str(tmp_path / "missing.csv"), "-o", str(out)]) == 2
    assert "record file not found" in capsys.readouterr().err
    assert not out.exists()


def _rec(name: str, f_e: float, lines: list[float]) -> dict:
    return {"record": name, "f_e_hz": f_e, "line_tolerance_hz": 0.3,
            "residual_lines": [{"freq_hz": f, "amplitude": 1e-3} for f in lines]}


def test_campaign_tells_a_fixed_tone_from_an_order():
    from cosim.correlation.validate import campaign_lines

    # 50 and 80 full steps/s (f_e 12.5 and 20 Hz): a 73.3 Hz pump in both, an unmodelled 3 f_e line in
    # both (37.5 and 60 Hz), a line in one record only
    per = [_rec("a.csv", 12.5, [73.3, 37.5, 141.0]), _rec("b.csv", 20.0, [73.35, 60.0])]
    out = {m["kind"]: m for m in campaign_lines(per)}
    assert out["fixed"]["freq_hz"] == [73.3, 73.35] and out["fixed"]["records"] == ["a.csv", "b.csv"]
    assert out["order"]["order_of_f_e"] == pytest.approx([3.0, 3.0])
    assert out["single record"]["freq_hz"] == [141.0]
    # two records at the same drive frequency cannot tell a fixed tone from an order
    same = campaign_lines([_rec("a.csv", 12.5, [73.3]), _rec("c.csv", 12.5, [73.2])])
    assert [m["kind"] for m in same] == ["undetermined (same electrical frequency)"]
    # a common multiple of both drive frequencies (22 x 8.75 = 14 x 13.75 = 192.5 Hz) is an order in each
    common = campaign_lines([_rec("a.csv", 8.75, [192.5]), _rec("b.csv", 13.75, [192.45])])
    assert [m["kind"] for m in common] == ["undetermined (a drive order in every record)"]


@pytest.mark.slow
def test_a_campaign_of_two_step_rates_lists_the_pump_as_a_fixed_tone(all_fmus, tmp_path):
    """Two emulated records of one hardware at 50 and 80 full steps/s with a facility tone at 73.3 Hz
    in both; the nominal model validated against itself gives the same errors before and after (the
    nominal's alignment is kept: it was lost, and the 'after' errors were unaligned)."""
    from cosim.correlation.validate import validate
    from cosim.testbench import emulate_record
    from cosim.testbench.record_io import Facility, TestPoint

    recs = [emulate_record(tmp_path / f"r{int(rate)}", TestPoint(step_rate=rate, duration=3.0, drive_time=1.0),
                           hidden={"sade.offset_coil1": 0.012}, facility=Facility(), tones=((73.3, 2e-3, 0.4),))
            for rate in (50.0, 80.0)]
    rep = validate(ROOT / "scenarios" / "breadboard.toml", recs, tmp_path / "v", fmu_dir=all_fmus, workers=2)
    for ev in rep["records"]:
        assert ev["after"]["Tz"]["nrmse"] == ev["before"]["Tz"]["nrmse"]
        assert ev["after"]["Tz"]["log_spectral_distance_db"] == ev["before"]["Tz"]["log_spectral_distance_db"]
    fixed = [m for m in rep["missed_lines"] if m["kind"] == "fixed"]
    assert len(fixed) == 1 and all(abs(f - 73.3) < 0.3 for f in fixed[0]["freq_hz"]), rep["missed_lines"]
    # the injected offset's f_e line is an order in both records
    assert any(m["kind"] == "order" and m["order_of_f_e"][0] == pytest.approx(1.0, abs=0.02)
               for m in rep["missed_lines"])
    assert (tmp_path / "v" / "validation_report.md").read_text().count("| fixed | 73.") == 1
