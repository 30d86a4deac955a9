"""Micro-vibration analysis of interface loads (the form the paper and requirements use).

- :func:`amplitude_spectrum`: single-sided line amplitudes with a flat-top window
  (scipy.signal.windows.flattop; scalloping loss < 0.01 dB, so a sine's amplitude is read
  within 0.1 % wherever it falls between bins; paper section 5).
- :func:`power_spectral_density`: Welch PSD (Hann, 50 % overlap) and cumulative RMS.
- :func:`band_levels`: band RMS (PSD integral) and band peak (largest flat-top line).
- :func:`find_lines`: spectral lines with their prominence over the local noise floor
  (running median of the amplitude spectrum).
- requirement masks and verdicts (pass, fail, not evaluated): :mod:`cosim.analysis.requirements`.

Units: amplitudes in the channel's unit (N or N.m), PSD in unit^2/Hz, frequencies in Hz.
"""

from __future__ import annotations

import math

import numpy as np
from scipy import ndimage, signal

from cosim.analysis.requirements import Requirement, channel_status, legacy_pass, verdicts
from cosim.errors import InputError

DEFAULT_BANDS = ((0.0, 5.0), (5.0, 20.0), (20.0, 100.0), (100.0, 500.0))


def amplitude_spectrum(x: np.ndarray, fs: float, window: str = "flattop",
                       detrend: str | bool = "constant") -> tuple[np.ndarray, np.ndarray]:
    """Single-sided amplitude spectrum (peak amplitude of each line).

    Parameters
    ----------
    x : samples, uniformly spaced.
    fs : sampling rate (Hz).
    window : a scipy.signal window name; ``"flattop"`` for line amplitudes.
    detrend : passed to scipy.signal.detrend (``"constant"`` removes the mean).

    Returns
    -------
    f : frequencies (Hz), bin width fs/len(x).
    a : amplitudes in the unit of ``x``: a sine ``A sin(2 pi f0 t)`` shows ``A`` at ``f0``.
    """
    x = np.asarray(x, dtype=float)
    n = len(x)
    if n < 8:
        raise ValueError("need at least 8 samples for a spectrum")
    if detrend:
        x = signal.detrend(x, type=detrend)
    w = signal.get_window(window, n, fftbins=False)
    spec = np.fft.rfft(x * w)
    a = np.abs(spec) * (2.0 / w.sum())
    a[0] *= 0.5
    if n % 2 == 0:
        a[-1] *= 0.5
    f = np.fft.rfftfreq(n, 1.0 / fs)
    return f, a


