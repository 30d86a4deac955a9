"""Records a correlation cannot use are refused before any model run, with the number that is wrong;
a record too slow for the asked band is correlated over what it can show, and the report says so.

It used to write a full report for a record of 10 samples, add an effect from a 100 Hz record
without a word about the 500 Hz band, and die with an internal error at 200 kHz.
"""

from __future__ import annotations

import numpy as np
import pytest
from conftest import ROOT

from cosim.analysis.records import read_record
from cosim.cli import main
from cosim.correlation.loop import Correlator

SIDECAR = (ROOT / "examples" / "measured" / "E1.toml").read_text()


def _record(tmp_path, fs: float, duration: float, name: str = "r"):
    t = np.arange(int(round(fs * duration))) / fs
    x = 0.03 * np.sin(2 * np.pi * 12.5 * t)
    csv = tmp_path / f"{name}.csv"
    csv.write_text("time,Tz\n" + "".join(f"{a:.9f},{b:.6e}\n" for a, b in zip(t, x, strict=True)))
    (tmp_path / f"{name}.toml").write_text(SIDECAR.replace("sampling_rate = 2000.0", f"sampling_rate = {fs}"))
    return csv


@pytest.mark.parametrize("fs, duration, words", [
    (2000.0, 10 / 2000.0, "the record holds 10 samples over 0.005 s; a correlation needs at least 2 s"),
    (2000.0, 1.5, "holds 3000 samples over 1.5 s"),
    (20000.0, 2.5, "sampled at 20000 Hz, faster than the model's 10000 Hz (1 / step): resample it"),
])
def test_unusable_record_is_refused_before_any_run(all_fmus, tmp_path, capsys, fs, duration, words):
    rec = _record(tmp_path, fs, duration)
    out = tmp_path / "out"
    assert main(["correlate", str(rec), "-o", str(out), "--fmu-dir", str(all_fmus), "--workers", "1"]) == 2
    err = capsys.readouterr().err
    assert words in err and str(rec) in err, err
    assert not out.exists()


def test_slow_record_says_which_band_it_can_show(all_fmus, tmp_path):
    cor = Correlator(read_record(_record(tmp_path, 100.0, 6.0), require_sidecar=True), fmu_dir=all_fmus)
    try:
        assert cor.f_hi == pytest.approx(40.0)
        assert any("sampled at 100 Hz: lines are compared up to 0.4 fs = 40 Hz only, not to the 500 Hz" in n
                   for n in cor.notes), cor.notes
    finally:
        cor.runner.close()


def test_a_record_without_a_load_channel_is_refused_with_its_columns(all_fmus, tmp_path, capsys):
    rec = _record(tmp_path, 2000.0, 3.0)
    rec.write_text(rec.read_text().replace("time,Tz", "time,torque", 1))
    (tmp_path / "r.toml").write_text(SIDECAR.replace('channels = { Tz = "N.m" }', 'channels = { torque = "N.m" }'))
    out = tmp_path / "out"
    assert main(["correlate", str(rec), "-o", str(out), "--fmu-dir", str(all_fmus), "--workers", "1"]) == 2
    err = capsys.readouterr().err
    assert "no interface-load channel" in err and "Tz" in err and "its columns: torque" in err, err
    assert str(rec) in err and not out.exists()


def test_a_misspelt_sidecar_key_is_said_and_the_inertia_used_is_reported(all_fmus, tmp_path):
    from cosim.analysis.records import sidecar_warnings

    rec = _record(tmp_path, 2000.0, 3.0)
    side = tmp_path / "r.toml"
    side.write_text(side.read_text().replace("dummy_inertia = 0.5", "dummy_inerta = 1.0").replace(
        "[test]", "[test]\noperator = \"A. N. Other\""))
    record = read_record(rec, require_sidecar=True)
    warnings = sidecar_warnings(record)
    assert len(warnings) == 1, warnings  # the misspelling, not the key that resembles none
    assert "unknown key 'dummy_inerta' in [load] (did you mean 'dummy_inertia'?)" in warnings[0]
    assert warnings[0].startswith(f"{side}:")
    cor = Correlator(record, fmu_dir=all_fmus)
    try:
        assert warnings[0] in cor.notes
        from cosim.correlation.report import dummy_inertia

        assert dummy_inertia(cor) == pytest.approx(cor.nominal("hd", "load_inertia"))
    finally:
        cor.runner.close()
