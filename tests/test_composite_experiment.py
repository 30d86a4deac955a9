"""The composite FMU's defaults (cosim export-fmu): DefaultExperiment, the output interval its
description gives, the platforms it declares, and fmpy's default run showing the micro-step line
where it is."""

from __future__ import annotations

import zipfile

import numpy as np
import pytest
from conftest import load_with_fmus

from cosim.interop.composite import checked_platforms, export_fmu

STOP = 0.6  # s: fmpy's default output interval stays within 1 ms up to 0.8 s (1000 samples of 0.8 ms)


@pytest.fixture(scope="module")
def flight(all_fmus, tmp_path_factory):
    sc = load_with_fmus("septa24_flight_microstep.toml", all_fmus, {"experiment.stop": STOP})
    return sc, export_fmu(sc, tmp_path_factory.mktemp("composite") / "SADA.fmu")


def test_default_experiment_and_output_interval(flight):
    from fmpy import read_model_description

    sc, fmu = flight
    md = read_model_description(str(fmu))
    de = md.defaultExperiment
    assert (float(de.startTime), float(de.stopTime), float(de.stepSize)) == (0.0, STOP, sc.experiment.step)
    # 500 Hz: the highest band edge of the scenario's requirement mask; 1 / (2 x 500 Hz) = 1 ms
    assert "at most 1 ms resolves [0:500] Hz" in md.description
    assert "f_mu = 64 x 0.3704 full steps/s = 23.7 Hz and its harmonics up to 21 f_mu = 497.8 Hz" in md.description
    assert "22 f_mu = 521.5 Hz appears at 478.5 Hz" in md.description  # 1000 - 521.5 Hz
    assert "runs up to 0.8 s" in md.description


def test_declared_platforms_are_the_binaries_it_holds(flight):
    from fmpy import supported_platforms

    _, fmu = flight
    with zipfile.ZipFile(fmu) as zf:
        entries = {n: zf.read(n) for n in zf.namelist() if n.startswith("binaries/")}
    folders = sorted({n.split("/")[1] for n in entries})
    assert sorted(supported_platforms(str(fmu))) == folders and "linux64" in folders
    _, kept, dropped = checked_platforms(entries, "SADA")
    assert kept == folders and dropped == {}  # each folder holds a library of its platform's format


def test_a_platform_without_its_library_is_left_out(flight):
    _, fmu = flight
    with zipfile.ZipFile(fmu) as zf:
        entries = {n: zf.read(n) for n in zf.namelist()}
    linux = entries["binaries/linux64/SADA.so"]
    fake = dict(entries)
    fake["binaries/win64/SADA.dll"] = linux  # an ELF file where a Windows DLL belongs
    fake["binaries/darwin64/README.txt"] = b"no library"
    fake["binaries/linux32/SADA.so"] = linux
    out, kept, dropped = checked_platforms(fake, "SADA")
    assert kept == ["linux64"]
    assert dropped["win64"] == "SADA.dll is not a win64 library" and dropped["darwin64"] == "no SADA.dylib"
    assert "linux32" in dropped and not any(n.startswith(("binaries/win64", "binaries/darwin64", "binaries/linux32"))
                                            for n in out)
    stripped = dict(entries)
    stripped["binaries/linux64/SADA.so"] = linux.replace(b"fmi2DoStep\0", b"fmi2DoStop\0")
    assert checked_platforms(stripped, "SADA")[2]["linux64"].endswith("does not export fmi2DoStep")


def test_fmpy_default_run_shows_the_microstep_line(flight):
    """No output_interval: fmpy samples at stepSize doubled to 0.8 ms (750 samples over 0.6 s).  The
    strongest line in [10:100] Hz is the micro-step rate 23.704 Hz within 0.1 Hz (Hann window,
    zero-padded 16x; the bin is 1.7 Hz), with the amplitude of the same run sampled at the macro step
    within 0.1 %: nothing folds onto it."""
    from fmpy import simulate_fmu
    from scipy.signal import windows

    sc, fmu = flight
    f_mu = 0.37037 * 64
    res = simulate_fmu(str(fmu), output=["Tz"])
    dt = float(np.diff(res["time"]).mean())
    assert dt == pytest.approx(8 * sc.experiment.step) and dt <= 1e-3
    fine = simulate_fmu(str(fmu), output=["Tz"], output_interval=sc.experiment.step)

    def line(r, f):
        x = r["Tz"] - r["Tz"].mean()
        w = windows.hann(len(x), sym=False)
        t = r["time"] - r["time"][0]
        return abs(2.0 / w.sum() * np.dot(x * w, np.exp(-2j * np.pi * f * t)))

    x = res["Tz"] - res["Tz"].mean()
    w = windows.hann(len(x), sym=False)
    a = np.abs(np.fft.rfft(x * w, 16 * len(x)))
    f = np.fft.rfftfreq(16 * len(x), dt)
    band = (f > 10) & (f < 100)
    peak = f[band][np.argmax(a[band])]
    assert peak == pytest.approx(f_mu, abs=0.1)
    assert line(res, f_mu) == pytest.approx(line(fine, f_mu), rel=1e-3)
    assert line(res, f_mu) > 1e-2  # N.m: the line is there, not a floor
