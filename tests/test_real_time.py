"""Real-time pacing (cosim/engine/observers/real_time.py): it only waits, and it counts honestly.

No test asserts a wall time of this machine against a target (that is a benchmark's job); the
assertions are bounds that hold on any machine: a paced run cannot end before its last deadline,
pacing does not change a single recorded bit, and a deadline of 1 ns is always missed.
"""

from __future__ import annotations

import time

import numpy as np
import pytest
from conftest import load_with_fmus

from cosim.engine.observers.real_time import RealTimePacer, steps_per_deadline
from cosim.errors import InputError
from cosim.pipeline import simulate


def _run(fmus, real_time: float, loop: str, monkeypatch, stop: float = 0.1):
    monkeypatch.setenv("COSIM_STEP_LOOP", loop)
    sc = load_with_fmus("breadboard.toml", fmus, {"experiment.stop": stop, "experiment.real_time": real_time})
    t0 = time.perf_counter()
    result = simulate(sc, progress=False)
    return result, time.perf_counter() - t0


@pytest.mark.parametrize("loop", ["", "python"])
def test_pacing_changes_no_result_and_holds_the_clock(all_fmus, monkeypatch, loop):
    free, _ = _run(all_fmus, 0.0, loop, monkeypatch)
    paced, wall = _run(all_fmus, 0.5, loop, monkeypatch)  # 0.1 s simulated at half real time: >= 0.2 s wall
    assert paced.completed and free.completed
    assert np.array_equal(paced.data, free.data) and np.array_equal(paced.time, free.time)
    rt = paced.metadata["real_time"]
    assert "real_time" not in free.metadata
    every = steps_per_deadline(1e-4)
    assert rt["steps_per_deadline"] == every == 10
    assert rt["steps"] == paced.steps == 1000
    assert rt["deadlines"] == 1000 // every
    # the last deadline is 0.1 s / 0.5 after the loop started: the run cannot end before it
    assert wall >= 0.2
    assert rt["interval_budget_s"] == pytest.approx(1e-3 / 0.5, rel=1e-9)
    assert 0 <= rt["deadline_misses"] <= rt["deadlines"]
    assert rt["interval_cost_s"]["p50"] <= rt["interval_cost_s"]["max"]


def test_an_impossible_factor_misses_every_deadline(all_fmus, monkeypatch):
    # at 1e6 x real time each 1 ms interval has 1 ns of wall time: no step is that fast
    paced, _ = _run(all_fmus, 1.0e6, "", monkeypatch, stop=0.02)
    rt = paced.metadata["real_time"]
    assert rt["deadline_misses"] == rt["deadlines"] == 20
    assert rt["worst_lateness_s"] > 0 and rt["load"] > 1.0
    assert rt["wait_s"] == 0.0


def test_pacer_waits_until_each_deadline():
    pacer = RealTimePacer(1.0, every=1, capacity=8)
    start = time.perf_counter()  # before the pacer's own clock starts: the elapsed time is at least its
    pacer.simulation_initialized(0.0)
    for k in range(1, 6):
        pacer.step_complete(k, k * 2e-3, 2e-3)
        # the wait ends at (or after) the deadline, never before it
        assert time.perf_counter() - start >= k * 2e-3
    s = pacer.summary()
    assert s["deadlines"] == 5 and s["steps"] == 5
    assert s["interval_budget_s"] == pytest.approx(2e-3)


def test_negative_factor_is_refused_before_the_run(all_fmus):
    with pytest.raises(InputError, match="real_time"):
        load_with_fmus("breadboard.toml", all_fmus, {"experiment.real_time": -1.0})
