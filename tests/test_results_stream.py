"""Results streamed to disk while the run goes (cosim/engine/observers/stream.py).

The streamed ``results.csv`` is byte for byte what :func:`write_csv` writes at the end (so a
complete run writes it once), its rows are final when they are written (the bond ledger's
columns filled), and a run killed with SIGKILL leaves the rows up to its last flush in a folder
marked ``INCOMPLETE``, never one that looks complete.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from conftest import ROOT, load_with_fmus

from cosim.analysis.results import CsvStream, write_csv
from cosim.engine.master import Master
from cosim.model.system import System


@pytest.mark.parametrize("loop", ["", "python"])
def test_streamed_csv_is_the_written_csv(all_fmus, tmp_path, monkeypatch, loop):
    monkeypatch.setenv("COSIM_STEP_LOOP", loop)
    sc = load_with_fmus("breadboard.toml", all_fmus, {"experiment.stop": 0.35})  # bonds: ledger columns too
    sink = CsvStream(tmp_path / "streamed.csv")
    master = Master(System(sc), progress=False, sink=sink)
    master.stream_interval_s = 0.0  # hand over at every block: 4 blocks of 1024 steps and the rest
    try:
        result = master.run()
    finally:
        master.free()
    assert result.completed and any(c.startswith("bond.") for c in result.columns)
    assert sink.rows_written == len(result.time) == 3501
    write_csv(result, tmp_path / "written.csv")
    assert (tmp_path / "streamed.csv").read_bytes() == (tmp_path / "written.csv").read_bytes()


def test_sigkill_leaves_the_flushed_rows_marked_incomplete(all_fmus, tmp_path):
    out = tmp_path / "run"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen([sys.executable, "-m", "cosim", "run", str(ROOT / "scenarios" / "breadboard.toml"), "-o",
                             str(out), "--stop", "60", "--no-progress", "--no-figures", "--fmu-dir", str(all_fmus)],
                            env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    staged = tmp_path / f"run.running-{proc.pid}"
    csv = staged / "results.csv"
    end = time.monotonic() + 120
    while not (csv.exists() and csv.read_text().count("\n") > 1000):  # a few flushes have happened
        assert time.monotonic() < end and proc.poll() is None
        time.sleep(0.1)
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=60)
    assert not out.exists()  # nothing that looks like a result
    assert (staged / "INCOMPLETE").read_text().startswith("run in progress")
    assert not (staged / "results.meta.json").exists()
    lines = csv.read_text().splitlines()
    header = lines[0].split(",")
    assert header[0] == "time [s]" and "loads.Tz [N.m]" in header  # units in the header, as write_csv
    rows = np.array([[float(x) for x in ln.split(",")] for ln in lines[1:]])
    assert rows.shape[1] == len(header) and np.all(np.isfinite(rows))
    assert np.allclose(np.diff(rows[:, 0]), 1e-4)  # whole rows, from t = 0, none missing
    assert rows[0, 0] == 0.0


def test_real_time_runs_do_not_stream(all_fmus, tmp_path):
    """Writing a second of rows takes a fifth of a second: in real time that would miss every deadline
    of it, so a paced run writes its results at the end (cosim/engine/execution.py)."""
    sc = load_with_fmus("breadboard.toml", all_fmus, {"experiment.stop": 0.05, "experiment.real_time": 20.0})
    sink = CsvStream(tmp_path / "streamed.csv")
    master = Master(System(sc), progress=False, sink=sink)
    master.stream_interval_s = 0.0
    try:
        result = master.run()
    finally:
        master.free()
    assert result.completed and "real_time" in result.metadata
    assert sink.rows_written == 0 and not (tmp_path / "streamed.csv").exists()
    assert "stream_write_s" not in result.metadata
