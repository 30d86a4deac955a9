"""The record's windows and the residual between model and record.

A :class:`Window` is a part of the record (the fit window, the held-out rest, the whole record)
with its spectra computed once: flat-top amplitudes and their running-median floor (detection),
and the line-free floor PSD (broadband comparison).  An :class:`Evaluation` is a model variant
sampled at the record's instants after alignment.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cosim.analysis.spectra import amplitude_spectrum, noise_floor
from cosim.correlation.spectral import complex_lines, floor_psd


class Window:
    """A contiguous part ``[start, stop)`` (samples) of the record's primary channel.

    Attributes
    ----------
    x : the record's samples (N.m for Tz).
    t0 : s, record time of the first sample (phases of :meth:`lines` refer to record time 0).
    f, a, fl : flat-top amplitude spectrum (Hz, N.m) and its running-median floor.
    fp, pd : line-free floor PSD of the record (Hz, (N.m)^2/Hz).
    """

    def __init__(self, x: np.ndarray, fs: float, start: int, stop: int):
        self.start, self.stop, self.fs = start, stop, fs
        self.x = np.asarray(x[start:stop], dtype=float)
        self.n = len(self.x)
        self.t0 = start / fs
        self.f, self.a = amplitude_spectrum(self.x, fs)
        self.fl = noise_floor(self.a, width_bins=max(31, int(len(self.a) / 200) | 1))
        self.fp, self.pd = floor_psd(self.x, fs)

    @property
    def bin_hz(self) -> float:
        return self.fs / self.n

    def cut(self, y: np.ndarray) -> np.ndarray:
        """The same part of a full-record-length (or longer-than-start) model series."""
        return np.asarray(y[self.start:self.stop])

    def lines(self, y: np.ndarray | None, freqs) -> np.ndarray:
        """Complex lines of ``y`` (default: the record) on this window, phase referred to record time 0."""
        return complex_lines(self.x if y is None else y, self.fs, freqs, self.t0)

    def floor_at(self, freqs) -> np.ndarray:
        return np.interp(freqs, self.f, self.fl)

    def refine(self, i: int) -> float:
        """Frequency of the peak at bin ``i`` by a parabola through the log amplitudes."""
        f, a = self.f, self.a
        if 0 < i < len(a) - 1:
            y0, y1, y2 = np.log(a[i - 1] + 1e-300), np.log(a[i] + 1e-300), np.log(a[i + 1] + 1e-300)
            den = y0 - 2 * y1 + y2
            if den != 0:
                return float(f[i] + 0.5 * (y0 - y2) / den * (f[1] - f[0]))
        return float(f[i])


@dataclass
class Evaluation:
    """A model variant compared with the record.

    Attributes
    ----------
    params : ``{"unit.param": value}`` on top of the operating point.
    model : record channel -> model samples at the record's instants, over the fit window or,
        for a full-length run, over the whole record.
    delay : s, alignment delay of the record.
    """

    params: dict
    model: dict[str, np.ndarray]
    delay: float

    def covers(self, window: Window) -> bool:
        return len(next(iter(self.model.values()))) >= window.stop

    def on(self, window: Window, ch: str) -> np.ndarray:
        return window.cut(self.model[ch])
