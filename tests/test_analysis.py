"""Micro-vibration analysis: amplitude accuracy, band levels, lines, requirement verdicts, CLI."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
from conftest import ROOT

from cosim.analysis.requirements import load_requirement, verdicts
from cosim.analysis.spectra import (
    amplitude_spectrum,
    analyze,
    band_rms,
    find_lines,
    power_spectral_density,
)

FS = 2000.0
T = 20.0


def sine(amp, f0, noise_db=None, seed=0, phase=0.3):
    t = np.arange(int(T * FS)) / FS
    x = amp * np.sin(2 * np.pi * f0 * t + phase)
    if noise_db is not None:
        # white noise whose power is noise_db below the sine's power A^2/2
        sigma = np.sqrt(amp ** 2 / 2 * 10 ** (-noise_db / 10))
        x = x + np.random.default_rng(seed).normal(0.0, sigma, len(t))
    return t, x


@pytest.mark.parametrize("f0", [12.5, 37.3, 50.0, 123.456, 401.1])
@pytest.mark.parametrize("noise_db", [None, 20.0])
def test_flat_top_amplitude_within_half_percent_and_one_bin(f0, noise_db):
    # Requirement of the issue: 0.5 % in amplitude, one bin in frequency, with and without white
    # noise 20 dB below the sine.  f0 values fall on and between bins (df = 0.05 Hz).
    amp = 3.0e-3
    _, x = sine(amp, f0, noise_db)
    f, a = amplitude_spectrum(x, FS)
    i = int(np.argmax(a))
    assert abs(a[i] - amp) / amp < 0.005, (a[i], amp)
    assert abs(f[i] - f0) <= (f[1] - f[0])


def test_band_rms_and_psd_integral():
    amp, f0 = 2.0, 30.0
    _, x = sine(amp, f0)
    f, p = power_spectral_density(x, FS, resolution=0.5)
    # Parseval: the PSD integrates to the variance; a sine's rms is A/sqrt(2) in its band and
    # nothing elsewhere (Hann leakage below 1e-3 outside +-2 Hz).
    assert band_rms(f, p, 20.0, 100.0) == pytest.approx(amp / np.sqrt(2), rel=1e-3)
    assert band_rms(f, p, 100.0, 500.0) < 1e-3 * amp


def test_lines_sorted_with_prominence_over_noise():
    t, x1 = sine(1e-3, 12.5, noise_db=30)
    _, x2 = sine(4e-3, 50.0, noise_db=None, phase=1.0)
    f, a = amplitude_spectrum(x1 + x2, FS)
    lines = find_lines(f, a)
    assert [round(ln["freq_hz"], 2) for ln in lines[:2]] == [50.0, 12.5]
    assert lines[0]["amplitude"] > lines[1]["amplitude"]
    assert all(ln["prominence_db"] >= 12.0 for ln in lines)


def test_requirement_mask_verdicts_and_margin():
    req = load_requirement(ROOT / "scenarios" / "requirements" / "esmats2013_table1.toml")
    _, x = sine(1e-2, 10.0)  # limit in [5:20] Hz is 5e-2 N.m: passes with 14 dB margin
    f, a = amplitude_spectrum(x, FS)
    fp, p = power_spectral_density(x, FS)
    v = {(d["f_lo"], d["f_hi"]): d for d in verdicts("Tz", f, a, fp, p, req)}
    band = v[(5.0, 20.0)]
    assert band["pass"] and band["margin_db"] == pytest.approx(20 * np.log10(5e-2 / 1e-2), abs=0.05)
    # the same line as a cross torque fails the 1e-6 N.m limit by 80 dB
    vx = {(d["f_lo"], d["f_hi"]): d for d in verdicts("Tx", f, a, fp, p, req)}
    assert not vx[(5.0, 20.0)]["pass"] and vx[(5.0, 20.0)]["margin_db"] == pytest.approx(-80.0, abs=0.05)


def test_analysis_json_shape_on_the_measured_record(tmp_path):
    rec = ROOT / "examples" / "measured" / "E1.csv"
    p = subprocess.run([sys.executable, "-m", "cosim", "analyze", str(rec), "-o", str(tmp_path),
                        "--requirement", str(ROOT / "scenarios/requirements/esmats2013_table1.toml")],
                       capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    res = json.loads((tmp_path / "analysis.json").read_text())
    tz = res["Tz"]
    assert set(tz) >= {"lines", "bands", "rms", "verdicts"}
    amps = [ln["amplitude"] for ln in tz["lines"]]
    assert amps == sorted(amps, reverse=True)
    assert [(b["f_lo"], b["f_hi"]) for b in tz["bands"]] == [(0.0, 5.0), (5.0, 20.0), (20.0, 100.0),
                                                            (100.0, 500.0)]
    # E1 runs at 50 full steps/s: the strongest line is the full-step rate
    assert tz["lines"][0]["freq_hz"] == pytest.approx(50.0, abs=0.1)
    for name in ("Tz_time.png", "Tz_spectrum.png", "Tz_psd.png"):
        assert (tmp_path / name).stat().st_size > 10_000


def test_analyze_settle_time_drops_the_transient():
    t = np.arange(40000) / FS
    x = np.where(t < 2.0, 1.0, 0.0) + 1e-3 * np.sin(2 * np.pi * 40 * t)
    res = analyze(t, {"Tz": x}, settle_time=2.0)
    assert res["Tz"]["rms"] == pytest.approx(1e-3 / np.sqrt(2), rel=1e-3)


TABLE1 = ROOT / "scenarios" / "requirements" / "esmats2013_table1.toml"


def _verdicts(x, channel="Tz", fs=FS, req=TABLE1):
    r = analyze(np.arange(len(x)) / fs, {channel: x}, requirement=load_requirement(req))[channel]
    return r, {(d["f_lo"], d["f_hi"]): d for d in r["verdicts"]}


def test_band_below_the_window_resolution_is_not_evaluated_and_names_the_window_it_needs():
    # 20 s flat-top window: the main lobe is 5 bins of 0.05 Hz, so lines below 0.25 Hz are not
    # resolved; the [0.01:1] Hz band of Table 1 needs 5 / 0.01 = 500 s.
    _, x = sine(1e-5, 10.0)
    r, v = _verdicts(x)
    low = v[(0.01, 1.0)]
    assert low["status"] == "not evaluated" and low["pass"] is None
    assert low["window_needed_s"] == pytest.approx(500.0) and "0.25 Hz" in low["reason"]
    assert low["resolved_from_hz"] == pytest.approx(0.25)
    assert v[(5.0, 20.0)]["status"] == "pass" and v[(5.0, 20.0)]["reason"] is None
    # every other band passes, yet the channel is not a pass: one band was not evaluated
    assert r["status"] == "not evaluated" and r["pass"] is None
    assert r["worst_margin_db"] == pytest.approx(min(d["margin_db"] for d in r["verdicts"]
                                                     if d["status"] == "pass"))


def test_a_resolved_part_over_the_limit_fails_the_band_even_if_the_rest_is_unresolved():
    _, x = sine(2e-4, 0.6)  # limit of [0.01:1] Hz is 5e-5 N.m; 0.6 Hz is resolved (> 0.25 Hz)
    r, v = _verdicts(x)
    assert v[(0.01, 1.0)]["status"] == "fail" and v[(0.01, 1.0)]["pass"] is False
    assert v[(0.01, 1.0)]["margin_db"] == pytest.approx(20 * np.log10(5e-5 / 2e-4), abs=0.05)
    assert r["status"] == "fail" and r["pass"] is False


def test_identically_zero_channel_is_not_evaluated_with_no_sentinel_margin():
    r, v = _verdicts(np.zeros(int(T * FS)), channel="Fz")
    assert r["status"] == "not evaluated" and r["pass"] is None and r["worst_margin_db"] is None
    for d in v.values():
        assert d["status"] == "not evaluated" and d["margin_db"] is None and "identically zero" in d["reason"]


def test_record_not_longer_than_twice_its_settle_time_is_not_evaluated():
    t, x = sine(1e-5, 10.0)
    r = analyze(t, {"Tz": x}, requirement=load_requirement(TABLE1), settle_time=15.0)
    assert r["meta"]["settle_time_s"] == pytest.approx(0.5 * t[-1])
    assert r["meta"]["settle_time_requested_s"] == 15.0 and "30 s" in r["meta"]["not_evaluated"]
    assert {d["status"] for d in r["Tz"]["verdicts"]} == {"not evaluated"}
    # a violation is still reported as what it is, with its level, but not as a verdict
    assert all(d["level"] is not None for d in r["Tz"]["verdicts"] if d["f_lo"] >= 1.0)


def test_a_short_flight_run_says_which_bands_were_not_evaluated(tmp_path, all_fmus):
    # The 64-microstep flight scenario with --stop 0.01: 0.005 s after its settle time, no band of
    # the mask can be a pass; before, the console said "requirement PASS (worst margin 999.0 dB)".
    out = tmp_path / "short"
    p = subprocess.run([sys.executable, "-m", "cosim", "run", str(ROOT / "scenarios/septa24_flight_microstep.toml"),
                        "-o", str(out), "--stop", "0.01", "--no-figures", "--no-progress", "--fmu-dir",
                        str(all_fmus)], capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    assert "PASS" not in p.stdout and "999" not in p.stdout
    assert "not evaluated" in p.stdout
    rep = json.loads((out / "report.json").read_text())
    for ch, r in rep["analysis"].items():
        if ch == "meta":
            continue
        assert r["status"] in ("not evaluated", "fail"), (ch, r["status"])
        assert all(d["margin_db"] is None or np.isfinite(d["margin_db"]) for d in r["verdicts"])


def test_line_labels_merge_neighbours_and_keep_distinct_lines():
    from cosim.analysis.plots import analysis_f_max, line_labels

    lines = [{"freq_hz": f, "amplitude": a} for f, a in ((23.7, 1e-2), (23.2, 5e-3), (24.2, 4e-3), (47.4, 3e-3))]
    labels = line_labels(lines)
    assert [text for _, _, text in labels] == ["23.2/23.7/24.2 Hz", "47.4 Hz"]
    assert labels[0][:2] == (23.7, 1e-2)  # placed at the strongest of the group
    # the figures stop at the analysis range: the mask's top edge, not the Nyquist frequency
    assert analysis_f_max(load_requirement(TABLE1), None, 10_000.0) == 500.0
    assert analysis_f_max(None, [(0.0, 5.0), (5.0, 200.0)], 10_000.0) == 200.0
