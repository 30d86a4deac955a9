"""The native step loop (cosim.engine.steploop) against the master's Python loops.

The C block loop must make the same FMI calls with the same values as the Python single-rate
loops: every recorded value, every bond residual and every error message must be identical
(not close: identical), for both algorithms, with and without decimation, across block
boundaries, and when a unit fails or outputs NaN part-way through a block.  Without a compiler
the master falls back to the Python loop and says so."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import load_with_fmus
from fixtures_hostile import build_failing_fmu
from test_reliability_runtime import scenario

from cosim.engine import steploop
from cosim.engine.master import Master
from cosim.model.scenario import load_scenario
from cosim.model.system import System


def _run(sc, loop: str, monkeypatch, decimation=None):
    monkeypatch.setenv("COSIM_STEP_LOOP", loop)
    m = Master(System(sc), progress=False, decimation=decimation)
    try:
        res = m.run()
    finally:
        m.free()
    return res, m.step_loop


def _identical(a, b) -> None:
    assert a.columns == b.columns
    assert np.array_equal(a.time, b.time)
    assert np.array_equal(a.data, b.data)
    assert a.bond_summary == b.bond_summary
    assert (a.completed, a.stop_reason, a.error, a.steps) == (b.completed, b.stop_reason, b.error, b.steps)


@pytest.mark.parametrize("name, algorithm, decimation, stop", [
    ("septa24_flight_microstep.toml", "gauss-seidel", None, 0.25),  # 2500 steps: bond blocks of 1024
    ("septa24_flight_microstep.toml", "jacobi", 7, 0.1),
    ("breadboard.toml", "gauss-seidel", 3, 0.1),
    ("breadboard.toml", "jacobi", None, 0.05),
])
def test_native_loop_is_bit_identical_to_the_python_loop(all_fmus, monkeypatch, name, algorithm, decimation, stop):
    sc = load_with_fmus(name, all_fmus, {"experiment.stop": stop, "experiment.algorithm": algorithm})
    native, kind_n = _run(sc, "", monkeypatch, decimation)
    python, kind_p = _run(sc, "python", monkeypatch, decimation)
    assert (kind_n, kind_p) == ("native", "python")
    assert native.completed and native.bond_summary
    _identical(native, python)
    assert native.metadata["step_loop"] == "native"


@pytest.fixture(scope="module")
def failing(tmp_path_factory):
    return build_failing_fmu(tmp_path_factory.mktemp("steploopfmu"))


@pytest.mark.parametrize("mode", [1, 2, 3, 5])  # raise (fatal), return False (discard), NaN, Inf
@pytest.mark.parametrize("algorithm", ["jacobi", "gauss-seidel"])
def test_failure_inside_a_block_stops_like_the_python_loop(tmp_path, build_fmu, failing, monkeypatch, mode,
                                                           algorithm):
    path = scenario(tmp_path, build_fmu("SlipRing"), failing, mode, algorithm)
    native, kind = _run(load_scenario(path), "", monkeypatch)
    python, _ = _run(load_scenario(path), "python", monkeypatch)
    assert kind == "native"
    assert not native.completed and "unit 'bad'" in native.error
    _identical(native, python)


def test_without_a_compiler_the_python_loop_runs(all_fmus, monkeypatch, tmp_path):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))  # nothing compiled there yet
    monkeypatch.setattr(steploop.shutil, "which", lambda name: None)
    fn, why = steploop.load_library()
    assert fn is None and "no C compiler" in why
    sc = load_with_fmus("breadboard.toml", all_fmus, {"experiment.stop": 0.01})
    m = Master(System(sc), progress=False)
    try:
        res = m.run()
    finally:
        m.free()
    assert res.completed and m.step_loop == "python" and "no C compiler" in m.step_loop_note


def test_a_compile_failure_is_reported_not_raised(monkeypatch, tmp_path):
    bad = tmp_path / "steploop.c"
    bad.write_text("this is not C\n")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    monkeypatch.setattr(steploop, "SOURCE", bad)
    path, why = steploop.compile_library()
    assert path is None and "failed" in why and "steploop.c" in why
