"""cosim predict: carrying a breadboard correlation to the flight, prediction bands, verdicts at 95 %."""

from __future__ import annotations

import json
import math
import tomllib

import numpy as np
import pytest
from conftest import ROOT, load_with_fmus

from cosim.cli import build_parser, main
from cosim.model.scenario import load_scenario
from cosim.prediction import (
    DEFAULT_SAMPLES,
    PredictOptions,
    carry_to_flight,
    draw,
    percentiles,
    predict,
    read_correlation,
    verdict_95,
)
from cosim.prediction.bands import line_amplitude, spectrum_envelope
from cosim.prediction.carry import combine
from cosim.prediction.flight_file import write_flight_scenario
from cosim.prediction.uncertainty import DECLARED_SPREADS, Z95, Factor, interval_factor

FLIGHT = ROOT / "scenarios" / "septa24_flight_microstep.toml"


def _correlation(folder, fmu_dir, *, updates=None, effects=None, record="R1.csv", step_rate=50.0):
    """A correlation folder as ``cosim correlate`` writes it (report + correlated breadboard scenario)."""
    folder.mkdir(parents=True, exist_ok=True)
    report = {
        "record": record,
        "operating_point": {"mode": "microstep", "microsteps": 16, "peak_current": 0.4, "step_rate": step_rate,
                            "direction": 1, "temperature": 20.0},
        "noise_floor": {"Tz": 2.7e-6}, "alignment_delay_s": 5e-5,
        "parameter_updates": updates if updates is not None else [
            {"unit": "motor", "parameter": "torque_constant", "before": 0.6, "after": 0.63,
             "interval": [0.63 * math.exp(-0.04), 0.63 * math.exp(0.04)], "label": "hardware_identification"}],
        "effects_added": effects if effects is not None else [
            {"name": "phase_current_offset", "label": "phase_current_offset", "unit": "sade",
             "parameters": {"offset_coil1": 0.0102, "offset_coil2": 1e-4},
             "intervals": {"offset_coil1": [0.0076, 0.0128], "offset_coil2": [-2.7e-4, 4.7e-4]}, "fixed": {}},
            {"name": "bearing_ripple", "label": "bearing_ripple", "unit": "hd",
             "parameters": {"bearing_ripple": 2e-4, "bearing_ripple_phase": 0.5},
             "intervals": {"bearing_ripple": [1e-4, 3e-4]}, "fixed": {"bearing_ripple_order": 4.37}},
            {"name": "mount_resonance", "label": "mount_resonance", "unit": "loads",
             "parameters": {"mount_frequency": 330.0, "mount_damping": 0.05}, "intervals": {}, "fixed": {}}],
        "unexplained": [{"freq_hz": 25.0, "amplitude": 1e-4, "kind": "fixed", "note": "a facility tone?"}],
    }
    (folder / "correlation_report.json").write_text(json.dumps(report))
    units = {"sade": "Sade", "motor": "StepperMotor", "hd": "HarmonicDrive", "slip_ring": "SlipRing",
             "loads": "InterfaceLoads"}
    text = "".join(f'[units.{n}]\nfmu = "{fmu_dir / (m + ".fmu")}"\n' for n, m in units.items())
    text += "[units.hd.parameters]\nload_inertia = 0.5\n[units.sade.parameters]\nstep_rate = 50.0\n"
    (folder / "correlated_scenario.toml").write_text(text)
    return folder


@pytest.fixture
def flight(all_fmus):
    return load_with_fmus(FLIGHT, all_fmus)


