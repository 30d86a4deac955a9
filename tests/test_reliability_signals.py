"""SIGTERM (``timeout``, ``kill``, batch schedulers) is handled like Ctrl-C.

It used to end ``cosim run`` with status 143 and nothing kept: the previous run left in place
looking current and the FMU extraction folders left in TMPDIR.  Now, whenever it arrives (during
the units' start-up or in the step loop), the run stops between two steps, every unit is freed,
the temporary folders go, what was recorded is kept and marked incomplete, and a complete earlier
run is never replaced by a partial one.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import ROOT


def _start(all_fmus: Path, out: Path, tmp: Path, stop: float = 30.0) -> subprocess.Popen:
    env = {**os.environ, "TMPDIR": str(tmp), "PYTHONPATH": str(ROOT)}
    return subprocess.Popen([sys.executable, "-m", "cosim", "run", str(ROOT / "scenarios" / "breadboard.toml"),
                             "-o", str(out), "--stop", str(stop), "--no-progress", "--no-figures",
                             "--fmu-dir", str(all_fmus)], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)


def _wait_for(predicate, timeout: float = 60.0) -> None:
    end = time.monotonic() + timeout
    while not predicate():
        assert time.monotonic() < end, "the run did not get there in time"
        time.sleep(0.05)


@pytest.mark.parametrize("when", ["start-up", "step loop"])
def test_sigterm_keeps_partial_results_marked_and_cleans_up(all_fmus, tmp_path, when):
    tmp = tmp_path / "tmp"
    tmp.mkdir()
    out = tmp_path / "run"
    proc = _start(all_fmus, out, tmp)
    staged = tmp_path / f"run.running-{proc.pid}"
    _wait_for(lambda: staged.exists())
    if when == "step loop":  # the units are extracted and stepping
        _wait_for(lambda: any(tmp.iterdir()))
        time.sleep(1.5)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 143, err
    assert "terminated (SIGTERM)" in err
    assert list(tmp.iterdir()) == [], "extraction folders left in TMPDIR"
    assert not staged.exists()
    if out.exists():  # something was recorded: kept, marked, never passing for a complete run
        assert (out / "INCOMPLETE").exists()
        meta = json.loads((out / "results.meta.json").read_text())
        assert meta["completed"] is False and meta["stop_reason"] == "terminated"
    else:
        assert when == "start-up"


def test_sigterm_never_replaces_a_complete_run(all_fmus, tmp_path):
    tmp = tmp_path / "tmp"
    tmp.mkdir()
    out = tmp_path / "run"
    first = _start(all_fmus, out, tmp, stop=0.05)
    assert first.wait(timeout=120) == 0
    before = (out / "results.csv").read_bytes()
    proc = _start(all_fmus, out, tmp)
    _wait_for(lambda: any(tmp.iterdir()))
    time.sleep(1.5)
    proc.send_signal(signal.SIGTERM)
    proc.communicate(timeout=120)
    assert proc.returncode == 143
    assert (out / "results.csv").read_bytes() == before and not (out / "INCOMPLETE").exists()
    partial = tmp_path / "run.incomplete"
    assert (partial / "INCOMPLETE").exists()
    assert "terminated" in (partial / "INCOMPLETE").read_text()
    assert list(tmp.iterdir()) == []


def test_a_signal_inside_a_units_start_up_stays_a_termination(all_fmus, monkeypatch):
    """A Python FMU runs its model's import in our interpreter, so a SIGTERM that lands there is
    raised inside the FMU's code, which reports it as its own failure to instantiate (the race
    that made the start-up case above exit 2 once in a while).  Held as a flag while the units
    start, it ends the run as a termination, with every unit freed."""
    from conftest import load_with_fmus

    from cosim.engine.execution import Execution
    from cosim.errors import InputError, Terminated
    from cosim.model.system import System

    sc = load_with_fmus("breadboard.toml", all_fmus, {"experiment.stop": 0.01})
    ex = Execution(System(sc), progress=False)
    victim = list(ex.units.values())[1]
    real = victim.instantiate

    def swallowing_instantiate():  # what pythonfmu's wrapper does with an exception in the model's code
        real()
        try:
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(0.05)
        except BaseException as exc:
            raise InputError(f"cannot instantiate: {exc!r}") from None

    monkeypatch.setattr(victim, "instantiate", swallowing_instantiate)

    def raise_terminated(signum, frame):  # the command line's SIGTERM handler
        raise Terminated()

    previous = signal.signal(signal.SIGTERM, raise_terminated)
    try:
        with pytest.raises(Terminated):
            ex.start()
        assert signal.getsignal(signal.SIGTERM) is raise_terminated
    finally:
        signal.signal(signal.SIGTERM, previous)
    assert not any(u._instantiated for u in ex.units.values())
