"""Designs of experiments (cosim.doe): designs, the paper's findings on short runs, resume, crashes,
dask vs process pool, the ``cosim doe`` command."""

from __future__ import annotations

import csv
import json
import math
import os
import re
import shutil
import signal
import tempfile
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import ROOT

from cosim.doe import (
    DoeOptions,
    build_design,
    datasheet_spreads,
    execute_run,
    load_doe,
    monte_carlo_draws,
    plan_doe,
    rank,
    run_doe,
)
from cosim.errors import InputError

SCEN = ROOT / "scenarios"


def write_doe(tmp_path: Path, body: str, name: str = "doe.toml") -> Path:
    p = tmp_path / name
    p.write_text(textwrap.dedent(body).replace("@SCEN@", str(SCEN)))
    return p


def read_summary(path: Path) -> list[dict]:
    """Rows of ``summary.csv`` keyed by column name without its unit (``Tz_rms [N.m]`` -> ``Tz_rms``)."""
    from cosim.analysis.records import split_column

    with open(path / "summary.csv") as fh:
        return [{split_column(k)[0]: v for k, v in row.items()} for row in csv.DictReader(fh)]


# ------------------------------------------------------------------------------------------
# designs
# ------------------------------------------------------------------------------------------
def test_full_factorial_count_and_levels(tmp_path):
    p = write_doe(tmp_path, """
        scenario = "@SCEN@/breadboard.toml"
        design = "full_factorial"
        [[factor]]
        parameter = "sade.microsteps"
        levels = [1, 4, 16]
        [[factor]]
        parameter = "hd.stiffness"
        range = [1.0e4, 2.0e4]
        count = 3
        [[factor]]
        parameter = "slip_ring.coulomb"
        range = [0.01, 1.0]
        count = 3
        scale = "log"
    """)
    spec = load_doe(p)
    runs = build_design(spec, lambda name: 0.0)
    assert len(runs) == 27
    combos = {(r["sade.microsteps"], r["hd.stiffness"], round(r["slip_ring.coulomb"], 12)) for r in runs}
    assert len(combos) == 27
    assert sorted({r["hd.stiffness"] for r in runs}) == [1.0e4, 1.5e4, 2.0e4]
    assert sorted(round(r["slip_ring.coulomb"], 12) for r in runs[:3]) == [0.01, 0.1, 1.0]
    # first factor varies slowest; integer levels stay integers
    assert [r["sade.microsteps"] for r in runs[:9]] == [1] * 9
    assert isinstance(runs[0]["sade.microsteps"], int)


def test_latin_hypercube_strata_and_seed(tmp_path):
    body = """
        scenario = "@SCEN@/breadboard.toml"
        design = "latin_hypercube"
        seed = {seed}
        n = 12
        [[factor]]
        parameter = "hd.stiffness"
        range = [1.0e4, 2.0e4]
        [[factor]]
        parameter = "slip_ring.coulomb"
        range = [0.001, 0.1]
        scale = "log"
        [[factor]]
        parameter = "hd.mesh_coulomb"
        distribution = "normal"
        spread = 0.2
        [[factor]]
        parameter = "sade.microsteps"
        levels = [1, 2, 4, 8]
    """
    from scipy.stats import norm

    nominal = {"hd.mesh_coulomb": 1.5e-3}
    runs = build_design(load_doe(write_doe(tmp_path, body.format(seed=3))), nominal.get)
    n = 12
    assert len(runs) == n
    unit = {
        "hd.stiffness": [(r["hd.stiffness"] - 1e4) / 1e4 for r in runs],
        "slip_ring.coulomb": [(math.log10(r["slip_ring.coulomb"]) + 3) / 2 for r in runs],
        "hd.mesh_coulomb": [norm.cdf((r["hd.mesh_coulomb"] - 1.5e-3) / 3e-4) for r in runs],
    }
    for name, u in unit.items():
        strata = sorted(int(math.floor(x * n)) for x in u)
        assert strata == list(range(n)), name  # exactly one sample in each of the n strata
    # discrete levels: each level taken n / 4 times
    assert sorted(r["sade.microsteps"] for r in runs) == sorted([1, 2, 4, 8] * 3)
    again = build_design(load_doe(write_doe(tmp_path, body.format(seed=3), "b.toml")), nominal.get)
    other = build_design(load_doe(write_doe(tmp_path, body.format(seed=4), "c.toml")), nominal.get)
    assert again == runs
    assert other != runs


