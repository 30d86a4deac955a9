"""Units everywhere a number is written: the results.csv header (from each FMU's model description),
its readers (new and old headers), report.json, results.mat, summary.csv, the correlation report."""

from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import ROOT

from cosim.analysis.records import read_record, split_column
from cosim.cli import main
from cosim.errors import InputError
from cosim.fmi.description import read_description, variable_unit

BREADBOARD = ROOT / "scenarios" / "breadboard.toml"


@pytest.fixture(scope="module")
def run(tmp_path_factory, all_fmus):
    out = tmp_path_factory.mktemp("units") / "run"
    assert main(["run", str(BREADBOARD), "-o", str(out), "--fmu-dir", str(all_fmus), "--stop", "0.05",
                 "--no-progress", "--no-figures", "--set", "analysis.settle_time=0.01"]) == 0
    return out, all_fmus


def test_csv_header_carries_the_unit_each_fmu_declares(run):
    out, fmus = run
    header = (out / "results.csv").read_text().splitlines()[0].split(",")
    assert header[0] == "time [s]" and "loads.Tz [N.m]" in header and "motor.coil1_i [A]" in header
    meta = json.loads((out / "results.meta.json").read_text())
    models = {n: fmus / f"{u['model']}.fmu" for n, u in meta["units"].items()}
    for h in header[1:]:
        name, unit = split_column(h)
        if name.startswith("bond."):  # the ledger's residuals: J, and the effort's unit times s
            assert unit in ("J", "N.m.s", "A.s"), h
            continue
        inst, var = name.split(".", 1)
        v = next(v for v in read_description(models[inst]).md.modelVariables if v.name == var)
        assert unit == variable_unit(v), h  # never guessed: what the model description says


def test_report_and_mat_give_units(run):
    from scipy.io import loadmat

    out, _ = run
    analysis = json.loads((out / "report.json").read_text())["analysis"]
    assert analysis["Tz"]["unit"] == "N.m" and analysis["meta"]["units"]["frequency"] == "Hz"
    mat = loadmat(out / "results.mat")
    columns = [str(np.squeeze(c)) for c in mat["columns"].ravel()]
    units = [str(np.squeeze(u)) if np.size(u) else "" for u in mat["units"].ravel()]
    assert units[columns.index("loads.Tz")] == "N.m" and units[columns.index("hd.shaft_out_w")] == "rad/s"


def test_readers_accept_the_new_and_the_old_header(run, tmp_path, capsys):
    out, _ = run
    new = read_record(out / "results.csv")
    lines = (out / "results.csv").read_text().splitlines()
    old_csv = tmp_path / "old.csv"
    old_csv.write_text("\n".join([",".join(split_column(h)[0] for h in lines[0].split(","))] + lines[1:]) + "\n")
    old = read_record(old_csv)
    assert list(old.channels) == list(new.channels) and "loads.Tz" in new.channels
    for name in new.channels:
        np.testing.assert_array_equal(old.channels[name], new.channels[name])
    assert new.units["loads.Tz"] == "N.m" and new.unit_of("Tz") == "N.m" and "loads.Tz" not in old.units
    # cosim analyze gives the same analysis from either file
    for name, path in (("a_new", out / "results.csv"), ("a_old", old_csv)):
        assert main(["analyze", str(path), "-o", str(tmp_path / name), "--settle", "0.01", "--no-figures"]) == 0
    a, b = (json.loads((tmp_path / n / "analysis.json").read_text()) for n in ("a_new", "a_old"))
    assert a == b and a["Tz"]["unit"] == "N.m"
    assert "Tz: rms" in capsys.readouterr().out
    # benchmarks/bit_identity.py digests both headers alike
    import importlib.util

    spec = importlib.util.spec_from_file_location("bit_identity", ROOT / "benchmarks" / "bit_identity.py")
    bit = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bit)
    assert bit.results_digest(out / "results.csv") == bit.results_digest(old_csv)


def test_a_load_channel_in_another_unit_is_refused(tmp_path):
    p = tmp_path / "r.csv"
    p.write_text("time [s],loads.Tz [mN.m]\n0,1\n0.001,2\n0.002,3\n")
    with pytest.raises(InputError, match=r"r.csv:1: column 'loads.Tz' is in 'mN.m'; the analysis needs 'N.m'"):
        read_record(p)
    p.write_text("time [ms],Tz\n0,1\n1,2\n2,3\n")
    with pytest.raises(InputError, match="column 'time' is in 'ms'"):
        read_record(p)