def test_carry_lands_in_the_flight_units_and_breadboard_items_stay(tmp_path, all_fmus, flight):
    cor = read_correlation(_correlation(tmp_path / "c1", all_fmus))
    carry = carry_to_flight([cor], flight)
    over = carry.overrides()
    # the hardware identification and the effects of the units that fly
    assert over["motor.torque_constant"] == pytest.approx(0.63)
    assert over["sade.offset_coil1"] == pytest.approx(0.0102)
    assert over["hd.bearing_ripple"] == pytest.approx(2e-4) and over["hd.bearing_ripple_order"] == 4.37
    # facility and operating point: never carried, each listed with its reason
    assert not any(k.startswith("loads.") for k in over)
    assert "sade.step_rate" not in over and "hd.load_inertia" not in over
    left = {n.item: n for n in carry.not_carried}
    assert "facility" in left["loads.mount_frequency"].reason
    assert "0.37037" in left["operating point step_rate"].reason  # the flight's value stays
    assert left["hd.load_inertia"].value == 0.5 and "dummy" in left["hd.load_inertia"].reason
    assert left["1 unexplained residual(s) [Hz]"].value == [25.0]

    path = write_flight_scenario(flight, carry, tmp_path / "out" / "flight_scenario.toml")
    sc = load_scenario(path)
    assert sc.units["motor"].parameters["torque_constant"] == pytest.approx(0.63)
    assert sc.units["sade"].parameters["offset_coil1"] == pytest.approx(0.0102)
    assert sc.units["sade"].parameters["step_rate"] == pytest.approx(0.37037)  # the flight's operating point
    assert sc.units["hd"].parameters["load_inertia"] == 2.0                    # the flight's hub
    assert "mount_frequency" not in sc.units["loads"].parameters
    assert sc.experiment.initial_state == "steady" and sc.units["solar_array"].fmu.is_file()
    for name, spec in sc.units.items():  # everything else is the flight's, as loaded
        expected = {**flight.units[name].parameters,
                    **{k.split(".", 1)[1]: v for k, v in over.items() if k.startswith(name + ".")}}
        assert spec.parameters == expected, name
        assert spec.fmu == flight.units[name].fmu
    raw = tomllib.loads(path.read_text())
    assert "steady_speed" not in raw["units"]["motor"].get("parameters", {})  # derived again at load, not frozen
    assert "phase_current_offset from R1.csv" in path.read_text()


def test_several_correlations_combine_mean_and_union(tmp_path, all_fmus, flight):
    upd = [{"unit": "motor", "parameter": "detent_phase", "after": 3.1, "interval": [3.0, 3.2]},
           {"unit": "motor", "parameter": "detent_torque", "after": 0.012, "interval": [0.011, 0.013]}]
    upd2 = [{"unit": "motor", "parameter": "detent_phase", "after": -3.1, "interval": [-3.2, -3.0]},
            {"unit": "motor", "parameter": "detent_torque", "after": 0.010, "interval": [0.0095, 0.0105]}]
    a = read_correlation(_correlation(tmp_path / "a", all_fmus, updates=upd, effects=[], record="A.csv"))
    b = read_correlation(_correlation(tmp_path / "b", all_fmus, updates=upd2, effects=[], record="B.csv"))
    carried = {c.key: c for c in carry_to_flight([a, b], flight).carried}
    td = carried["motor.detent_torque"]
    assert td.value == pytest.approx(0.011) and td.interval == (0.0095, 0.013) and td.sources == ["A.csv", "B.csv"]
    # phases: circular mean (3.1 and -3.1 rad are 0.08 rad apart across +-pi, not 6.2 rad)
    assert abs(abs(carried["motor.detent_phase"].value) - math.pi) < 1e-9
    assert combine([0.1, -0.1], phase=True) == pytest.approx(0.0, abs=1e-12)


@pytest.mark.parametrize("case, needle", [
    ("missing", "correlation folder not found"),
    ("no_report", "no correlation report"),
    ("bad_param", "has no parameter 'no_such_parameter'"),
    ("bad_value", "is not a finite number"),
])
def test_bad_input_exits_2_before_any_run(tmp_path, all_fmus, capsys, case, needle):
    folder = tmp_path / "cor"
    if case == "no_report":
        folder.mkdir()
    elif case == "bad_param":
        _correlation(folder, all_fmus, updates=[{"unit": "motor", "parameter": "no_such_parameter", "after": 1.0}])
    elif case == "bad_value":
        _correlation(folder, all_fmus, updates=[{"unit": "motor", "parameter": "torque_constant", "after": "x"}])
    out = tmp_path / "pred"
    code = main(["predict", str(folder), "--flight", str(FLIGHT), "-o", str(out), "--fmu-dir", str(all_fmus)])
    err = capsys.readouterr().err
    assert code == 2
    assert needle in err and err.startswith("error: ")
    assert not out.exists()  # checked before anything is written