def test_monte_carlo_statistics():
    n = 2000
    rng = np.random.default_rng(11)
    draws = monte_carlo_draws({"a.k": 0.6, "b.c": 2.0e-3}, {"a.k": 0.05, "b.c": 0.30}, n, rng, truncate=3.0)
    for name, nom, s in (("a.k", 0.6, 0.05), ("b.c", 2.0e-3, 0.30)):
        x = np.array([d[name] for d in draws])
        sigma = nom * s
        sd_trunc = sigma * 0.98654  # std of a standard normal truncated at +-3
        assert abs(x.mean() - nom) < 4 * sigma / math.sqrt(n)
        assert abs(x.std(ddof=1) - sd_trunc) < 4 * sd_trunc / math.sqrt(2 * (n - 1))
        assert np.all(np.abs(x - nom) <= 3 * sigma * (1 + 1e-12))
    u = monte_carlo_draws({"a.k": 1.0}, {"a.k": 0.1}, n, np.random.default_rng(1), distribution="uniform")
    x = np.array([d["a.k"] for d in u])
    assert abs(x.std(ddof=1) - 0.1) < 4 * 0.1 / math.sqrt(2 * n)
    assert x.min() >= 1 - 0.1 * math.sqrt(3) and x.max() <= 1 + 0.1 * math.sqrt(3)


def test_datasheet_spreads_and_monte_carlo_plan(all_fmus):
    plan = plan_doe(SCEN / "doe" / "monte_carlo_spreads.toml", fmu_dir=all_fmus)
    sp = datasheet_spreads(plan.scenario)
    assert sp["motor.torque_constant"] == 0.05
    assert sp["motor.detent_torque"] == 0.20
    assert sp["hd.stiffness_k1"] == 0.10
    assert "hd.ratio" not in sp and "motor.rotor_teeth" not in sp
    assert plan.spreads["slip_ring.coulomb"] == 0.30  # explicit spreads of the DoE file
    assert len(plan.runs) == 24
    km = np.array([r["motor.torque_constant"] for r in plan.runs])
    assert np.all(np.abs(km / 0.6 - 1) <= 3 * 0.05 + 1e-12) and np.ptp(km) > 0
    assert "sade.microsteps" not in plan.runs[0]  # integers and unspread parameters stay put
    assert plan_doe(SCEN / "doe" / "monte_carlo_spreads.toml", fmu_dir=all_fmus).runs == plan.runs


def test_shipped_doe_files_plan(all_fmus):
    counts = {"paper_fig14_microsteps": 7, "paper_fig15_18_solar_array": 9, "peak_current": 6,
              "monte_carlo_spreads": 24, "lhs_example": 8}
    for name, n in counts.items():
        plan = plan_doe(SCEN / "doe" / f"{name}.toml", fmu_dir=all_fmus)
        assert len(plan.runs) == n, name


def test_bad_doe_files_name_the_line(tmp_path, all_fmus):
    p = write_doe(tmp_path, """
        scenario = "@SCEN@/breadboard.toml"
        design = "full_factorial"
        [[factor]]
        parameter = "sade.microsteps"
        levels = [1, 2]
        [[factor]]
        parameter = "hd.stifness"
        levels = [1.0e4, 2.0e4]
    """)
    with pytest.raises(InputError, match=r"doe.toml:8: .*no variable 'stifness' \(did you mean 'stiffness'\?\)"):
        plan_doe(p, fmu_dir=all_fmus)
    p = write_doe(tmp_path, """
        scenario = "@SCEN@/breadboard.toml"
        design = "latin_hypercube"
        n = 4
        [[factor]]
        parameter = "hd.stiffness"
        levels = [1, 2]
        range = [0, 1]
    """, "b.toml")
    with pytest.raises(InputError, match=r"b.toml:5: factor 1: give either levels"):
        load_doe(p)
    with pytest.raises(InputError, match="design 'fractional' unknown"):
        load_doe(write_doe(tmp_path, 'scenario = "x.toml"\ndesign = "fractional"\n', "c.toml"))


