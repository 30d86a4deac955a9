"""The one executor of model runs (cosim.doe.executors): crash, timeout and error attribution of the
local process pool, the FMU extraction handed to the units instead of patched in, and dask runs
of the correlation's model runs bit-identical to local ones."""

from __future__ import annotations

import os
import signal
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import ROOT

from cosim.doe.executors import InlineExecutor, ProcessExecutor, TaskFailure, make_executor, run_all


def behave(task: dict, env) -> object:
    """Task function: does what ``task["do"]`` says, in the worker process."""
    what = task["do"]
    if what == "segv":
        os.kill(os.getpid(), signal.SIGSEGV)
    elif what == "exit":
        os._exit(3)
    elif what == "hang":
        time.sleep(3600)
    elif what == "raise":
        raise ValueError("bad value 42")
    return {"square": task["x"] ** 2, "pid": os.getpid()}


def test_process_pool_attributes_each_failure_to_its_task_and_goes_on():
    tasks = [{"do": "ok", "x": 1}, {"do": "segv", "x": 2}, {"do": "ok", "x": 3}, {"do": "exit", "x": 4},
             {"do": "hang", "x": 5}, {"do": "raise", "x": 6}, {"do": "ok", "x": 7}]
    ex = ProcessExecutor(2, warm=())
    try:
        t0 = time.monotonic()
        out = run_all(ex, behave, tasks, timeout=3.0)
        took = time.monotonic() - t0
        # the pool keeps working after every kind of failure: a second batch on the same executor
        again = run_all(ex, behave, [{"do": "ok", "x": 8}, {"do": "ok", "x": 9}])
    finally:
        ex.close()
    assert [r["square"] for r in (out[0], out[2], out[6])] == [1, 9, 49]
    assert isinstance(out[1], TaskFailure) and out[1].kind == "crash" and "SIGSEGV" in out[1].message
    assert isinstance(out[3], TaskFailure) and out[3].kind == "crash" and "exited with status 3" in out[3].message
    assert out[4] == TaskFailure("timed out after 3 s (worker killed)", "timeout")
    assert out[5] == TaskFailure("ValueError: bad value 42", "error")
    assert [r["square"] for r in again] == [64, 81]
    assert took < 60  # the hung task was killed, not waited for
    assert ex.root is None and not ex.workers


def test_inline_and_pool_give_the_same_results():
    tasks = [{"do": "ok", "x": x} for x in range(5)]
    inline = run_all(InlineExecutor(), behave, tasks)
    with_pool = make_executor(2, max_tasks=len(tasks), warm=())
    try:
        pooled = run_all(with_pool, behave, tasks)
    finally:
        with_pool.close()
    assert [r["square"] for r in inline] == [r["square"] for r in pooled] == [x * x for x in range(5)]
    assert {r["pid"] for r in inline} == {os.getpid()}
    assert os.getpid() not in {r["pid"] for r in pooled}


def run_with_env_extraction(task: dict, env) -> dict:
    """Task function: run a short scenario with the worker's extraction; report whether the library's
    extraction function is still the original one and what the cache holds."""
    from cosim.fmi import archive, unit
    from cosim.model.scenario import load_scenario, use_fmu_dir
    from cosim.pipeline import simulate

    sc = load_scenario(task["scenario"], {"experiment.stop": 0.02})
    use_fmu_dir(sc, Path(task["fmu_dir"]))
    res = simulate(sc, progress=False, extract=env.extract)
    return {"completed": res.completed, "tz": res.column("loads.Tz") if "loads.Tz" in res.columns else None,
            "original": unit.safe_extract is archive.safe_extract,
            "pristine": sorted(p.name for p in env.extract.root.iterdir() if p.is_dir()
                               and not p.name.startswith("cosim_fmu_"))}


def test_workers_hand_their_extraction_cache_to_the_units(all_fmus):
    task = {"scenario": str(ROOT / "scenarios" / "motor_fixed_load_microstep.toml"), "fmu_dir": str(all_fmus)}
    ex = ProcessExecutor(1)
    try:
        first, second = run_all(ex, run_with_env_extraction, [task, task])
    finally:
        ex.close()
    assert first["completed"] and second["completed"]
    assert first["original"] and second["original"]  # nothing replaced in the library
    n_units = 3  # sade, motor, loads: one pristine extraction each, made by the first run
    assert len(first["pristine"]) == len(second["pristine"]) >= n_units
    assert first["pristine"] == second["pristine"]
    np.testing.assert_array_equal(first["tz"], second["tz"])


def test_dask_correlation_model_runs_are_bit_identical_to_local(all_fmus):
    distributed = pytest.importorskip("distributed")
    from cosim.correlation.operating import OperatingPoint
    from cosim.correlation.runner import ModelRunner

    op = OperatingPoint(mode="microstep", microsteps=64, peak_current=0.19, step_rate=4.0, direction=1,
                        temperature=20.0, dummy_inertia=None, drive_time=0.05, fs=2000.0, duration=0.15,
                        configuration="breadboard")
    variants = [{}, {"motor.detent_torque": 0.02}]

    def runs(workers: int, scheduler: str | None = None):
        runner = ModelRunner(ROOT / "scenarios" / "breadboard.toml", {}, {"Tz": "loads.Tz"}, op,
                             fmu_dir=all_fmus, workers=workers, scheduler=scheduler)
        try:
            return runner.run_many(variants, op.duration)
        finally:
            runner.close()

    local = runs(2)
    with distributed.LocalCluster(n_workers=2, processes=True, threads_per_worker=1, dashboard_address=None,
                                  silence_logs=40) as cluster:
        remote = runs(2, cluster.scheduler_address)
    assert not np.array_equal(local[0]["data"]["Tz"], local[1]["data"]["Tz"])  # the variants differ
    for a, b in zip(local, remote, strict=True):
        assert a["time"].tobytes() == b["time"].tobytes()
        assert a["data"]["Tz"].tobytes() == b["data"]["Tz"].tobytes()


def test_runs_beside_a_single_run_are_cached_and_identical_to_their_own_batch(all_fmus):
    """The correlation's baseline run carries the identification's sensitivity runs beside it (other
    durations): they are counted once, cached, and bit-identical to the same runs made on their own."""
    from cosim.correlation.operating import OperatingPoint
    from cosim.correlation.runner import ModelRunner

    op = OperatingPoint(mode="microstep", microsteps=64, peak_current=0.19, step_rate=4.0, direction=1,
                        temperature=20.0, dummy_inertia=None, drive_time=0.05, fs=2000.0, duration=0.15,
                        configuration="breadboard")
    side = {"motor.detent_torque": 0.02}

    def runner(workers: int) -> ModelRunner:
        return ModelRunner(ROOT / "scenarios" / "breadboard.toml", {}, {"Tz": "loads.Tz"}, op, fmu_dir=all_fmus,
                           workers=workers)

    r = runner(2)
    try:
        r.run_many([{}], 0.15, beside=[(side, 0.1)])
        assert r.runs == 2 and r.simulated_s == pytest.approx(2 * op.drive_time + 0.25)
        prefetched = r.run_many([side], 0.1)[0]
        assert r.runs == 2  # from the cache
    finally:
        r.close()
    alone = runner(1)
    own = alone.run_many([side], 0.1)[0]
    assert own["data"]["Tz"].tobytes() == prefetched["data"]["Tz"].tobytes()
