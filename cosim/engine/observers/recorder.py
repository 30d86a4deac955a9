"""The result buffers: recorded variables at every ``decimation``-th communication point."""

from __future__ import annotations

import numpy as np


class Recorder:
    """Observer: time and recorded outputs in preallocated, growing arrays.

    Parameters
    ----------
    Y : numpy.ndarray
        The execution's output vector.
    rec_idx : numpy.ndarray
        Indices into ``Y`` of the recorded variables (the first ``n_vars`` columns).
    n_extra : int
        Further columns that other observers fill (the bond ledger's residuals).
    decimation : int
        Record every ``decimation``-th step; ``every_step`` (a variable step) records all.
    capacity : int
        Rows allocated up front (the arrays double when full).
    t0 : float
        Start time (s): row 0 holds the initial outputs, extra columns 0.
    """

    def __init__(self, Y: np.ndarray, rec_idx: np.ndarray, n_extra: int, decimation: int, capacity: int,
                 t0: float, every_step: bool = False):
        self.Y = Y
        self.rec_idx = rec_idx
        self.n_vars = len(rec_idx)
        self.n_cols = self.n_vars + n_extra
        self.dec = decimation
        self.every_step = every_step
        self.times = np.empty(capacity)
        self.data = np.empty((capacity, self.n_cols))
        self.cap = capacity
        self.times[0] = t0
        self.data[0, : self.n_vars] = Y[rec_idx]
        self.data[0, self.n_vars:] = 0.0
        self.n = 1
        self.row = -1  # the row recorded at the last step, -1 if that step was not recorded

    def simulation_initialized(self, t0: float) -> None:
        pass

    def step_complete(self, k: int, t: float, h: float) -> None:
        if k % self.dec == 0 or self.every_step:
            n = self.n
            if n >= self.cap:
                self.times = np.resize(self.times, 2 * self.cap)
                self.data = np.resize(self.data, (2 * self.cap, self.n_cols))
                self.cap *= 2
            self.times[n] = t
            self.Y.take(self.rec_idx, out=self.data[n, : self.n_vars])
            self.row = n
            self.n = n + 1
        else:
            self.row = -1

    def reserve(self, rows: int) -> tuple[np.ndarray, np.ndarray]:
        """Room for ``rows`` more rows: the next free time and data slots (C-contiguous views),
        for the native loop that records in C."""
        need = self.n + rows
        if need > self.cap:
            self.cap = max(2 * self.cap, need)
            self.times = np.resize(self.times, self.cap)
            self.data = np.resize(self.data, (self.cap, self.n_cols))
        return self.times[self.n:], self.data[self.n:]

    def block_complete(self, rows: int) -> None:
        """The native loop recorded ``rows`` rows into the slots of :meth:`reserve`."""
        self.n += rows

    def simulation_finished(self) -> None:
        pass

    def result(self) -> tuple[np.ndarray, np.ndarray]:
        """Copies of the recorded times (s) and rows."""
        return self.times[: self.n].copy(), self.data[: self.n].copy()