def test_sensitivity_ranks_the_parameter_that_matters():
    rng = np.random.default_rng(0)
    a, b, c = rng.random(30), rng.random(30), rng.random(30)
    y = 2.0 * a + 0.2 * b + 0.01 * rng.standard_normal(30)
    res = rank({"x.b": b, "x.a": a, "x.c": c}, y)
    assert [r["parameter"] for r in res["ranking"]][:2] == ["x.a", "x.b"]
    assert res["r2"] > 0.99
    assert res["ranking"][0]["src"] > 0.9


# ------------------------------------------------------------------------------------------
# the paper's findings, on short runs
# ------------------------------------------------------------------------------------------
MICROSTEPS = """
    title = "microsteps, motor alone"
    scenario = "@SCEN@/motor_fixed_load_microstep.toml"
    design = "full_factorial"
    [base]
    experiment.stop = 0.3
    [[factor]]
    parameter = "sade.microsteps"
    levels = [1, 4, 16, 64]
    [analysis]
    channels = ["Tz"]
    bands = [[0, 20], [20, 500]]
    settle_time = 0.1
"""


def test_microsteps_lower_the_emission(tmp_path, all_fmus):
    # Motor alone on a fixed load at 10 full steps/s (0.4 A): the rotor makes a damped step
    # response to every (micro-)step, so the stator reaction Tz carries the micro-step rate
    # 10 mu Hz and its harmonics, with an amplitude that shrinks with the step size pi/(2 Nr mu).
    # The band [20:500] Hz lies above the full-step rate (10 Hz) and its first harmonic, where the
    # full-step ripple of mu = 1 lives, and contains the micro-step lines up to mu = 32.
    # Measured (0.3 s, 0.2 s analysed): peak 4.33e-2, 2.26e-2, 1.87e-2, 2.29e-4 N.m for mu = 1, 4, 16, 64.
    out = tmp_path / "ms"
    res = run_doe(write_doe(tmp_path, MICROSTEPS), out, workers=2, progress=False, figures=False, fmu_dir=all_fmus)
    assert res.ok == 4 and res.failed == 0
    rows = read_summary(out)
    assert [int(r["sade.microsteps"]) for r in rows] == [1, 4, 16, 64]
    for col in ("Tz_20-500Hz_peak", "Tz_20-500Hz_rms", "Tz_rms"):
        levels = [float(r[col]) for r in rows]
        assert all(b < a for a, b in zip(levels, levels[1:], strict=False)), (col, levels)
    assert float(rows[0]["Tz_20-500Hz_peak"]) > 50 * float(rows[-1]["Tz_20-500Hz_peak"])
    top = res.sensitivity["channels"]["Tz"]["20-500Hz"]["ranking"][0]
    assert top["parameter"] == "sade.microsteps" and top["src"] < -0.5
    # motorization is reported per run
    assert all(r["motorization_pass"] == "true" and float(r["motorization_factor"]) > 2 for r in rows)


SOLAR_ARRAY = """
    title = "solar array"
    scenario = "@SCEN@/septa24_flight_microstep.toml"
    design = "full_factorial"
    [base]
    experiment.stop = 0.5
    sade.microsteps = 64
    sade.peak_current = 0.4
    sade.step_rate = 2.8
    [[factor]]
    parameter = "solar_array.inertia"
    levels = [50.0, 500.0]
    [[factor]]
    parameter = "solar_array.first_frequency"
    levels = [0.5, 5.0]
    [analysis]
    channels = ["Tz"]
    bands = [[0, 20], [20, 500]]
    settle_time = 0.1
"""


def test_solar_array_changes_low_band_only(tmp_path, all_fmus):
    # Flight chain at 0.7 Hz motor frequency (2.8 full steps/s), 64 micro-steps, 0.4 A, 0.5 s.
    # Band levels are FFT line amplitudes (flat top), as in the paper's figures: the Welch rms of
    # [20:100] Hz in so short a window is dominated by leakage of the large low-frequency torque.
    # Measured: [0:20] peak 2.3e-2 .. 0.48 N.m; [20:500] peak 1.081e-2 .. 1.101e-2 N.m (the
    # 179 Hz micro-step line).
    out = tmp_path / "sa"
    res = run_doe(write_doe(tmp_path, SOLAR_ARRAY), out, workers=2, progress=False, figures=True, fmu_dir=all_fmus)
    assert res.ok == 4
    rows = read_summary(out)
    low = [float(r["Tz_0-20Hz_peak"]) for r in rows]
    high = [float(r["Tz_20-500Hz_peak"]) for r in rows]
    assert max(low) / min(low) > 5.0, low
    assert max(high) / min(high) < 1.05, high
    # the flight scenario's mask: a 0.4 s window resolves nothing below 12.5 Hz, so no run can pass
    # its [0.01:1] Hz band (docs/analysis.md); summary.csv says so instead of a sentinel margin
    assert all(r["Tz_status"] in ("fail", "not evaluated") and r["Tz_pass"] != "true" for r in rows), rows
    # overlay per band, waterfall, effects
    names = {p.name for p in res.figures}
    assert {"overlay_Tz_0-20Hz.png", "overlay_Tz_20-500Hz.png", "waterfall_Tz.png", "effects_Tz.png"} <= names
    assert all(p.stat().st_size > 1000 for p in res.figures)


