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