def test_cli_default_sample_count_is_the_library_default():
    args = build_parser().parse_args(["predict", "c", "--flight", "f.toml", "-o", "o"])
    assert args.samples == DEFAULT_SAMPLES and args.samples % 2 == 0  # both levels of every friction law alike


def test_percentiles_of_a_known_sample():
    p = percentiles(list(range(1, 102)) + [None])  # 1..101 (a run without a level is left out)
    assert (p["p5"], p["median"], p["p95"], p["n"]) == (6.0, 51.0, 96.0, 101)
    p = percentiles([1.0, 2.0])  # linear interpolation between the order statistics
    assert p["p5"] == pytest.approx(1.05) and p["p95"] == pytest.approx(1.95)
    assert percentiles([None])["median"] is None


def test_verdict_at_the_95_percent_level():
    ok = [None] * 20
    # one sample in 20 over the limit: the 95th percentile (0.5 + 0.05 * 1.5 = 0.575) is under it
    assert verdict_95(1.0, [0.5] * 19 + [2.0], ok, ok) == ("pass", None)
    assert percentiles([0.5] * 19 + [2.0])["p95"] == pytest.approx(0.575)
    # two in 20: the 95th percentile is 2.0, over it
    assert verdict_95(1.0, [0.5] * 18 + [2.0] * 2, ok, ok) == ("fail", None)
    # a band the window does not fully resolve: not evaluated when under, failed when over
    part = ["lines below 2.5 Hz not resolved"] * 20
    assert verdict_95(1.0, [0.5] * 20, part, ok) == ("not evaluated", "lines below 2.5 Hz not resolved")
    assert verdict_95(1.0, [3.0] * 20, part, ok)[0] == "fail"
    # a run whose window holds no verdict (too short) is not evaluated even over the limit
    short = ["the 1.5 s record is not longer than twice its settle time 1 s"] * 20
    assert verdict_95(1.0, [3.0] * 20, ok, short) == ("not evaluated", short[0])
    assert verdict_95(1.0, [], [], []) == ("not evaluated", "no sample run completed")
    assert verdict_95(1.0, [None, None], ["the band not resolved"] * 2, [None] * 2) == (
        "not evaluated", "the band not resolved")


def test_factors_and_the_latin_hypercube():
    f = interval_factor("sade.offset_coil1", 0.0102, (0.0076, 0.0128), "", "A")
    assert f.kind == "normal" and f.sigma == pytest.approx(0.0026 / Z95)
    g = interval_factor("motor.torque_constant", 0.63, (0.63 * math.exp(-0.04), 0.63 * math.exp(0.04)), "", "N.m/A")
    assert g.kind == "lognormal" and g.sigma == pytest.approx(0.04 / Z95)
    law = Factor("hd.friction_model", "levels", levels=(0, 1))
    runs = draw([f, g, law], 8, seed=3)
    assert sorted(r["hd.friction_model"] for r in runs) == [0] * 4 + [1] * 4  # one stratum per sample
    x = np.array([r["sade.offset_coil1"] for r in runs])
    assert np.all(np.abs(x - 0.0102) <= 3 * f.sigma + 1e-15)  # truncated at 3 sigma
    assert len({round(v, 12) for v in x}) == 8                 # one value per stratum
    assert runs == draw([f, g, law], 8, seed=3)                # seeded


def test_uncertain_factors_of_the_flight(tmp_path, all_fmus, flight):
    from cosim.doe.spec import datasheet_spreads
    from cosim.model.scenario import apply_overrides
    from cosim.prediction import uncertain_factors

    carry = carry_to_flight([read_correlation(_correlation(tmp_path / "c", all_fmus))], flight)
    spreads = datasheet_spreads(flight)
    apply_overrides(flight, carry.overrides())
    factors = {f.name: f for f in uncertain_factors(flight, carry, spreads)}
    km = factors["motor.torque_constant"]  # measured: its interval replaces the datasheet's 5 %
    assert km.kind == "lognormal" and km.center == pytest.approx(0.63) and "correlation" in km.source
    assert factors["motor.resistance"].sigma == pytest.approx(0.05 * 30.0)  # datasheet spread 5 %
    assert factors["hd.stiffness"].sigma == pytest.approx(0.10 * 1.4e4)     # declared for the flight Monte Carlo
    assert "hd.bearing_ripple_order" not in factors                        # set by the effect, no interval
    laws = [n for n, f in factors.items() if f.kind == "levels"]
    assert laws == ["motor.friction_model", "hd.friction_model", "slip_ring.friction_model"]
    assert not any(f.kind == "levels" for f in uncertain_factors(flight, carry, spreads, friction_laws=False))