# ------------------------------------------------------------------------------------------
# execution: resume, crashes, dask
# ------------------------------------------------------------------------------------------
SMALL = """
    title = "small"
    scenario = "@SCEN@/motor_fixed_load_microstep.toml"
    design = "full_factorial"
    [base]
    experiment.stop = 0.15
    [[factor]]
    parameter = "sade.microsteps"
    levels = [1, 8, 64]
    [analysis]
    channels = ["Tz"]
    bands = [[0, 50], [50, 500]]
    settle_time = 0.05
"""


@pytest.fixture(scope="module")
def small_sweep(tmp_path_factory, all_fmus):
    d = tmp_path_factory.mktemp("small")
    doe = write_doe(d, SMALL)
    res = run_doe(doe, d / "pool", workers=2, progress=False, figures=False, fmu_dir=all_fmus)
    assert res.ok == 3
    return doe, d / "pool"


def test_runs_are_written_one_folder_each(small_sweep):
    _, out = small_sweep
    for i in range(3):
        d = out / "runs" / f"{i:04d}"
        status = json.loads((d / "status.json").read_text())
        assert status["status"] == "ok" and status["error"] is None
        params = json.loads((d / "params.json").read_text())
        assert params["parameters"] == {"sade.microsteps": [1, 8, 64][i]}
        report = json.loads((d / "report.json").read_text())
        assert "Tz" in report["analysis"] and report["motorization"]["pass"]
        assert (d / "spectra.npz").is_file()
    design = json.loads((out / "design.json").read_text())
    assert len(design["runs"]) == 3
    assert json.loads((out / "summary.json").read_text())["ok"] == 3


def test_resume_runs_only_what_is_missing(small_sweep, tmp_path, all_fmus):
    doe, ref = small_sweep
    out = tmp_path / "copy"
    shutil.copytree(ref, out)
    shutil.rmtree(out / "runs" / "0001")
    with pytest.raises(InputError, match="already holds a sweep"):
        run_doe(doe, out, workers=1, progress=False, figures=False, fmu_dir=all_fmus)
    res = run_doe(doe, out, workers=1, resume=True, progress=False, figures=False, fmu_dir=all_fmus)
    assert res.ran == [1] and res.skipped == [0, 2] and res.ok == 3
    assert (out / "summary.csv").read_text() == (ref / "summary.csv").read_text()
    # a run folder without status.json (interrupted mid-write) is not done either
    (out / "runs" / "0002" / "status.json").unlink()
    res = run_doe(doe, out, workers=1, resume=True, progress=False, figures=False, fmu_dir=all_fmus)
    assert res.ran == [2]
    # another design cannot resume this sweep
    changed = write_doe(tmp_path, SMALL.replace("[1, 8, 64]", "[1, 8, 32]"), "changed.toml")
    with pytest.raises(InputError, match="started from another design"):
        run_doe(changed, out, resume=True, progress=False, figures=False, fmu_dir=all_fmus)


def segfault_on_inductance_0021(task: dict, env) -> dict:
    """Task function of a sweep: the worker of the run with ``motor.inductance = 0.021`` dies by
    SIGSEGV (what a native crash in a unit does), the others run as usual."""
    if task["values"].get("motor.inductance") == 0.021:
        os.kill(os.getpid(), signal.SIGSEGV)
    return execute_run(task, env)


def hang_on_2_segfault_on_8_microsteps(task: dict, env) -> dict:
    """Task function of a sweep: the run with 2 microsteps hangs, the one with 8 kills its worker
    by SIGSEGV after its FMUs were extracted and it ran."""
    steps = task["values"].get("sade.microsteps")
    if steps == 2:
        time.sleep(3600)
    result = execute_run(task, env)
    if steps == 8:
        os.kill(os.getpid(), signal.SIGSEGV)
    return result


