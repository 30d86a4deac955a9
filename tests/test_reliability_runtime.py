"""Units that fail at run time, and interrupted runs (issue #8).

A pythonfmu unit that raises in doStep, returns False from it, outputs NaN or Inf, or raises
in exitInitializationMode, and a C unit that returns fmi2Error or fmi2Fatal, each run beside
one of our FMUs: the run stops with the unit, the variable (for NaN/Inf) and the time named,
every FMU is terminated and freed (an instance that returned *fatal* is deliberately leaked:
the FMI standard allows no further call on it and pythonfmu crashes on one), and what was
recorded up to the failure is on disk.  Ctrl-C does the same (exit status 130)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import ROOT
from fixtures_hostile import build_c_fmu, build_failing_fmu

from cosim.engine.master import Master, run_scenario
from cosim.errors import UnitFailure
from cosim.model.scenario import load_scenario
from cosim.model.system import System

SCENARIO = """\
[experiment]
stop = {stop}
step = 1e-3
algorithm = "{algorithm}"

[units.ring]
fmu = "{ring}"

[units.bad]
fmu = "{bad}"

[units.bad.parameters]
{params}

# the failing unit loads the slip ring's shaft: its port map makes that coupling a bond
# (plain connections through a port without a bond are refused, docs/architecture.md section 3)
[units.bad.ports.shaft_in]
speed = "u"
torque = "y"

[[bonds]]
from = "ring"
to = "bad"

[record]
variables = ["ring.shaft_out_w", "bad.y", "ring.shaft_in_tau"]
"""


@pytest.fixture(scope="module")
def failing(tmp_path_factory) -> Path:
    return build_failing_fmu(tmp_path_factory.mktemp("relfmu"))


@pytest.fixture(scope="module")
def cfail(tmp_path_factory) -> Path:
    fmu = build_c_fmu(tmp_path_factory.mktemp("relcfmu"))
    if fmu is None:
        pytest.skip("no gcc")
    return fmu


def scenario(tmp_path, ring, bad, mode, algorithm="jacobi", stop=0.02, fail_time=0.005, name="s.toml"):
    params = f"mode = {mode}\nfail_time = {fail_time}"
    p = tmp_path / name
    p.write_text(SCENARIO.format(stop=stop, algorithm=algorithm, ring=ring, bad=bad, params=params))
    return p


def run(path: Path):
    """Run a scenario; return (result, system) with every unit of the system."""
    system = System(load_scenario(path))
    master = Master(system, progress=False)
    try:
        res = master.run()
    finally:
        master.free()
    return res, system


def all_freed(system, leaked=()) -> None:
    for name, u in system.units.items():
        assert u._fmu is None and u._dir is None, f"{name} not freed"
        assert u.leaked == (name in leaked), (name, u.leaked)


@pytest.mark.parametrize("mode, status, variable", [
    (1, "returned fatal: RuntimeError('boom in do_step at t = 0.006')", None),
    (2, "returned discard", None),
    (3, "output is nan", "y"),
    (5, "output is inf", "y"),
    (6, "returned fatal: ValueError('bad %s %s %s %n %n value')", None),  # never used as a printf format
])
def test_failing_pythonfmu_unit_stops_the_run_named(tmp_path, build_fmu, failing, mode, status, variable):
    res, system = run(scenario(tmp_path, build_fmu("SlipRing"), failing, mode))
    assert not res.completed and res.stop_reason == "unit failure"
    assert "unit 'bad'" in res.error and status in res.error, res.error
    when = "t = 0.006 s" if variable else "t = 0.005 s"
    assert when in res.error, res.error
    if variable:
        assert f"variable '{variable}'" in res.error
    assert "\n" not in res.error
    # recorded up to the failure: 0 .. 0.005 s (one row per step, the failed step not recorded)
    assert np.allclose(res.time, np.arange(6) * 1e-3) and np.all(np.isfinite(res.data))
    all_freed(system, leaked={"bad"} if "fatal" in status else ())


@pytest.mark.parametrize("algorithm", ["jacobi", "gauss-seidel", "iterative", "ecco"])
def test_nan_is_named_under_every_algorithm(tmp_path, build_fmu, failing, algorithm):
    # the NaN spreads to the slip ring in the same step (its torque input): the unit named is
    # the one where it started
    res, system = run(scenario(tmp_path, build_fmu("SlipRing"), failing, 3, algorithm))
    assert not res.completed and "unit 'bad' variable 'y'" in res.error and "output is nan" in res.error, res.error
    assert res.time[-1] < 0.0061 and np.all(np.isfinite(res.data))
    all_freed(system)


def test_exception_in_exit_initialisation_is_named_and_does_not_crash(tmp_path, build_fmu, failing):
    with pytest.raises(UnitFailure) as info:
        run_scenario(load_scenario(scenario(tmp_path, build_fmu("SlipRing"), failing, 4)), progress=False)
    assert "unit 'bad'" in str(info.value) and "exit initialisation failed" in str(info.value)
    assert "RuntimeError('exit init failure')" in str(info.value)


CRASH_AT_EXIT = """
import sys
from cosim.fmi.unit import Unit
u = Unit("bad", sys.argv[1])
u.instantiate()
u.enter_initialization(0.0, 1.0)
u.set_value("mode", 4)
try:
    u.exit_initialization()
