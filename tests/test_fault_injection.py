"""Fault injection: runs killed at random moments, concurrent runs, a full disk (issue: nothing lost,
nothing mixed).  Afterwards every output folder holds the previous complete result, a new complete
one, or one marked incomplete; never a mixture, never a silently truncated file.

Counts of the last measured run are in docs/reliability.md (section Fault injection).
"""

from __future__ import annotations

import errno
import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import ROOT, load_with_fmus

SCENARIO = ROOT / "scenarios" / "breadboard.toml"
TRIALS = 30


def _start(all_fmus: Path, out: Path, stop: float, tmp: Path) -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": str(ROOT), "TMPDIR": str(tmp)}
    return subprocess.Popen([sys.executable, "-m", "cosim", "run", str(SCENARIO), "-o", str(out), "--stop", str(stop),
                             "--no-progress", "--no-figures", "--fmu-dir", str(all_fmus)], env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)


def classify(folder: Path) -> str:
    """'complete', 'incomplete' (marked) or a description of what is wrong with ``folder``."""
    if (folder / "INCOMPLETE").exists():
        return "incomplete"
    meta_p, csv_p, rep_p = folder / "results.meta.json", folder / "results.csv", folder / "report.json"
    if not (meta_p.exists() and csv_p.exists() and rep_p.exists()):
        return f"unmarked and missing files: {sorted(p.name for p in folder.iterdir())}"
    meta = json.loads(meta_p.read_text())
    report = json.loads(rep_p.read_text())
    if not meta.get("completed"):
        return "unmarked but meta says not completed"
    rows = np.loadtxt(csv_p, delimiter=",", skiprows=1, ndmin=2)
    if rows.shape[0] != meta["steps"] + 1 or abs(rows[-1, 0] - meta["stop"]) > 1e-9:
        return f"results.csv has {rows.shape[0]} rows to t = {rows[-1, 0]}, meta says {meta['steps']} steps to " \
               f"{meta['stop']}: truncated or mixed"
    if report.get("run") != meta:
        return "report.json and results.meta.json are from different runs"
    return "complete"


@pytest.mark.slow
def test_killed_concurrent_and_full_disk_runs_never_leave_a_mixed_folder(all_fmus, tmp_path, monkeypatch):
    rng = random.Random(20261219)
    tmp = tmp_path / "tmp"
    tmp.mkdir()
    out = tmp_path / "out"
    first = _start(all_fmus, out, 0.05, tmp)
    assert first.wait(timeout=300) == 0
    assert classify(out) == "complete"
    counts = {"sigkill": 0, "sigterm": 0, "completed": 0, "complete_after": 0}
    marked: set[str] = set()
    for trial in range(TRIALS):
        sig = rng.choice([signal.SIGKILL, signal.SIGTERM])
        stop = rng.choice([0.05, 0.3, 1.0])
        proc = _start(all_fmus, out, stop, tmp)
        staged = tmp_path / f"out.running-{proc.pid}"
        if rng.random() < 0.2:  # a fifth in the start-up (imports, scenario), the others once the run writes
            time.sleep(rng.uniform(0.0, 1.0))
        else:
            end = time.monotonic() + 120
            while not staged.exists() and proc.poll() is None and time.monotonic() < end:
                time.sleep(0.01)
            time.sleep(rng.uniform(0.0, 1.5))  # units starting, stepping, writing, renaming
        if proc.poll() is None:
            proc.send_signal(sig)
            counts["sigkill" if sig == signal.SIGKILL else "sigterm"] += 1
        else:
            counts["completed"] += 1
        proc.communicate(timeout=300)
        state = classify(out)
        assert state == "complete", f"trial {trial}: {state}"  # the old complete run or the new one
        counts["complete_after"] += 1
        for side in tmp_path.glob("out.*"):  # staging of a killed run, an early stop: always marked
            if side.is_dir():
                assert classify(side) == "incomplete", f"trial {trial}: {side.name}: {classify(side)}"
                marked.add(side.name)
    # SIGTERM never leaves extraction folders (SIGKILL can: nothing runs after it)
    # concurrent runs into one folder: one writes, the other is refused (exit 2) or runs after it
    procs = [_start(all_fmus, out, 0.3, tmp) for _ in range(3)]
    codes = [p.wait(timeout=300) for p in procs]
    assert set(codes) <= {0, 2} and 0 in codes, codes
    assert classify(out) == "complete"
    # a full disk while writing (the writer of results.mat fails with ENOSPC): the complete run stays
    from cosim.analysis import results
    from cosim.pipeline import run_to_folder

    before = (out / "results.csv").read_bytes()

    def full_disk(*a, **k):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(results, "write_mat", full_disk)
    with pytest.raises(OSError):
        run_to_folder(load_with_fmus(SCENARIO, all_fmus, {"experiment.stop": 0.05}), out, figures=False,
                      progress=False)
    assert classify(out) == "complete" and (out / "results.csv").read_bytes() == before
    assert classify(tmp_path / "out.incomplete") == "incomplete"
    print("fault injection:", counts, "folders marked incomplete beside it:", len(marked))