def test_crashed_worker_and_failing_unit_do_not_lose_the_sweep(tmp_path, all_fmus):
    doe = write_doe(tmp_path, """
        scenario = "@SCEN@/motor_fixed_load_microstep.toml"
        design = "full_factorial"
        [base]
        experiment.stop = 0.1
        [[factor]]
        parameter = "motor.inductance"
        levels = [0.02, 0.021, 0.0, 0.022]
        [analysis]
        channels = ["Tz"]
        settle_time = 0.02
    """)
    out = tmp_path / "crash"
    res = run_doe(doe, out, DoeOptions(workers=2, progress=False, figures=False, fmu_dir=all_fmus,
                                       run=segfault_on_inductance_0021))
    rows = read_summary(out)
    assert [r["status"] for r in rows] == ["ok", "failed", "failed", "ok"], [(r["status"], r["error"]) for r in rows]
    assert "SIGSEGV" in rows[1]["error"]
    assert "unit 'motor'" in rows[2]["error"]  # inductance 0 (inside min 0): the unit refuses
    assert res.ok == 2 and res.failed == 2
    # --resume skips failed runs; --retry-failed runs them again (with the normal task)
    res = run_doe(doe, out, workers=2, resume=True, progress=False, figures=False, fmu_dir=all_fmus)
    assert res.ran == []
    res = run_doe(doe, out, workers=2, resume=True, retry_failed=True, progress=False, figures=False,
                  fmu_dir=all_fmus)
    assert res.ran == [1, 2]
    assert [r["status"] for r in read_summary(out)] == ["ok", "ok", "failed", "ok"]


def test_timed_out_and_crashed_runs_leave_nothing_behind(tmp_path, all_fmus, monkeypatch):
    # A run that hangs is killed at the timeout and its worker replaced; a worker that dies after a
    # run has been extracted and run leaves its FMU folders in the sweep's private folder, which goes.
    tmp = tmp_path / "tmp"
    tmp.mkdir()
    monkeypatch.setenv("TMPDIR", str(tmp))  # the workers' temporary folders
    monkeypatch.setattr(tempfile, "tempdir", str(tmp))  # and the parent's
    doe = write_doe(tmp_path, SMALL.replace("[1, 8, 64]", "[1, 2, 4, 8, 16]"))
    res = run_doe(doe, tmp_path / "out", workers=2, timeout=6.0, progress=False, figures=False, fmu_dir=all_fmus,
                  run=hang_on_2_segfault_on_8_microsteps)
    rows = read_summary(tmp_path / "out")
    assert [r["status"] for r in rows] == ["ok", "failed", "ok", "failed", "ok"], [
        (r["status"], r["error"]) for r in rows]
    assert "timed out after 6 s" in rows[1]["error"] and "SIGSEGV" in rows[3]["error"]
    assert res.ok == 3 and res.ran == [0, 1, 2, 3, 4]
    assert list(tmp.iterdir()) == []


def test_worker_extraction_cache_gives_every_run_a_fresh_copy(tmp_path, build_fmu):
    from cosim.doe.worker_env import ExtractionCache
    from cosim.fmi import archive as fmu_archive

    calls = []

    def extract(path):
        calls.append(path)
        return fmu_archive.safe_extract(path)

    def files(d: Path) -> dict:
        return {str(p.relative_to(d)): (p.read_bytes(), p.stat().st_mode & 0o777) for p in d.rglob("*")
                if p.is_file()}

    fmu = tmp_path / "unit.fmu"
    shutil.copy(build_fmu("SlipRing"), fmu)
    cache = ExtractionCache(tmp_path / "cache", extract)
    a, b = cache(fmu), cache(fmu)
    assert len(calls) == 1 and a != b  # checked and extracted once, one folder per run
    ref = fmu_archive.safe_extract(fmu)
    assert files(a) == files(b) == files(ref)  # same bytes and modes as a fresh extraction
    # what a run writes into its folder does not reach the next run
    (a / "modelDescription.xml").write_text("changed")
    (a / "resources" / "extra.txt").write_text("left by a run")
    shutil.rmtree(b)  # Unit.free removes its folder
    assert files(cache(fmu)) == files(ref)
    # other bytes at the same path are extracted again
    shutil.copy(build_fmu("HarmonicDrive"), fmu)
    c = cache(fmu)
    assert len(calls) == 2 and files(c)["modelDescription.xml"] != files(ref)["modelDescription.xml"]
    # a bad archive is reported against the scenario's file, as safe_extract does
    fmu.write_bytes(b"not a zip")
    with pytest.raises(InputError, match=re.escape(f"{fmu}: not an FMU")):
        cache(fmu)
    shutil.rmtree(ref)


