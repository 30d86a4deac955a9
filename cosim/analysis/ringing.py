"""Is the analysed window stationary?  Line amplitudes of its two halves (issue 16, steady state).

A start transient that has not died out (the solar-array mode rings with a time constant of about
30 s) shows as a line whose amplitude changes from the first half of the analysed window to the
second; a stationary line (forced by the drive) keeps its amplitude.  For each channel and band the
strongest flat-top line of each half is compared:

    change = (a_2 - a_1) / max(a_1, a_2)

and a warning is given when ``|change| > RINGING_TOLERANCE``.  A free mode of time constant tau,
read in halves whose centres are T/2 apart (T the window), changes by 1 - exp(-T / (2 tau)): the
5 % tolerance flags tau < 9.7 T (tau < 88 s for a 9 s window; the flight array mode from rest has
tau = 61 s and changes by 7 %).  A line whose amplitude drifts for another reason (the cross loads of
a CoG that turns with the array) is flagged too: the window is not stationary either way.  The flat-top amplitude of a
stationary sine is exact within 0.1 % wherever it falls between bins (cosim.analysis.spectra), so
a stationary line stays well inside the tolerance, but only if no other line lies within its
main lobe: two stationary lines closer than the half window resolves beat, and their half-window
amplitudes differ although nothing rings.  A band is therefore judged only when every other line of
the record stronger than ``NEIGHBOUR_FRACTION`` of its strongest line (found in the Hann spectrum of
the whole window, which resolves lines 3 bins apart) is at least ``RESOLVE_BINS`` half-window bins
away (flat-top leakage there: 1e-6).  Bands whose lines are below ``RINGING_FLOOR`` of the
channel's strongest line are not judged either (their peak is leakage).
"""

from __future__ import annotations

import numpy as np
from scipy import signal

from cosim.analysis.spectra import amplitude_spectrum

RINGING_TOLERANCE = 0.05  # relative change of a band's strongest line between the two halves
RINGING_FLOOR = 0.01  # bands weaker than this fraction of the channel's strongest line are skipped
MIN_BINS = 4  # a band narrower than 4 bins of a half window (flat-top main lobe) is not judged
RESOLVE_BINS = 5.0  # flat-top main lobe half-width in bins: leakage 1.6 % at 4 bins, 1e-6 at 5
NEIGHBOUR_FRACTION = 0.01  # a neighbour this weak beats the line by at most +-1 %: 2 % between halves


def _resolved(f_hann: np.ndarray, a_hann: np.ndarray, f0: float, a0: float, width: float) -> bool:
    """No line stronger than NEIGHBOUR_FRACTION a0 within ``width`` Hz of f0 (other than f0's own peak)."""
    peaks, _ = signal.find_peaks(a_hann)
    for i in peaks:
        d = abs(f_hann[i] - f0)
        if 2.0 * (f_hann[1] - f_hann[0]) < d < width and a_hann[i] > NEIGHBOUR_FRACTION * a0:
            return False
    return True


def _band_peak(f: np.ndarray, a: np.ndarray, lo: float, hi: float) -> tuple[float, float] | None:
    sel = (f >= lo) & (f < hi) & (f > 0)
    if sel.sum() < MIN_BINS:
        return None
    i = int(np.argmax(np.where(sel, a, -1.0)))
    return float(f[i]), float(a[i])


def ringing(time: np.ndarray, channels: dict[str, np.ndarray], bands, settle_time: float = 0.0,
            tolerance: float = RINGING_TOLERANCE, units: dict[str, str | None] | None = None) -> list[dict]:
    """Bands whose strongest line changes by more than ``tolerance`` between the window's halves.

    Parameters
    ----------
    time : uniform sample times (s).
    channels : channel name -> samples (N or N.m).
    bands : ``[(f_lo, f_hi), ...]`` in Hz.
    settle_time : s from the first sample left out, as in the analysis.
    units : channel -> its unit, written after the line amplitudes of the message.

    Returns
    -------
    One dict per flagged band: ``channel, f_lo, f_hi, first: (f Hz, amplitude), second: (f, amplitude),
    change`` (relative, signed: negative when the line decays), ``window_s`` and ``message``.
    """
    time = np.asarray(time, dtype=float)
    sel = time >= time[0] + settle_time
    t = time[sel]
    if len(t) < 32:
        return []
    fs = 1.0 / float(np.median(np.diff(t)))
    half = len(t) // 2
    out = []
    for name, x in channels.items():
        x = np.asarray(x, dtype=float)[sel]
        u = f" {(units or {}).get(name)}" if (units or {}).get(name) else ""
        f_h, a_h = amplitude_spectrum(x, fs, window="hann")
        f1, a1 = amplitude_spectrum(x[:half], fs)
        f2, a2 = amplitude_spectrum(x[half:2 * half], fs)
        top = max(float(a1[1:].max(initial=0.0)), float(a2[1:].max(initial=0.0)))
        if top <= 0.0:
            continue
        for lo, hi in bands:
            p1, p2 = _band_peak(f1, a1, lo, hi), _band_peak(f2, a2, lo, hi)
            if p1 is None or p2 is None:
                continue
            big = max(p1[1], p2[1])
            if big < RINGING_FLOOR * top:
                continue
            width = RESOLVE_BINS * fs / half  # Hz: RESOLVE_BINS bins of a half window
            if not all(_resolved(f_h, a_h, f0, big, width) for f0 in (p1[0], p2[0])):
                continue
            change = (p2[1] - p1[1]) / big
            if abs(change) > tolerance:
                out.append({
                    "channel": name, "f_lo": float(lo), "f_hi": float(hi), "first": p1, "second": p2,
                    "change": change, "window_s": float(t[-1] - t[0]),
                    "message": (f"{name} [{lo:g}, {hi:g}] Hz: the strongest line is {p1[1]:.3g}{u} at {p1[0]:.3g} "
                                f"Hz in the first half of the analysed window and {p2[1]:.3g}{u} at {p2[0]:.3g} Hz in "
                                f"the second ({100 * change:+.1f} %, tolerance {100 * tolerance:.0f} %): the "
                                f"window is not stationary (a start transient still rings?); start in "
                                f"equilibrium (experiment.initial_state = \"steady\") or analyse later "
                                f"(analysis.settle_time)"),
                })
    return out


def stationarity(time: np.ndarray, channels: dict[str, np.ndarray], bands, settle_time: float = 0.0,
                 units: dict[str, str | None] | None = None) -> dict:
    """The report's stationarity entries of an analysed window: ``{"ringing": [...], "warnings": [...]}``.

    ``ringing`` is :func:`ringing` (one dict per flagged band), ``warnings`` its messages; both go in
    the analysis ``meta`` of ``cosim run`` (``report.json``) and of every DoE run alike.

    Parameters
    ----------
    time : uniform sample times (s).
    channels : channel name -> samples (N or N.m).
    bands : ``[(f_lo, f_hi), ...]`` in Hz.
    settle_time : s from the first sample left out, as in the analysis (its ``meta.settle_time_s``).
    units : channel -> its unit, for the messages (as :func:`ringing`).
    """
    rings = ringing(time, channels, bands, settle_time, units=units)
    return {"ringing": rings, "warnings": [r["message"] for r in rings]}
