"""Streaming the recorded rows to a sink while the run goes (results on disk during long runs).

A run keeps its results in memory (:class:`Recorder`) and writes them when it ends; a process
killed with SIGKILL in between loses them.  This observer hands the rows recorded so far to a
sink (``cosim.analysis.results.CsvStream`` appends them to ``results.csv`` in the staged output
folder, whose ``INCOMPLETE`` marker stays until the run is complete) at block boundaries, at most
every ``interval_s`` of wall time, so a kill leaves the data up to the last flushed block and a
folder that says it is unfinished.  The rows it hands over are final: only those whose bond
residual columns the ledger has filled (``ledger.final``).
"""

from __future__ import annotations

import time
from typing import Protocol

import numpy as np


class RowSink(Protocol):
    """Where streamed rows go (time in s, one row per recorded communication point)."""

    def begin(self, columns: list[str], units: dict[str, str]) -> None: ...

    def rows(self, times: np.ndarray, data: np.ndarray) -> None: ...

    def end(self) -> None: ...


class Stream:
    """Observer (and native-block hook) that streams the recorder's new rows to ``sink``.

    Parameters
    ----------
    sink : RowSink
    recorder : the execution's :class:`Recorder`.
    columns : names of the recorded columns (without ``time``).
    units : column -> the unit its FMU declares.
    every : steps between two flush points of the Python loop (the native loop calls
        :meth:`block_complete` after each block).
    interval_s : s of wall time between two flushes at most once (0: at every flush point).
    """

    def __init__(self, sink: RowSink, recorder, columns: list[str], units: dict[str, str], every: int,
                 interval_s: float = 1.0, ledger=None):
        self.sink = sink
        self.recorder = recorder
        self.units = dict(units)
        self.ledger = ledger  # rows are final up to ledger.final (its residual columns are filled per block)
        self.columns = list(columns)
        self.every = max(int(every), 1)
        self.interval_s = interval_s
        self.sent = 0
        self.write_s = 0.0  # wall time spent handing rows to the sink (formatting and writing), s
        self._last = 0.0

    def simulation_initialized(self, t0: float) -> None:
        self.sink.begin(self.columns, self.units)
        self._last = time.perf_counter()

    def step_complete(self, k: int, t: float, h: float) -> None:
        if k % self.every == 0:
            self.block_complete(k, t)

    def block_complete(self, k: int, t: float) -> None:
        now = time.perf_counter()
        if now - self._last >= self.interval_s:
            self.flush()
            self._last = now

    def flush(self) -> None:
        r = self.recorder
        n = r.n if self.ledger is None else min(r.n, self.ledger.final)
        if n > self.sent:
            t0 = time.perf_counter()
            self.sink.rows(r.times[self.sent:n], r.data[self.sent:n])
            self.write_s += time.perf_counter() - t0
            self.sent = n

    def simulation_finished(self) -> None:
        self.flush()
        self.sink.end()