def test_summary_header_units(all_fmus, tmp_path):
    from cosim.doe.outputs import summary_rows, summary_units, write_summary
    from cosim.doe.plan import plan_doe

    doe = tmp_path / "doe.toml"
    doe.write_text(f'scenario = "{ROOT}/scenarios/breadboard.toml"\ndesign = "full_factorial"\n'
                   '[[factor]]\nparameter = "hd.stiffness"\nlevels = [2000.0, 4000.0]\n'
                   '[analysis]\nbands = [[0, 50]]\n')
    plan = plan_doe(doe, all_fmus)
    band = {"f_lo": 0.0, "f_hi": 50.0, "rms": 0.1, "peak": 0.2}
    results = {0: {"run_id": 0, "status": "ok", "report": {"parameters": {"hd.stiffness": 2000.0}, "analysis": {
        "Tz": {"unit": "N.m", "rms": 0.1, "bands": [band], "status": "fail", "pass": False,
               "worst_margin_db": -3.0}}}}}
    cols, rows = summary_rows(plan, results)
    write_summary(tmp_path, cols, rows, summary_units(plan, results, cols))
    header = (tmp_path / "summary.csv").read_text().splitlines()[0].split(",")
    stiffness = next(v for v in read_description(plan.scenario.units["hd"].fmu).md.modelVariables
                     if v.name == "stiffness")
    assert f"hd.stiffness [{variable_unit(stiffness)}]" in header
    assert {"Tz_rms [N.m]", "Tz_0-50Hz_peak [N.m]", "Tz_worst_margin_db [dB]", "Tz_status", "run"} <= set(header)


def test_correlation_line_table_has_units(tmp_path):
    from cosim.correlation.outputs import write_markdown

    line = {"freq_hz": 2.5, "order": "f_e", "measured": 1e-3, "model": 8e-4, "error_pct": -20.0, "unit": "N.m"}
    err = {"unit": "N.m", "log_spectral_distance_db": 3.0, "nrmse": 0.5, "bands_hz": [[0.0, 5.0]],
           "band_rms_error_db": [1.0], "lines": [line]}
    rep = {"record": "r.csv", "error_before": {"Tz": err}, "error_after": {"Tz": err},
           "operating_point": {"mode": "microstep", "microsteps": 16, "peak_current": 0.4, "step_rate": 50.0,
                               "temperature": 20.0},
           "drive_frequencies_hz": {"f_e": 12.5}, "noise_floor": {"Tz": 1e-5},
           "detection": {"threshold_db_over_median_floor": 12.0, "false_alarm_probability": 0.01, "bins_tested": 100},
           "fit_window_s": 8.0, "held_out_s": 2.0, "transfer_path_error": 0.01, "effects_added": [],
           "parameter_updates": [{"unit": "motor", "parameter": "detent_torque", "parameter_unit": "N.m",
                                  "before": 0.01, "after": 0.012, "interval": [0.011, 0.013], "reason": "fit"}],
           "rejected": [], "unexplained": [], "notes": [], "model_runs": 3, "simulated_s": 30.0,
           "alignment_delay_s": 0.0}
    write_markdown(rep, tmp_path / "c.md")
    md = (tmp_path / "c.md").read_text()
    assert "| f [Hz] | order | record [N.m] | model before [N.m] | model after [N.m] |" in md
    assert "`motor.detent_torque`: 0.01 -> 0.012 N.m [0.011, 0.013]" in md


def test_ringing_warning_gives_the_channel_unit():
    import math

    from cosim.analysis.ringing import ringing

    t = np.arange(0.0, 10.0, 1e-3)
    x = 0.04 * np.sin(2 * math.pi * 2.8 * t) + 0.5 * np.exp(-t / 30.0) * np.sin(2 * math.pi * 1.06 * t)
    (r,) = ringing(t, {"Tz": x}, [(0.0, 5.0)], settle_time=1.0, units={"Tz": "N.m"})
    (f1, a1), (_, a2) = r["first"], r["second"]
    assert f"the strongest line is {a1:.3g} N.m at {f1:.3g} Hz" in r["message"]
    assert f"and {a2:.3g} N.m at" in r["message"]
