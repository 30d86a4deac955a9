"""Spectral tools of the correlation: exact-frequency lines, detection threshold, alignment,
line-free floor, phase coherence across segments.

Units: amplitudes in the channel's unit (N.m for Tz), PSDs in unit^2/Hz, frequencies in Hz.
"""

from __future__ import annotations

import math

import numpy as np
from scipy import signal
from scipy.ndimage import median_filter, uniform_filter1d

from cosim.analysis.spectra import power_spectral_density


def complex_lines(x: np.ndarray, fs: float, freqs, t0: float = 0.0) -> np.ndarray:
    """Complex amplitude of ``x`` at exact frequencies (flat-top window, amplitude-correct).

    Parameters
    ----------
    x : samples (uniform, rate ``fs`` in Hz).
    freqs : Hz, the frequencies to evaluate.
    t0 : s, time of the first sample: the phase is referred to t = 0, so a line that is
        phase-locked to a clock starting at t = 0 gives the same phase in every segment.

    Returns
    -------
    ``x(t) = A cos(2 pi f t + p)`` gives ``A exp(i p)`` at ``f``; the flat-top window's -90 dB
    side lobes keep neighbouring lines apart.
    """
    x = np.asarray(x, dtype=float)
    n = len(x)
    w = signal.windows.flattop(n, sym=False)
    xw = (x - x.mean()) * w
    k = np.arange(n) / fs
    freqs = np.atleast_1d(np.asarray(freqs, dtype=float))
    out = np.empty(len(freqs), dtype=complex)
    for i, f in enumerate(freqs):
        out[i] = 2.0 / w.sum() * np.dot(xw, np.exp(-2j * np.pi * f * k)) * np.exp(-2j * np.pi * f * t0)
    return out


def merge_lines(freqs, tol: float) -> list[float]:
    """Hz: ``freqs`` sorted, a line within ``tol`` of the one kept before it dropped (one flat-top main lobe)."""
    out: list[float] = []
    for fr in sorted(freqs):
        if not out or fr - out[-1] > tol:
            out.append(fr)
    return out


def detection_threshold(n_bins: int, alpha: float) -> float:
    """Ratio to the local median amplitude that a noise bin exceeds with family-wise probability
    ``alpha`` over ``n_bins``.

    A flat-top bin of Gaussian noise is Rayleigh distributed: it exceeds ``x`` times its median
    with probability ``exp(-ln 2 x^2)``; Bonferroni over the bins gives
    ``x = sqrt(ln(n_bins / alpha) / ln 2)``.
    """
    return math.sqrt(math.log(max(n_bins, 1) / alpha) / math.log(2.0))


def align_delay(model: np.ndarray, meas: np.ndarray, fs: float, max_delay: float = 5e-3) -> float:
    """Delay (s) of the record relative to the model, by cross-correlation (sub-sample, parabolic)."""
    m = model - model.mean()
    d = meas - meas.mean()
    n = len(m)
    nfft = 1 << int(math.ceil(math.log2(2 * n)))
    xc = np.fft.irfft(np.fft.rfft(d, nfft) * np.conj(np.fft.rfft(m, nfft)), nfft)
    lags = np.concatenate([np.arange(0, nfft // 2), np.arange(-nfft // 2, 0)])
    idx = np.flatnonzero(np.abs(lags) <= max(1, int(max_delay * fs)))
    i = idx[np.argmax(xc[idx])]
    lag = float(lags[i])
    y0, y1, y2 = xc[(i - 1) % nfft], xc[i], xc[(i + 1) % nfft]
    den = y0 - 2 * y1 + y2
    if den != 0:
        lag += 0.5 * (y0 - y2) / den
    return lag / fs


def floor_psd(x: np.ndarray, fs: float, resolution: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Line-free floor: running median (21 bins) of a Welch PSD of ``resolution`` Hz (unit^2/Hz)."""
    fp, p = power_spectral_density(x, fs, resolution=resolution)
    return fp, median_filter(p, 21)


def resonance_frequency(fp: np.ndarray, pf: np.ndarray, lo: float = 5.0, hi: float = 200.0) -> float | None:
    """Frequency (Hz) of the dominant hump of a floor PSD in [lo, hi], or None when there is none
    (peak less than 4 times the band's median)."""
    sm = uniform_filter1d(pf, 5)
    sel = (fp >= lo) & (fp <= hi)
    if sel.sum() < 10:
        return None
    i = int(np.argmax(np.where(sel, sm, -1.0)))
    if sm[i] < 4.0 * float(np.median(sm[sel])):
        return None
    j0, j1 = max(i - 1, 0), min(i + 1, len(sm) - 1)
    y0, y1, y2 = np.log(sm[j0]), np.log(sm[i]), np.log(sm[j1])
    den = y0 - 2 * y1 + y2
    return float(fp[i] + (0.5 * (y0 - y2) / den * (fp[1] - fp[0]) if den != 0 else 0.0))


def phase_coherence(segments: list[np.ndarray]) -> float:
    """Coherence ``|sum z_k| / sum |z_k|`` (0..1) of complex line amplitudes across segments.

    A line locked to the drive's angle has the same phase in every segment when the phase is
    referred to drive start (``complex_lines(..., t0=...)``): coherence 1.  A tone at a frequency
    ``delta`` away drifts by ``2 pi delta T`` per segment of length ``T``: the phasors spread and
    the coherence falls.  ``segments``: one array (a value per line) per segment; the lines'
    coherences are combined weighted by amplitude.
    """
    z = np.asarray(segments)  # (segments, lines)
    num = np.abs(z.sum(axis=0))
    den = np.abs(z).sum(axis=0)
    return float(num.sum() / den.sum()) if den.sum() > 0 else 0.0
