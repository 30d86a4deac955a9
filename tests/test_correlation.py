"""Correlation loop on synthetic records (cosim.testbench) and on the measured record E1.

Each synthetic record is the breadboard model with one undeclared effect, hardware
parameters a few percent off nominal, white sensor noise at the datasheet's torque floor,
a causal 4th-order anti-alias filter at 0.4 fs and a drive time other than zero at the
first sample.  The loop must find the effect, estimate its parameters within 25 %, cut the
log-spectral distance and the error on the effect's lines by at least 3, and add nothing to a
record without an effect or for a tone no candidate explains.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from conftest import ROOT

from cosim.correlation import Settings, complex_lines, correlate
from cosim.testbench import Facility, TestPoint, make_record

pytestmark = pytest.mark.slow

OFF_NOMINAL = {"motor.torque_constant": 1.03, "motor.resistance": 0.98, "hd.stiffness": 0.97,
               "slip_ring.coulomb": 1.05}
SETTINGS = Settings(fit_window=0.0, workers=2)

CASES = {
    # name: (hidden effect, test point, expected effect name, parameters to check)
    "phase_current_offset": ({"sade.offset_coil1": 0.008}, TestPoint(), "phase_current_offset",
                             {"offset_coil1": 0.008}),
    "phase_gain_imbalance": ({"sade.gain_error_coil2": 0.06}, TestPoint(), "phase_gain_imbalance",
                             {"gain_error_coil2": 0.06}),
    # K = 4 puts lines at 3 f_e and 5 f_e; K = 3 would only add to the full-step line, where it
    # cannot be told from the detent at one operating point (cosim.effects.harmonic_orders).
    "torque_harmonic": ({"motor.torque_harmonic_4": 0.04, "motor.torque_harmonic_4_phase": 0.7}, TestPoint(),
                        "torque_harmonic", {"torque_harmonic_4": 0.04}),
    "kinematic_error": ({"hd.kinematic_error_2x": 1.5e-4, "hd.kinematic_error_2x_phase": 0.4},
                        TestPoint(step_rate=200.0, microsteps=4, duration=4.0), "kinematic_error",
                        {"kinematic_error_2x": 1.5e-4}),
    # A ripple between wave generator and housing is internal to the SADM: below the rotor's
    # magnetic-stiffness resonance (~100 Hz here) the stator reacts it and Tz sees only
    # (f / f_rotor)^2 of it, so the test uses a bearing order of the declared geometry that lands
    # at 40 Hz: the 6th harmonic of the inner-race ball pass (BPFI = 6.6 for 11 balls, d/D = 0.2).
    "bearing_ripple": ({"hd.bearing_ripple": 4e-3, "hd.bearing_ripple_order": 39.6, "hd.bearing_ripple_phase": 1.0},
                       TestPoint(step_rate=200.0, microsteps=4, duration=4.0), "bearing_ripple",
                       {"bearing_ripple": 4e-3}),
}


def _run(tmp_path, all_fmus, name, hidden, point, facility=None, settings=SETTINGS):
    rec = make_record(tmp_path / name, point, hidden=hidden, off_nominal=OFF_NOMINAL,
                      facility=facility or Facility(), fmu_dir=all_fmus)
    rep = correlate(rec, tmp_path / f"{name}_out", fmu_dir=all_fmus, settings=settings, figures=False)
    return rec, rep


def _line_error(rep, freqs, key):
    out = []
    for ln in rep[key]["Tz"]["lines"]:
        if any(abs(ln["freq_hz"] - f) < 0.3 for f in freqs):
            out.append(abs(ln["model"] - ln["measured"]))
    return math.sqrt(sum(x * x for x in out))


@pytest.mark.parametrize("case", sorted(CASES))
def test_line_effect_is_found_and_fitted(tmp_path, all_fmus, case):
    hidden, point, name, expect = CASES[case]
    _, rep = _run(tmp_path, all_fmus, case, hidden, point)
    added = [e for e in rep["effects_added"] if e["name"] == name]
    assert added, f"{name} not found; log:\n" + "\n".join(rep["log"])
    eff = added[0]
    for p, v in expect.items():
        assert eff["parameters"][p] == pytest.approx(v, rel=0.25), (p, eff["parameters"])
        lo, hi = eff["intervals"][p]
        assert lo < eff["parameters"][p] < hi, eff["intervals"]
    eb, ea = rep["error_before"]["Tz"], rep["error_after"]["Tz"]
    assert ea["log_spectral_distance_db"] <= eb["log_spectral_distance_db"] / 3, (eb, ea)
    assert _line_error(rep, eff["signature_hz"], "error_after") <= _line_error(rep, eff["signature_hz"],
                                                                             "error_before") / 3
    assert (tmp_path / f"{case}_out" / "correlated_scenario.toml").is_file()


def test_mount_resonance_is_found(tmp_path, all_fmus):
    # the dynamometer table resonates at 180 Hz: every line near it is amplified by |H(f)|
    _, rep = _run(tmp_path, all_fmus, "mount", {}, TestPoint(),
                  facility=Facility(mount_frequency=180.0, mount_damping=0.04))
    added = {e["name"]: e for e in rep["effects_added"]}
    assert "mount_resonance" in added, "\n".join(rep["log"])
    assert added["mount_resonance"]["parameters"]["mount_frequency"] == pytest.approx(180.0, rel=0.25)
    assert rep["error_after"]["Tz"]["log_spectral_distance_db"] <= rep["error_before"]["Tz"][
        "log_spectral_distance_db"] / 3


def test_slip_ring_noise_is_found(tmp_path, all_fmus):
    _, rep = _run(tmp_path, all_fmus, "noise", {"slip_ring.noise_rms": 0.01, "slip_ring.noise_bandwidth": 40.0},
                  TestPoint())
    added = {e["name"]: e for e in rep["effects_added"]}
    assert "slip_ring_noise" in added, "\n".join(rep["log"])
    assert added["slip_ring_noise"]["parameters"]["noise_rms"] == pytest.approx(0.01, rel=0.25)


def test_detent_correction_is_a_parameter_update(tmp_path, all_fmus):
    _, rep = _run(tmp_path, all_fmus, "detent", {"motor.detent_torque": 0.013}, TestPoint())
    ups = {u["parameter"]: u for u in rep["parameter_updates"]}
    assert "detent_torque" in ups, "\n".join(rep["log"])
    assert ups["detent_torque"]["after"] == pytest.approx(0.013, rel=0.1)


def test_no_effect_no_addition(tmp_path, all_fmus):
    _, rep = _run(tmp_path, all_fmus, "clean", {}, TestPoint())
    assert rep["effects_added"] == [], rep["effects_added"]


def test_unexplained_tone_is_reported_not_fitted(tmp_path, all_fmus):
    rec = make_record(tmp_path / "tone", TestPoint(), off_nominal=OFF_NOMINAL, fmu_dir=all_fmus)
    data = np.loadtxt(rec, delimiter=",", skiprows=1)
    tone = 3e-3 * np.sin(2 * np.pi * 73.3 * data[:, 0] + 0.2)  # a facility pump: fixed, not a drive order
    data[:, 1] += tone
    np.savetxt(rec, data, delimiter=",", header="time,Tz", comments="", fmt=["%.6f", "%.6e"])
    rep = correlate(rec, tmp_path / "tone_out", fmu_dir=all_fmus, settings=SETTINGS, figures=False)
    assert rep["effects_added"] == []
    hits = [u for u in rep["unexplained"] if abs(u["freq_hz"] - 73.3) < 0.3]
    assert hits and hits[0]["kind"] == "fixed" and hits[0]["amplitude"] == pytest.approx(3e-3, rel=0.05)


def test_cross_validation_on_a_second_operating_point(tmp_path, all_fmus):
    # effects fitted at 50 full steps/s reduce the error of a record at 80 full steps/s
    from cosim.correlation import evaluate_scenario

    hidden = {"sade.offset_coil1": 0.008, "motor.torque_harmonic_4": 0.04}
    _, rep = _run(tmp_path, all_fmus, "cv_a", hidden, TestPoint())
    rec_b = make_record(tmp_path / "cv_b", TestPoint(step_rate=80.0), hidden=hidden, off_nominal=OFF_NOMINAL,
                        fmu_dir=all_fmus)
    ev = evaluate_scenario(rec_b, tmp_path / "cv_a_out" / "correlated_scenario.toml", fmu_dir=all_fmus)
    assert ev["after"]["Tz"]["log_spectral_distance_db"] < ev["before"]["Tz"]["log_spectral_distance_db"] / 2


def test_measured_record_e1_phase_current_offset(tmp_path, all_fmus):
    rec = ROOT / "examples" / "measured" / "E1.csv"
    rep = correlate(rec, tmp_path / "e1", fmu_dir=all_fmus, settings=Settings(fit_window=4.0), figures=True)
    # the test team found an offset, and nothing else: no other effect may be added
    assert [e["name"] for e in rep["effects_added"]] == ["phase_current_offset"], "\n".join(rep["log"])
    off = rep["effects_added"]
    # the test team's investigation: a DC offset of about +10 mA on coil 1
    assert off[0]["parameters"]["offset_coil1"] == pytest.approx(0.010, rel=0.25)
    assert abs(off[0]["parameters"]["offset_coil2"]) < 0.2 * off[0]["parameters"]["offset_coil1"]
    lo, hi = off[0]["intervals"]["offset_coil1"]
    # the interval holds the statistical part (this 4 s fit window), the transfer-path error of the model on its
    # other lines (13 % on E1: +-26 %) and the torque constant the record leaves open (the offset's line is
    # Km delta; uniform over +-30 %: +-35 %), in quadrature: [4.6, 16.2] mA here, [6.3, 14.6] with the default
    # 8 s window.  The record determines the offset's sign (lo > 0), and its size within +-75 %
    assert 0 < lo < 0.010 < hi and hi - lo < 1.5 * off[0]["parameters"]["offset_coil1"], (lo, hi)
    assert rep["unexplained"], "the lines the model still misses (8 and 12 f_e) must be listed"
    assert rep["error_after"]["Tz"]["log_spectral_distance_db"] < rep["error_before"]["Tz"]["log_spectral_distance_db"]
    report = json.loads((tmp_path / "e1" / "correlation_report.json").read_text())
    for key in ("record", "operating_point", "noise_floor", "error_before", "effects_added", "parameter_updates",
                "error_after", "unexplained"):
        assert key in report
    assert (tmp_path / "e1" / "correlation_report.md").is_file()
    assert (tmp_path / "e1" / "spectra_before_after.png").is_file()


def test_complex_lines_amplitude_and_phase():
    fs = 2000.0
    t = np.arange(8000) / fs
    x = 0.3 * np.cos(2 * np.pi * 12.5 * t + 0.4) + 0.01 * np.cos(2 * np.pi * 13.7 * t)
    z = complex_lines(x, fs, [12.5])[0]
    assert abs(z) == pytest.approx(0.3, rel=1e-3) and np.angle(z) == pytest.approx(0.4, abs=1e-3)
