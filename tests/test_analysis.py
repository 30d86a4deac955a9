"""Micro-vibration analysis: amplitude accuracy, band levels, lines, requirement verdicts, CLI."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
from conftest import ROOT

from cosim.analysis.spectra import (
    amplitude_spectrum,
    analyze,
    band_rms,
    find_lines,
    load_requirement,
    power_spectral_density,
    verdicts,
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
