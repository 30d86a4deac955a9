"""Our FMUs in a host that is not a Python program: the Ecos engine (issue #6).

- The Ecos CLI (C++) runs our exported SSP with no environment set up: the libpython shim of
  cosim.interop.pyshim makes the pythonfmu binaries load CPython themselves.  Without the shim the CLI
  crashes; the launcher (python -m cosim.interop.ecos_launcher) then runs it with LD_PRELOAD.
- ecospy (Ecos in-process) gives the same interface torque as our master with the Jacobi algorithm
  to the last bit where no feed-through unit sits inside a chain (motor, breadboard); on the flight
  chain (slip ring between Harmonic Drive and array) Ecos delays a feed-through output by one step:
  tests/ecos_reference.py re-enacts Ecos' sequence and matches it exactly, and the difference with
  our master is first order in the step (docs/interoperability.md).
- The composite SADA FMU runs in Ecos too.
"""

from __future__ import annotations

import numpy as np
import pytest
from conftest import load_with_fmus
from ecos_reference import ecos_jacobi
from interop_support import (
    build_brush_slip_ring,
    ecos_unavailable,
    needs_gcc,
    read_ecos_csv,
    run_ecos_cli,
    third_party_scenario,
)

from cosim.engine.master import run_scenario
from cosim.interop.ssp import PARAMETER_SET
from cosim.interop.ssp_export import export_ssp

_why = ecos_unavailable()
pytestmark = pytest.mark.skipif(_why is not None, reason=f"Ecos cannot run here: {_why}")

H = 1e-4


def _ecospy_run(ssp_or_fmu, n_steps, identifiers, parameter_set=PARAMETER_SET, fmu_instance=None):
    from ecospy import EcosSimulation, EcosSimulationStructure

    if fmu_instance is None:
        sim = EcosSimulation(ssp_path=str(ssp_or_fmu), step_size=H)
    else:
        structure = EcosSimulationStructure()
        structure.add_model(fmu_instance, str(ssp_or_fmu))
        sim = EcosSimulation(structure=structure, step_size=H)
    try:
        sim.init(parameter_set=parameter_set)
        rows = [[sim.get_real(i) for i in identifiers]]
        for _ in range(n_steps):
            sim.step()
            rows.append([sim.get_real(i) for i in identifiers])
        sim.terminate()
    finally:
        sim.free()
    return np.asarray(rows)


def _jacobi(scenario, fmus, stop):
    # from rest: the documented bounds of the engines' difference were measured from rest (a steady
    # start places rotor and flexspline at the first step, which a one-step delay turns into a jolt)
    return load_with_fmus(scenario, fmus, {"experiment.stop": stop, "experiment.algorithm": "jacobi",
                                           "experiment.initial_state": "rest"})


@pytest.mark.parametrize("scenario", ["motor_fixed_load_microstep.toml", "breadboard.toml"])
def test_ecospy_matches_our_jacobi_exactly(all_fmus, tmp_path, scenario):
    stop = 0.1
    sc = _jacobi(scenario, all_fmus, stop)
    ssp = export_ssp(sc, tmp_path / "s.ssp")
    ours = run_scenario(sc, record=["loads.Tz"], progress=False).column("loads.Tz")
    theirs = _ecospy_run(ssp, len(ours) - 1, ["loads::Tz"])[:, 0]
    assert np.abs(ours).max() > 1e-3  # something happens
    np.testing.assert_allclose(theirs, ours, rtol=1e-12, atol=1e-15 * np.abs(ours).max())