except Exception as exc:
    print("caught", exc)
keep = u  # not freed: the interpreter frees it at exit
"""


def test_unit_whose_initialisation_failed_is_never_freed_so_the_process_exits_cleanly(failing):
    # pythonfmu has already released the Python objects of an instance that raised; calling
    # fmi2Terminate/fmi2FreeInstance on it (here from Unit.__del__ at exit) crashed the
    # interpreter with a segmentation fault before units.py leaked such instances
    p = subprocess.run([sys.executable, "-c", CRASH_AT_EXIT, str(failing)], capture_output=True, text=True,
                       cwd=ROOT, timeout=120)
    assert p.returncode == 0, (p.returncode, p.stderr[-2000:])
    assert "caught unit 'bad'" in p.stdout


def test_failing_unit_from_the_cli_keeps_results_and_exits_1(tmp_path, build_fmu, failing):
    out = tmp_path / "out"
    sc = scenario(tmp_path, build_fmu("SlipRing"), failing, 1, stop=0.05, fail_time=0.02)
    p = subprocess.run([sys.executable, "-m", "cosim", "run", str(sc), "-o", str(out), "--no-progress",
                        "--no-figures"], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert p.returncode == 1, p.stderr
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: unit 'bad' at t = 0.02 s: doStep"), p.stderr
    assert "boom in do_step" in lines[0] and f"results up to the failure are in {out}" in lines[0]
    data = np.loadtxt(out / "results.csv", delimiter=",", skiprows=1)
    assert data.shape[0] == 21 and abs(data[-1, 0] - 0.02) < 1e-12
    assert (out / "results.meta.json").is_file() and (out / "report.json").is_file()


def test_exit_initialisation_failure_from_the_cli(tmp_path, build_fmu, failing):
    sc = scenario(tmp_path, build_fmu("SlipRing"), failing, 4)
    p = subprocess.run([sys.executable, "-m", "cosim", "run", str(sc), "-o", str(tmp_path / "out"),
                        "--no-progress"], capture_output=True, text=True, cwd=ROOT, timeout=120)
    # a unit that fails while it is initialised refuses its input: status 2 (cosim.errors.UnitRefused)
    assert p.returncode == 2, (p.returncode, p.stderr)
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and "unit 'bad'" in lines[0] and "exit init failure" in lines[0]


@pytest.mark.parametrize("mode, status", [(1, "returned error: simulated solver failure at t = 0.006 s"),
                                          (2, "returned fatal: simulated memory corruption at t = 0.006 s"),
                                          (3, "output is nan")])
def test_c_unit_returning_error_or_fatal(tmp_path, build_fmu, cfail, mode, status):
    text = SCENARIO.format(stop=0.02, algorithm="gauss-seidel", ring=build_fmu("SlipRing"), bad=cfail,
                           params=f"mode = {mode}")
    p = tmp_path / "c.toml"
    p.write_text(text)
    res, system = run(p)
    assert not res.completed and "unit 'bad'" in res.error and status in res.error, res.error
    assert len(res.time) == 6
    all_freed(system, leaked={"bad"} if mode == 2 else ())
    assert system.units["bad"]._error == (mode == 1)  # freed without fmi2Terminate


def test_ctrl_c_in_process_frees_every_unit(tmp_path, build_fmu, failing):
    # mode 7: the unit sleeps 10 ms per step; SIGINT arrives once the master has installed its
    # handler (a stray SIGINT outside the run only sets a flag here, it never stops pytest)
    stray = []

    def outside(signum, frame):
        stray.append(signum)

    sc = scenario(tmp_path, build_fmu("SlipRing"), failing, 7, stop=100.0, fail_time=1e9)
    system = System(load_scenario(sc))
    master = Master(system, progress=False)
    previous = signal.signal(signal.SIGINT, outside)
    stop = threading.Event()

    def interrupt_when_running():
        while not stop.is_set():
            if signal.getsignal(signal.SIGINT) is not outside:  # the master's handler is in place
                time.sleep(0.2)
                os.kill(os.getpid(), signal.SIGINT)
                return
            time.sleep(0.01)

    thread = threading.Thread(target=interrupt_when_running, daemon=True)
    try:
        master.start()
        thread.start()
        res = master.run()
    finally:
        stop.set()
        thread.join(5)
        master.free()
        restored = signal.getsignal(signal.SIGINT)
        signal.signal(signal.SIGINT, previous)
    assert restored is outside  # the master put the previous handler back
    assert not res.completed and res.stop_reason == "interrupted" and "interrupted by the user at t = " in res.error
    assert 2 <= len(res.time) < 5000 and stray == []
    all_freed(system)


def _start(cmd, env=None):
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT, env=env)


def _wait_for(path: Path, proc, timeout: float = 60.0) -> None:
    t0 = time.monotonic()
    while not path.exists():
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() - t0 < timeout, "the run did not start"
        time.sleep(0.05)


def test_ctrl_c_from_the_cli_keeps_results_and_exits_130(tmp_path, all_fmus):
    # the breadboard scenario for a long time; SIGINT once the run loop has written its
    # progress bar (so the interrupt arrives while stepping), then exit 130 with results
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "cosim", "run", str(ROOT / "scenarios" / "breadboard.toml"), "-o", str(out),
           "--fmu-dir", str(all_fmus), "--stop", "600", "--no-figures"]
    proc = _start(cmd)
    t0 = time.monotonic()
    seen = ""
    while "step" not in seen:  # tqdm's bar on stderr: the loop is running
        assert proc.poll() is None and time.monotonic() - t0 < 60, seen
        seen += os.read(proc.stderr.fileno(), 4096).decode(errors="replace")
    time.sleep(max(1.0, 2.0 - (time.monotonic() - t0)))  # ~2 s after the start, >= 1 s of stepping
    proc.send_signal(signal.SIGINT)
    stdout, stderr = proc.communicate(timeout=60)
    stderr = seen + stderr
    assert proc.returncode == 130, stderr[-2000:]
    assert "Traceback" not in stderr
    shown = [ln for ln in stderr.replace("\r", "\n").splitlines() if ln.strip() and "step" not in ln]
    assert len(shown) == 1 and shown[0].startswith("error: interrupted by the user at t = "), shown
    assert f"results up to the failure are in {out}" in shown[0]
    data = np.loadtxt(out / "results.csv", delimiter=",", skiprows=1)
    assert data.ndim == 2 and data.shape[0] >= 2 and 0 < data[-1, 0] < 600


def test_ctrl_c_without_progress_bar(tmp_path, build_fmu, failing):
    # the same without the bar: the failing unit (mode 7) writes a marker on its first step
    out = tmp_path / "out"
    sc = scenario(tmp_path, build_fmu("SlipRing"), failing, 7, stop=1000.0, fail_time=1e9)
    marker = tmp_path / "started"
    proc = _start([sys.executable, "-m", "cosim", "run", str(sc), "-o", str(out), "--no-progress", "--no-figures"],
                  env={**os.environ, "REL_MARKER": str(marker)})
    _wait_for(marker, proc)
    time.sleep(0.5)
    proc.send_signal(signal.SIGINT)
    _, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 130, stderr
    lines = stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: interrupted by the user"), stderr
    assert np.loadtxt(out / "results.csv", delimiter=",", skiprows=1).shape[0] >= 2


def test_instantiation_failure_frees_the_units_already_instantiated(tmp_path, build_fmu, cfail):
    # the C unit's binary refuses the GUID of its model description: bad input (exit 2), and the
    # slip ring instantiated before it is freed
    from fixtures_hostile import build_c_fmu

    from cosim.errors import InputError

    wrong = build_c_fmu(tmp_path, guid_in_xml="{00000000-0000-0000-0000-000000000000}", name="wrong.fmu")
    text = SCENARIO.format(stop=0.02, algorithm="jacobi", ring=build_fmu("SlipRing"), bad=wrong, params="mode = 1")
    p = tmp_path / "w.toml"
    p.write_text(text)
    system = System(load_scenario(p))
    with pytest.raises(InputError) as info:
        Master(system, progress=False).run()
    assert "wrong GUID" in str(info.value) and str(wrong) in str(info.value)
    all_freed(system)
    r = subprocess.run([sys.executable, "-m", "cosim", "run", str(p), "-o", str(tmp_path / "out"), "--no-progress"],
                       capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and "wrong GUID" in r.stderr, r.stderr
