"""The native step loop (cosim.engine.steploop) against the master's Python loops.

The C block loop must make the same FMI calls with the same values as the Python single-rate
loops: every recorded value, every bond residual and every error message must be identical
(not close: identical), for both algorithms, with and without decimation, across block
boundaries, and when a unit fails or outputs NaN part-way through a block.  Without a compiler
the master falls back to the Python loop and says so."""

from __future__ import annotations

import os
import shutil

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


@pytest.mark.skipif(shutil.which("gcc") is None and shutil.which("cc") is None, reason="no C compiler")
def test_cached_library_is_verified_before_it_is_loaded(tmp_path, monkeypatch):
    """Loading the cached library runs its code: a tampered, foreign-writable or linked file is
    built again instead of being loaded (cosim.engine.steploop.untrusted)."""
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    lib, why = steploop.compile_library()
    assert lib is not None and why == "" and steploop.untrusted(lib) == ""
    good = lib.read_bytes()
    lib.write_bytes(good + b"\0")  # tampered (or truncated) after it was built
    assert "does not match the SHA-256" in steploop.untrusted(lib)
    again, _ = steploop.compile_library()
    assert again == lib and steploop.untrusted(lib) == ""
    os.chmod(lib, 0o666)
    assert "writable by group or others" in steploop.untrusted(lib)
    steploop.compile_library()
    assert steploop.untrusted(lib) == "" and not lib.stat().st_mode & 0o022
    other = tmp_path / "elsewhere.so"
    other.write_bytes(lib.read_bytes())
    lib.unlink()
    lib.symlink_to(other)
    assert "symbolic link" in steploop.untrusted(lib)
    steploop.compile_library()
    assert not lib.is_symlink() and steploop.untrusted(lib) == ""