def test_a_sweep_that_fails_to_plan_leaves_no_worker(tmp_path, all_fmus):
    import multiprocessing

    before = set(multiprocessing.active_children())
    bad = write_doe(tmp_path, SMALL.replace('"sade.microsteps"', '"sade.microstep"'))
    with pytest.raises(InputError, match="microsteps"):  # the pool was started while planning
        run_doe(bad, tmp_path / "bad", workers=2, progress=False, figures=False, fmu_dir=all_fmus)
    assert set(multiprocessing.active_children()) <= before


def test_dask_local_cluster_gives_the_process_pool_table(small_sweep, tmp_path, all_fmus):
    distributed = pytest.importorskip("distributed")
    doe, ref = small_sweep
    with distributed.LocalCluster(n_workers=2, processes=True, threads_per_worker=1, dashboard_address=None,
                                  silence_logs=40) as cluster:
        res = run_doe(doe, tmp_path / "dask", scheduler=cluster.scheduler_address, progress=False, figures=False,
                      fmu_dir=all_fmus)
    assert res.ok == 3
    assert (tmp_path / "dask" / "summary.csv").read_text() == (ref / "summary.csv").read_text()
    for i in range(3):
        a = json.loads((tmp_path / "dask" / "runs" / f"{i:04d}" / "report.json").read_text())
        b = json.loads((ref / "runs" / f"{i:04d}" / "report.json").read_text())
        assert a == b


def test_cli(tmp_path, all_fmus, capsys):
    from cosim.cli import main

    doe = write_doe(tmp_path, SMALL.replace("[1, 8, 64]", "[4, 32]"))
    rc = main(["doe", str(doe), "-o", str(tmp_path / "cli"), "--fmu-dir", str(all_fmus), "--no-progress",
               "--no-figures", "--workers", "1", "--stop", "0.12"])
    out = capsys.readouterr().out
    assert rc == 0, out
    assert "2 runs (2 ran, 0 done before), 2 ok, 0 failed" in out
    assert "most sensitive to sade.microsteps" in out
    assert json.loads((tmp_path / "cli" / "design.json").read_text())["runs"][1]["parameters"] == {
        "sade.microsteps": 32}
    bad = write_doe(tmp_path, SMALL.replace('"sade.microsteps"', '"sade.microstep"'), "bad.toml")
    rc = main(["doe", str(bad), "-o", str(tmp_path / "bad"), "--fmu-dir", str(all_fmus)])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1
    assert err[0].startswith("error: ") and "bad.toml:" in err[0] and "microsteps" in err[0]


def test_latin_hypercube_sweep_ranks_and_draws(tmp_path, all_fmus):
    # 13 short runs (more than the overlay legend takes: a colour bar keys the runs instead)
    doe = write_doe(tmp_path, """
        title = "lhs"
        scenario = "@SCEN@/motor_fixed_load_microstep.toml"
        design = "latin_hypercube"
        seed = 5
        n = 13
        [base]
        experiment.stop = 0.1
        [[factor]]
        parameter = "motor.detent_torque"
        range = [0.0, 0.03]
        [[factor]]
        parameter = "motor.viscous_damping"
        range = [1.0e-4, 4.0e-4]
        [analysis]
        channels = ["Tz"]
        bands = [[0, 500]]
        settle_time = 0.02
        [motorization]
        enabled = false
    """)
    res = run_doe(doe, tmp_path / "lhs", workers=2, progress=False, figures=True, fmu_dir=all_fmus)
    assert res.ok == 13
    rows = read_summary(tmp_path / "lhs")
    assert "motorization_factor" not in rows[0]
    entry = res.sensitivity["channels"]["Tz"]["0-500Hz"]
    assert entry["method"] == "regression" and len(entry["ranking"]) == 2
    assert {p.name for p in res.figures} >= {"overlay_Tz_0-500Hz.png", "waterfall_Tz.png", "effects_Tz.png"}