def test_declared_spreads_match_the_flight_monte_carlo():
    mc = tomllib.loads((ROOT / "scenarios" / "doe" / "monte_carlo_spreads.toml").read_text())
    assert {f"{r}.{p}": s for r, p, s in DECLARED_SPREADS} == mc["monte_carlo"]["spreads"]


def test_line_lookup_and_envelope():
    f = np.arange(0, 100, 0.5)
    a = np.where(np.isclose(f, 24.0), 2.0, 0.1)
    assert line_amplitude(f, a, 23.5) == 2.0           # within 2 bins of the nominal line
    assert line_amplitude(f, a, 22.5) == pytest.approx(0.1)  # 3 bins away: another line
    env = spectrum_envelope([(f, a * k) for k in (1.0, 2.0, 3.0)])
    assert np.allclose(env[1][1], 2 * a)  # the median bin by bin


def test_predict_end_to_end(tmp_path, all_fmus):
    folder = _correlation(tmp_path / "cor", all_fmus)
    out = tmp_path / "pred"
    # the parameters' spreads only (a sample with the motor's smooth friction law runs 3-5 times slower);
    # no figures (the nominal's 18 take 8 s; the prediction figure: test_prediction_figure)
    pred = predict([folder], FLIGHT, out, PredictOptions(samples=2, workers=1, stop=2.5, progress=False,
                                                         fmu_dir=all_fmus, friction_laws=False, figures=False))
    assert (out / "nominal" / "report.json").is_file() and (out / "prediction.md").is_file()
    assert json.loads((out / "prediction.json").read_text())["runs"] == {"samples": 2, "ok": 2, "failed": []}
    samples = json.loads((out / "samples.json").read_text())
    assert samples[0]["parameters"] != samples[1]["parameters"]  # two different draws ran
    assert samples[0]["parameters"]["motor.torque_constant"] != pytest.approx(0.63)
    tz = pred["channels"]["Tz"]
    nominal = json.loads((out / "nominal" / "report.json").read_text())["analysis"]["Tz"]
    assert [b["nominal"] for b in tz["bands"]] == [v["level"] for v in nominal["verdicts"]]
    for b in tz["bands"]:
        assert b["status"] in ("pass", "fail", "not evaluated") and b["unit"] == "N.m"
        assert (b["status"] == "not evaluated") == (b["reason"] is not None)
        if b["p5"] is not None:
            assert b["p5"] <= b["median"] <= b["p95"]
    assert tz["lines"] and all(ln["freq_hz"] >= 5 / 1.5 - 1e-9 for ln in tz["lines"])  # resolved lines only
    sc = load_scenario(out / "flight_scenario.toml")  # what the nominal ran, with the carried values
    assert sc.units["sade"].parameters["offset_coil1"] == pytest.approx(0.0102) and sc.experiment.stop == 2.5


def test_prediction_figure(tmp_path):
    from cosim.prediction.figures import plot_prediction

    f = np.arange(0, 500, 0.25)
    spectra = [(f, np.where(np.isclose(f, 23.75), 0.01 * k, 1e-5)) for k in (1.0, 1.5, 2.0)]
    band = {"f_lo_hz": 20.0, "f_hi_hz": 100.0, "limit": 5e-3, "status": "fail", "p95": 0.0195, "unit": "N.m"}
    entry = {"unit": "N.m", "bands": [band], "status": "fail"}
    pred = {"window": {"duration_s": 4.0}, "correlations": [{"record": "E1.csv"}], "flight": "flight.toml"}
    path = plot_prediction("Tz", entry, spectra, spectra[0], pred, tmp_path)
    assert path == tmp_path / "prediction_Tz.png" and path.stat().st_size > 10_000
    zero = [(f, np.zeros_like(f))] * 2
    assert plot_prediction("Fz", {**entry}, zero, None, pred, tmp_path) is None  # nothing to show
