"""Master algorithms: Jacobi, Gauss-Seidel, iterative rollback, ECCO, extrapolation, multi-rate,
failure handling, results files, every shipped scenario from the CLI."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap

import numpy as np
import pytest
from conftest import ROOT, load_with_fmus

from cosim.engine.master import run_scenario
from cosim.model.scenario import load_scenario

STIFF = """
[experiment]
stop = {stop}
step = 2.5e-3
algorithm = "{algorithm}"
[units.hd]
fmu = "{fmus}/HarmonicDrive.fmu"
[units.hd.parameters]
load_inertia = 0.01
output_bearing_coulomb = 0.0
[units.solar_array]
fmu = "{fmus}/SolarArray.fmu"
[units.solar_array.parameters]
initial_modal_deflection = 1e-3
[[bonds]]
from = "hd"
to = "solar_array"
[record]
variables = ["solar_array.shaft_in_tau", "hd.shaft_out_w", "solar_array.modal_angle",
             "hd.angular_momentum", "solar_array.angular_momentum"]
"""


def stiff(tmp_path, fmus, algorithm, stop=0.5):
    p = tmp_path / f"stiff_{algorithm}.toml"
    p.write_text(STIFF.format(fmus=fmus, algorithm=algorithm, stop=stop))
    return load_scenario(p)


def test_iterative_converges_where_gauss_seidel_is_unstable(tmp_path, all_fmus):
    # Array root spring k = J (2 pi f1)^2 = 1.33e4 N.m/rad on an output body of 0.012 kg m^2:
    # coupling frequency 1054 rad/s, times H = 2.5e-3 s gives 2.6 > 2, beyond the stability
    # limit of any explicit coupling.  The implicit (theta = 1) iterative coupling is stable.
    gs = run_scenario(stiff(tmp_path, all_fmus, "gauss-seidel"), progress=False)
    it = run_scenario(stiff(tmp_path, all_fmus, "iterative"), progress=False)
    assert it.completed, it.error
    tau_it = np.abs(it.column("solar_array.shaft_in_tau"))
    k_delta = 150.0 * (2 * np.pi * 1.5) ** 2 * 1e-3  # initial spring torque
    assert tau_it.max() <= 1.05 * k_delta  # bounded by the initial deflection energy
    assert it.iterations > it.steps  # it really iterated
    if gs.completed:
        assert np.abs(gs.column("solar_array.shaft_in_tau")).max() > 1e6 * k_delta
    else:
        assert "output is" in gs.error  # grew to inf/nan: stopped and named


def test_unit_failure_keeps_records_and_names_unit_variable_time(tmp_path, all_fmus):
    res = run_scenario(stiff(tmp_path, all_fmus, "jacobi", stop=20.0), progress=False)
    assert not res.completed and res.stop_reason == "unit failure"
    assert "unit '" in res.error and "variable '" in res.error and "t = " in res.error
    assert len(res.time) > 10 and np.all(np.isfinite(res.time))
    assert res.time[-1] < 20.0


def test_iterative_needs_rollback_support(tmp_path, all_fmus):
    sc = stiff(tmp_path, all_fmus, "iterative", stop=0.01)
    from cosim.engine.master import Master
    from cosim.model.system import System

    system = System(sc)
    system.units["hd"].can_get_set_state = False  # as a unit without canGetAndSetFMUstate
    res = Master(system, progress=False).run()
    assert not res.completed and "cannot roll back" in res.error and "'hd'" in res.error


def _tz(res):
    return res.column("loads.Tz")


@pytest.fixture(scope="module")
def flight_runs(all_fmus):
    """Flight scenario (0.2 s) with Jacobi and Gauss-Seidel at H and H/2, from rest (the coupling
    error from a defined state; a steady start places the rotor and the flexspline at the first
    step, a jump that neither algorithm's step error describes)."""
    out = {}
    for alg in ("jacobi", "gauss-seidel"):
        for step, dec in ((1e-4, 1), (5e-5, 2)):
            sc = load_with_fmus("septa24_flight_microstep.toml", all_fmus,
                                {"experiment.stop": 0.2, "experiment.algorithm": alg,
                                 "experiment.step": step, "experiment.initial_state": "rest"})
            out[(alg, step)] = run_scenario(sc, decimation=dec, progress=False)
    return out


def test_jacobi_and_gauss_seidel_agree_within_step_error(flight_runs):
    # Both algorithms are first order in H.  The step error of each is estimated by Richardson
    # from the H and H/2 runs, err(H) ~ 2 |y_H - y_H/2| (p = 1).  Their difference must be
    # below the sum of their error estimates.
    for r in flight_runs.values():
        assert r.completed, r.error
    j, g = flight_runs[("jacobi", 1e-4)], flight_runs[("gauss-seidel", 1e-4)]
    j2, g2 = flight_runs[("jacobi", 5e-5)], flight_runs[("gauss-seidel", 5e-5)]
    n = min(len(j.time), len(j2.time))
    assert np.allclose(j.time[:n], j2.time[:n])
    rms = lambda x: float(np.sqrt(np.mean(x ** 2)))  # noqa: E731
    err_j = 2 * rms(_tz(j)[:n] - _tz(j2)[:n])
    err_g = 2 * rms(_tz(g)[:n] - _tz(g2)[:n])
    diff = rms(_tz(j)[:n] - _tz(g)[:n])
    assert diff < err_j + err_g, (diff, err_j, err_g)
    # and the two converge to each other as H halves (first order: about a factor 2)
    diff2 = rms(_tz(j2) - _tz(g2))
    assert diff2 < 0.75 * diff


def test_bond_energy_residuals_are_reported(flight_runs):
    r = flight_runs[("gauss-seidel", 1e-4)]
    names = set(r.bond_summary)
    assert names == {"sade-motor.coil1", "sade-motor.coil2", "motor-hd", "hd-slip_ring",
                     "slip_ring-solar_array"}
    for name, b in r.bond_summary.items():
        assert np.isfinite(b["energy_residual_J"]) and b["energy_transferred_J"] >= 0
        assert f"bond.{name}.energy_residual" in r.columns
    # the residual shrinks with the step (first-order coupling error)
    r2 = flight_runs[("gauss-seidel", 5e-5)]
    e1 = r.bond_summary["motor-hd"]["energy_residual_abs_J"]
    e2 = r2.bond_summary["motor-hd"]["energy_residual_abs_J"]
    assert e2 < 0.75 * e1


def test_ecco_adapts_and_conserves_energy_better(tmp_path, all_fmus):
    # ECCO (Sadjina et al. 2017) on the stiff-free breadboard mechanics: the step adapts to keep
    # every bond's energy residual below ecco_tolerance of the energy it carries, rejecting
    # steps that exceed it.  Compared with a fixed step equal to ecco_max_step, the relative
    # residual of the mechanical bond is smaller.
    over = {"experiment.stop": 0.05, "experiment.ecco_tolerance": 1e-3, "experiment.ecco_max_step": 1e-4,
            "experiment.ecco_min_step": 1e-6}
    sc = load_with_fmus("breadboard.toml", all_fmus, {**over, "experiment.algorithm": "ecco"})
    ecco = run_scenario(sc, progress=False)
    assert ecco.completed, ecco.error
    dt = np.diff(ecco.time)
    assert dt.min() < 0.99e-4 and dt.max() <= 1e-4 * (1 + 1e-9)  # really variable
    assert ecco.rejected_steps > 0
    fixed = run_scenario(load_with_fmus("breadboard.toml", all_fmus,
                                        {"experiment.stop": 0.05, "experiment.algorithm": "gauss-seidel"}),
                         progress=False)

    def rel(r):
        b = r.bond_summary["motor-hd"]
        return b["energy_residual_abs_J"] / b["energy_transferred_J"]

    assert rel(ecco) < rel(fixed)


def test_multirate_and_linear_extrapolation_run_and_converge(tmp_path, all_fmus):
    # The solar array steps every 4 macro steps; with linear extrapolation of its inputs the
    # result stays close to the single-rate run (first-order coupling error of 4 H).
    base = {"experiment.stop": 0.3, "experiment.algorithm": "jacobi", "solar_array.initial_modal_deflection": 1e-4,
            "experiment.initial_state": "rest"}
    ref = run_scenario(load_with_fmus("septa24_flight_microstep.toml", all_fmus, base), progress=False)
    sc = load_with_fmus("septa24_flight_microstep.toml", all_fmus,
                        {**base, "experiment.extrapolation": "linear"})
    sc.experiment.rates = {"solar_array": 4}
    mr = run_scenario(sc, progress=False)
    assert mr.completed and ref.completed
    a = ref.column("solar_array.modal_angle")
    b = mr.column("solar_array.modal_angle")
    assert np.max(np.abs(a - b)) < 0.02 * np.max(np.abs(a))


def test_results_files_and_metadata(tmp_path, all_fmus):
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "cosim", "run", str(ROOT / "scenarios" / "breadboard.toml"), "-o", str(out),
           "--fmu-dir", str(all_fmus), "--stop", "0.05", "--no-progress", "--no-figures"]
    p = subprocess.run(cmd, capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    from cosim.analysis.records import split_column

    header = [split_column(h)[0] for h in (out / "results.csv").read_text().splitlines()[0].split(",")]
    assert header[0] == "time" and "loads.Tz" in header
    data = np.loadtxt(out / "results.csv", delimiter=",", skiprows=1)
    assert data.shape[0] == 501
    meta = json.loads((out / "results.meta.json").read_text())
    assert meta["algorithm"] == "gauss-seidel" and meta["step"] == 1e-4 and meta["completed"]
    assert all(u["guid"] for u in meta["units"].values())
    from scipy.io import loadmat

    mat = loadmat(out / "results.mat")
    assert np.allclose(mat["loads__Tz"].ravel(), data[:, header.index("loads.Tz")])
    report = json.loads((out / "report.json").read_text())
    assert "Tz" in report["analysis"] and report["run"]["completed"]


SCENARIOS = sorted(p.name for p in (ROOT / "scenarios").glob("*.toml"))


@pytest.mark.parametrize("name", SCENARIOS)
def test_every_scenario_runs_from_the_cli(tmp_path, all_fmus, name):
    out = tmp_path / name
    cmd = [sys.executable, "-m", "cosim", "run", str(ROOT / "scenarios" / name), "-o", str(out),
           "--fmu-dir", str(all_fmus), "--stop", "0.05", "--no-progress"]
    p = subprocess.run(cmd, capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    assert (out / "results.csv").is_file() and (out / "report.json").is_file()
    assert list(out.glob("*.png")), "figures written"


def test_cli_bad_input_exits_2_with_one_line(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text(textwrap.dedent("""
        [experiment]
        stop = -1.0
        [units.a]
        fmu = "a.fmu"
    """))
    p = subprocess.run([sys.executable, "-m", "cosim", "run", str(bad), "-o", str(tmp_path / "o")],
                       capture_output=True, text=True)
    assert p.returncode == 2
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and f"{bad}:3:" in lines[0]
    assert "Traceback" not in p.stderr