def power_spectral_density(x: np.ndarray, fs: float, resolution: float | None = None
                           ) -> tuple[np.ndarray, np.ndarray]:
    """Welch PSD (unit^2/Hz) with Hann segments of 1/``resolution`` s (default: 8 segments)."""
    x = np.asarray(x, dtype=float)
    n = len(x)
    if resolution:
        nper = min(n, int(round(fs / resolution)))
    else:
        nper = max(16, n // 4)
    f, p = signal.welch(x, fs=fs, window="hann", nperseg=nper, noverlap=nper // 2, detrend="constant",
                        scaling="density")
    return f, p


def cumulative_rms(f: np.ndarray, psd: np.ndarray) -> np.ndarray:
    """sqrt of the running integral of the PSD (trapezoidal), same unit as the signal."""
    from scipy.integrate import cumulative_trapezoid

    return np.sqrt(np.maximum(cumulative_trapezoid(psd, f, initial=0.0), 0.0))


def band_rms(f: np.ndarray, psd: np.ndarray, f_lo: float, f_hi: float) -> float:
    """RMS in [f_lo, f_hi) from the PSD (rectangle rule on the Welch bins)."""
    if len(f) < 2:
        return 0.0
    df = f[1] - f[0]
    sel = (f >= f_lo) & (f < f_hi)
    return float(math.sqrt(max(psd[sel].sum() * df, 0.0)))


def band_levels(f_a, a, f_p, p, bands) -> list[dict]:
    out = []
    for lo, hi in bands:
        sel = (f_a >= lo) & (f_a < hi) & (f_a > 0)
        if np.any(sel):
            i = int(np.argmax(np.where(sel, a, -1.0)))
            peak, f_peak = float(a[i]), float(f_a[i])
        else:
            peak, f_peak = 0.0, None
        out.append({"f_lo": float(lo), "f_hi": float(hi), "rms": band_rms(f_p, p, lo, hi),
                    "peak": peak, "peak_freq_hz": f_peak})
    return out


def noise_floor(a: np.ndarray, width_bins: int = 101) -> np.ndarray:
    """Local noise floor of an amplitude spectrum: running median over ``width_bins``."""
    width = max(3, min(width_bins, len(a) // 2 * 2 - 1))
    return ndimage.median_filter(a, size=width, mode="nearest")


def find_lines(f: np.ndarray, a: np.ndarray, min_prominence_db: float = 12.0, max_lines: int = 50,
               f_min: float = 0.0, floor: np.ndarray | None = None) -> list[dict]:
    """Spectral lines: local maxima standing ``min_prominence_db`` above the local floor.

    Returns dicts ``{freq_hz, amplitude, prominence_db}`` sorted by amplitude (largest
    first).  A flat-top window spreads a line over ~5 bins, so peaks closer than 4 bins
    are merged.
    """
    if floor is None:
        floor = noise_floor(a)
    floor = np.maximum(floor, np.finfo(float).tiny)
    peaks, _ = signal.find_peaks(a, distance=4)
    lines = []
    thr = 10 ** (min_prominence_db / 20.0)
    for i in peaks:
        if f[i] <= f_min or f[i] == 0:
            continue
        ratio = a[i] / floor[i]
        if ratio >= thr:
            lines.append({"freq_hz": float(f[i]), "amplitude": float(a[i]),
                          "prominence_db": float(20 * math.log10(ratio))})
    lines.sort(key=lambda d: -d["amplitude"])
    return lines[:max_lines]


def analyze_channel(x: np.ndarray, fs: float, bands=DEFAULT_BANDS, requirement: Requirement | None = None,
                    channel: str = "", max_lines: int = 30, psd_resolution: float | None = None,
                    not_evaluated: str | None = None) -> dict:
    """Full analysis of one channel: rms, lines, bands, verdicts (and the spectra).

    ``not_evaluated``: a reason why no verdict of this window can be trusted (the run is shorter than
    its settle time); an identically zero channel is not evaluated either (nothing models it).
    """
    x = np.asarray(x, dtype=float)
    if not_evaluated is None and not np.any(x):
        not_evaluated = "channel identically zero: nothing in the model produces it"
    f_a, a = amplitude_spectrum(x, fs)
    f_p, p = power_spectral_density(x, fs, psd_resolution)
    bands = [b for b in bands if b[0] < fs / 2]
    res = {
        "rms": float(np.sqrt(np.mean((x - x.mean()) ** 2))),
        "mean": float(x.mean()),
        "peak_to_peak": float(x.max() - x.min()),
        "lines": [{"freq_hz": d["freq_hz"], "amplitude": d["amplitude"], "prominence_db": d["prominence_db"]}
                  for d in find_lines(f_a, a, max_lines=max_lines)],
        "bands": band_levels(f_a, a, f_p, p, bands),
        "frequency_resolution_hz": float(fs / len(x)),
    }
    if requirement is not None:
        v = verdicts(channel, f_a, a, f_p, p, requirement, not_evaluated)
        status, worst = channel_status(v)
        res["verdicts"] = v
        res["status"] = status
        res["pass"] = legacy_pass(status)  # None: not evaluated or no mask axis
        res["worst_margin_db"] = worst
    res["_spectra"] = (f_a, a, f_p, p)
    return res


def analyze(time: np.ndarray, channels: dict[str, np.ndarray], bands=DEFAULT_BANDS,
            requirement: Requirement | None = None, settle_time: float = 0.0,
            not_evaluated: str | None = None, units: dict[str, str | None] | None = None) -> dict:
    """Analyse every load channel after ``settle_time`` (s from the first sample).

    ``units``: channel -> its unit (declared by the FMU or the record), written as the channel's
    ``unit``: that of its rms, mean, peak-to-peak, line amplitudes, band levels, verdict levels and
    limits (None: not declared).

    A record no longer than twice its settle time is analysed over its second half, and its
    verdicts are "not evaluated" (what it shows is the start-up transient, not the steady state);
    so are they with a ``not_evaluated`` reason from the caller (a run that stopped early).

    Returns ``{"meta": {...}, CHANNEL: {rms, lines, bands, verdicts, ...}, ...}``.
    """
    time = np.asarray(time)
    span = float(time[-1] - time[0])
    requested, cut = settle_time, not_evaluated
    if settle_time > 0 and span <= 2 * settle_time:
        settle_time = 0.5 * span
        cut = cut or (f"the {span:.4g} s record is not longer than twice its settle time {requested:g} s: "
               f"its second half is a transient, run to at least {2 * requested:g} s")
    sel = time >= time[0] + settle_time
    if sel.sum() < 16:
        raise InputError(f"fewer than 16 samples after the settle time {settle_time} s")
    t = time[sel]
    fs = 1.0 / float(np.median(np.diff(t)))
    out = {"meta": {"sampling_rate_hz": fs, "duration_s": float(t[-1] - t[0]),
                    "settle_time_s": settle_time, "settle_time_requested_s": requested,
                    "not_evaluated": cut, "window": "flattop",
                    "requirement": requirement.name if requirement else None,
                    "channels": list(channels),
                    "units": {"channel": "each channel's 'unit': its rms, mean, peak_to_peak, line amplitudes, "
                                         "band rms and peak, verdict level and limit",
                              "frequency": "Hz", "margin_db": "dB", "prominence_db": "dB", "time": "s"}}}
    for name, x in channels.items():
        out[name] = {"unit": (units or {}).get(name),
                     **analyze_channel(np.asarray(x)[sel], fs, bands, requirement, name, not_evaluated=cut)}
    return out


def channel_results(analysis: dict) -> dict[str, dict]:
    """The per-channel part of an analysis (every key but ``meta``)."""
    return {k: v for k, v in analysis.items() if k != "meta"}


def strip_spectra(analysis: dict) -> dict:
    """Copy of an analysis without the numpy spectra (for JSON)."""
    return {k: (v if k == "meta" else {kk: vv for kk, vv in v.items() if not kk.startswith("_")})
            for k, v in analysis.items()}


def uniform_channels(time: np.ndarray, channels: dict[str, np.ndarray]) -> tuple[np.ndarray, dict]:
    """The channels on a uniform time grid: unchanged when the record is uniform, else
    (variable-step ECCO results) linearly resampled at the median step."""
    dt = np.diff(time)
    if not len(dt) or np.ptp(dt) <= 1e-6 * np.median(dt):
        return time, channels
    fs = 1.0 / float(np.median(dt[dt > 0]))
    new = {}
    t_u = time
    for k, x in channels.items():
        t_u, new[k] = resample_uniform(time, x, fs)
    return t_u, new


def resample_uniform(time: np.ndarray, x: np.ndarray, fs: float) -> tuple[np.ndarray, np.ndarray]:
    """Linear resampling onto a uniform grid (for variable-step results)."""
    t = np.arange(time[0], time[-1], 1.0 / fs)
    return t, np.interp(t, time, x)
