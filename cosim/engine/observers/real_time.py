"""Real-time pacing: the step loop held to the wall clock, with its deadline statistics.

SMeSim chose a fixed macro step so that the model can run in a hardware-in-the-loop bench
(paper, section 3): every step must be finished before the wall clock reaches its end.  With a
real-time factor ``F`` (1: real time, 2: twice as fast as real time, 0.5: half as fast) step
``k`` ends at simulated time ``t_k`` and its **deadline** is

    ``w_k = w_0 + (t_k - t_0) / F``

on the wall clock (``w_0``: when the loop started).  A bench exchanges data with the model at a
fixed rate, so deadlines fall every :data:`DEADLINE_INTERVAL_S` of simulated time (1 kHz; every step
when the step is longer): the native block loop (``cosim.engine.steploop``) then runs blocks of that
many steps in C and the pacer waits between blocks, the Python loop waits after the same steps.
Deadlines are absolute, so the clock never
drifts: a late step is a deadline miss, and the steps after it run without waiting until the
loop has caught up (soft real time; a hard real-time bench would stop instead).  An early step
waits: a sleep while more than :data:`SPIN_S` remain (the kernel wakes a sleeper up to ~0.1 ms
late), then a spin on :func:`time.perf_counter` for the rest, so that a 10 kHz step (100 us) can be
paced at all.

The cost of an interval is the wall time from the end of the previous wait to the completion of
the interval's steps (the algorithm's steps plus the observers before the pacer).  The statistics go to
``results.meta.json`` (``real_time``): misses, worst lateness, per-interval cost percentiles and the
load (cost over the interval's wall budget ``m h / F``).
"""

from __future__ import annotations

import time

import numpy as np

SPIN_S = 2.0e-4  # s: below this the pacer spins instead of sleeping (a sleep overshoots by ~0.1 ms)
DEADLINE_INTERVAL_S = 1.0e-3  # s of simulated time between deadlines (a 1 kHz bench exchange)


def steps_per_deadline(step: float) -> int:
    """Macro steps between two deadlines: :data:`DEADLINE_INTERVAL_S` / step, at least 1."""
    return max(1, int(round(DEADLINE_INTERVAL_S / step)))


class RealTimePacer:
    """Observer: waits at the end of every step until its deadline on the wall clock.

    Parameters
    ----------
    factor : float
        Real-time factor ``F`` > 0 (simulated seconds per wall second).
    every : int
        Steps between two deadlines (:func:`steps_per_deadline`); 1 for a variable step.
    capacity : int
        Intervals whose cost is kept (the percentiles use the first ``capacity``; the counts use
        every interval).
    """

    def __init__(self, factor: float, every: int, capacity: int):
        if not factor > 0:
            raise ValueError(f"real-time factor must be positive, got {factor}")
        self.factor = float(factor)
        self.every = max(int(every), 1)
        self.cost = np.empty(max(int(capacity), 1))
        self.n = 0
        self.intervals = 0
        self.steps = 0
        self.misses = 0
        self.worst_lateness = 0.0
        self.wait = 0.0
        self.span = 0.0  # simulated time paced, s
        self._w0 = self._t0 = self._wake = 0.0

    def simulation_initialized(self, t0: float) -> None:
        self._t0 = t0
        self._w0 = self._wake = time.perf_counter()

    def step_complete(self, k: int, t: float, h: float) -> None:
        """After a step of the Python loop: a deadline every :attr:`every` steps."""
        if k % self.every == 0:
            self.block_complete(k, t)

    def block_complete(self, k: int, t: float) -> None:
        """After the steps up to ``k`` (time ``t``, s): wait for their deadline, or count a miss."""
        now = time.perf_counter()
        if self.n < len(self.cost):
            self.cost[self.n] = now - self._wake
            self.n += 1
        self.intervals += 1
        self.steps = k
        self.span = t - self._t0
        deadline = self._w0 + (t - self._t0) / self.factor
        late = now - deadline
        if late > 0.0:
            self.misses += 1
            self.worst_lateness = max(self.worst_lateness, late)
        else:
            if -late > SPIN_S:
                time.sleep(-late - SPIN_S)
            while time.perf_counter() < deadline:
                pass
            self.wait -= late
        self._wake = time.perf_counter()

    def simulation_finished(self) -> None:
        pass

    def summary(self) -> dict:
        """Deadline statistics (JSON-ready; times in s)."""
        c = self.cost[: self.n]
        pct = {f"p{q:g}": float(np.percentile(c, q)) for q in (50, 90, 99, 99.9)} if self.n else {}
        budget = self.span / self.intervals / self.factor if self.intervals else None
        return {
            "factor": self.factor,
            "steps": self.steps,
            "steps_per_deadline": self.every,
            "deadlines": self.intervals,
            "deadline_misses": self.misses,
            "miss_fraction": self.misses / self.intervals if self.intervals else None,
            "worst_lateness_s": self.worst_lateness,
            "interval_cost_s": {**pct, "max": float(c.max()) if self.n else None,
                                "mean": float(c.mean()) if self.n else None},
            "interval_budget_s": budget,
            "load": float(c.mean()) / budget if self.n and budget else None,
            "wait_s": self.wait,
            "note": "soft real time: deadline w0 + (t - t0)/factor after every steps_per_deadline steps; a late "
                    "interval is a miss and the next ones do not wait until the loop has caught up",
        }