def test_ecos_cli_runs_our_ssp_without_any_setup(all_fmus, tmp_path):
    sc = _jacobi("breadboard.toml", all_fmus, 0.05)
    ssp = export_ssp(sc, tmp_path / "breadboard.ssp")
    proc = run_ecos_cli(["simulate", "--path", str(ssp), "--stepSize", str(H), "--stopTime", "0.05",
                         "--parameterSet", PARAMETER_SET, "--noParallel", "-l", "warn"], cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr + proc.stdout
    cols = read_ecos_csv(tmp_path / "breadboard.csv")
    ours = run_scenario(sc, record=["loads.Tz"], progress=False).column("loads.Tz")
    tz = np.asarray(cols["loads::Tz"])
    # the CLI accumulates time and may end one step early (0.0499 s for stopTime 0.05)
    assert len(ours) - 1 <= len(tz) <= len(ours)
    n = len(tz)
    # its CSV writer prints 6 decimals (std::to_string): agreement to half a unit in the last place
    assert np.abs(tz - ours[:n]).max() <= 5e-7 + 1e-15
    np.testing.assert_allclose(cols["time"], np.arange(n) * H, atol=1e-9)


def test_without_the_shim_the_cli_crashes_and_the_launcher_runs_it(all_fmus, tmp_path):
    sc = _jacobi("motor_fixed_load_microstep.toml", all_fmus, 0.01)
    ssp = export_ssp(sc, tmp_path / "plain.ssp", shim=False)
    args = ["simulate", "--path", str(ssp), "--stepSize", str(H), "--stopTime", "0.01", "--parameterSet",
            PARAMETER_SET, "-l", "warn"]
    bare = run_ecos_cli(args, cwd=tmp_path)
    assert bare.returncode != 0  # pythonfmu binary without CPython in the process: segmentation fault
    launched = run_ecos_cli(args, cwd=tmp_path, preload=True)
    assert launched.returncode == 0, launched.stderr
    tz = np.asarray(read_ecos_csv(tmp_path / "plain.csv")["loads::Tz"])
    ours = run_scenario(sc, record=["loads.Tz"], progress=False).column("loads.Tz")
    assert len(tz) >= len(ours) - 1
    assert np.abs(tz - ours[: len(tz)]).max() <= 5e-7 + 1e-15


def test_shim_without_libpython_says_what_is_missing(all_fmus, tmp_path, monkeypatch):
    """A host without the build machine's libpython gets one clear line; SADA_LIBPYTHON points to one."""
    import cosim.interop.pyshim as pyshim

    real, _ = pyshim.libpython()
    monkeypatch.setattr(pyshim, "libpython", lambda: (tmp_path / "nowhere" / "libpython3.11.so.1.0",
                                                      "libpython-missing.so.1.0"))
    sc = _jacobi("motor_fixed_load_microstep.toml", all_fmus, 0.01)
    ssp = export_ssp(sc, tmp_path / "nolib.ssp")
    args = ["simulate", "--path", str(ssp), "--stepSize", str(H), "--stopTime", "0.01", "--parameterSet",
            PARAMETER_SET, "-l", "warn"]
    proc = run_ecos_cli(args, cwd=tmp_path)
    assert "needs CPython's shared library libpython-missing.so.1.0" in proc.stderr
    assert "SADA_LIBPYTHON" in proc.stderr
    ok = run_ecos_cli(args, cwd=tmp_path, extra_env={"SADA_LIBPYTHON": str(real)})
    assert ok.returncode == 0 and "error" not in ok.stderr, ok.stderr
    tz = np.asarray(read_ecos_csv(tmp_path / "nolib.csv")["loads::Tz"])
    ours = run_scenario(sc, record=["loads.Tz"], progress=False).column("loads.Tz")
    assert np.abs(tz - ours[: len(tz)]).max() <= 5e-7 + 1e-15


def test_launcher_refuses_runs_ecos_would_crash_on(tmp_path):
    proc = run_ecos_cli(["simulate", "--path", "x.ssp", "--stepSize", "1e-4", "--stopTime", "5e-4"], cwd=tmp_path,
                        preload=True)
    assert proc.returncode == 2 and "fewer than 10 steps" in proc.stderr


def test_flight_chain_difference_is_explained_and_bounded(all_fmus, tmp_path):
    """Ecos' one-step feed-through delay through the slip ring, re-enacted exactly, O(H) vs ours."""
    stop = 0.1
    sc = _jacobi("septa24_flight_microstep.toml", all_fmus, stop)
    ssp = export_ssp(sc, tmp_path / "flight.ssp")
    n = int(round(stop / H))
    ours = run_scenario(sc, record=["loads.Tz"], progress=False).column("loads.Tz")
    theirs = _ecospy_run(ssp, n, ["loads::Tz"])[:, 0]
    reenacted = ecos_jacobi(sc, n, ["loads.Tz"])[:, 0]
    scale = np.abs(ours).max()
    np.testing.assert_allclose(theirs, reenacted, rtol=1e-12, atol=1e-15 * scale)  # the explanation holds
    rel = np.abs(theirs - ours).max() / scale
    assert 0 < rel <= 250.0 * H  # documented bound: max |dTz| <= 250 H/s max |Tz| (measured ~186 H/s)


@needs_gcc
def test_ecos_applies_the_ssp_linear_transformations(all_fmus, tmp_path):
    tp = tmp_path / "tp"
    build_brush_slip_ring(tp)
    sc = third_party_scenario("breadboard_c_slip_ring.toml", all_fmus, tp,
                              {"experiment.stop": 0.05, "experiment.algorithm": "jacobi"})
    ssp = export_ssp(sc, tmp_path / "c.ssp")
    ours = run_scenario(sc, record=["loads.Tz", "slip_ring.angle_out_deg"], progress=False)
    theirs = _ecospy_run(ssp, len(ours.time) - 1, ["loads::Tz", "slip_ring::angle_out_deg"])
    np.testing.assert_allclose(theirs, ours.data[:, :2], rtol=1e-12, atol=1e-18)
    assert np.abs(ours.column("slip_ring.angle_out_deg")).max() > 0


def test_composite_fmu_runs_in_ecos(all_fmus, tmp_path):
    from cosim.interop.composite import export_fmu

    stop = 0.05
    sc = load_with_fmus("breadboard.toml", all_fmus, {"experiment.stop": stop})
    fmu = export_fmu(sc, tmp_path / "SADA.fmu")
    ours = run_scenario(sc, record=["loads.Tz"], progress=False).column("loads.Tz")
    theirs = _ecospy_run(fmu, len(ours) - 1, ["sada::Tz"], parameter_set=None, fmu_instance="sada")[:, 0]
    np.testing.assert_allclose(theirs, ours, rtol=1e-12, atol=1e-15 * np.abs(ours).max())
    proc = run_ecos_cli(["simulate", "--path", str(fmu), "--stepSize", str(H), "--stopTime", str(stop),
                         "-l", "warn"], cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    tz = np.asarray(read_ecos_csv(tmp_path / "SADA.csv")["instance::Tz"])
    assert len(tz) >= len(ours) - 1
    assert np.abs(tz - ours[: len(tz)]).max() <= 5e-7 + 1e-15
