"""Prediction bands: statistics of the sampled flight runs and the verdict at the 95 % level.

For every requirement band of every channel, the level each sample run gives (the largest flat-top
line over the part of the band the window resolves, or the band rms: :mod:`cosim.analysis.requirements`)
is summarised as median and 5-95 % range (:func:`percentiles`, linear interpolation between order
statistics, ``numpy.percentile``).  The verdict at the 95 % level (:func:`verdict_95`):

- ``not evaluated`` when no sample completed, or when the runs' window gives no verdict at all
  (a run not longer than twice its settle time, a run that stopped early), with that reason;
- ``fail`` when the 95th percentile of the level is over the limit (as a single run, a resolved
  part of a band over the limit fails the band even when the rest is not resolved);
- ``not evaluated`` when the runs did not resolve the whole band (the reason the runs give);
- ``pass`` otherwise (the 95th percentile at or under the limit).

Main lines: each strong line of the nominal run is looked up in every sample's spectrum (largest
amplitude within :data:`LINE_BINS` bins, inside the flat-top main lobe of 5 bins) and summarised the
same way.  Units: levels and limits in the channel's unit (N or N.m), frequencies in Hz, margins in dB.
"""

from __future__ import annotations

import math
from collections import Counter

import numpy as np

from cosim.analysis.requirements import FAIL, NOT_EVALUATED, PASS, channel_status

PERCENTILES = (5.0, 50.0, 95.0)
LINE_BINS = 2     # a sample's line is its largest amplitude within +-2 bins of the nominal line
MAIN_LINES = 6    # strongest lines of the nominal run summarised per channel


def percentiles(values) -> dict:
    """``{"p5", "median", "p95", "n"}`` of ``values`` (linear interpolation; None for no value)."""
    x = np.asarray([v for v in values if v is not None], dtype=float)
    if not len(x):
        return {"p5": None, "median": None, "p95": None, "n": 0}
    p5, med, p95 = np.percentile(x, PERCENTILES)
    return {"p5": float(p5), "median": float(med), "p95": float(p95), "n": int(len(x))}


def verdict_95(limit: float, levels: list[float | None], band_reasons: list[str | None],
               run_reasons: list[str | None]) -> tuple[str, str | None]:
    """Verdict of one band at the 95 % level (module docstring).

    Parameters
    ----------
    limit : the mask's limit (channel unit).
    levels : each completed sample's level in the band (None: no line in the resolved part).
    band_reasons : each sample's reason the band is not (fully) evaluated, None when it is.
    run_reasons : each sample's reason none of its verdicts holds (None when they do).

    Returns
    -------
    ``(status, reason)``: ``pass`` / ``fail`` / ``not evaluated``, the reason only when not evaluated.
    """
    if not levels:
        return NOT_EVALUATED, "no sample run completed"
    why = _most_common(run_reasons)
    if why is not None:
        return NOT_EVALUATED, why
    if all(v is not None for v in levels) and percentiles(levels)["p95"] > limit:
        return FAIL, None
    why = _most_common(band_reasons)
    if why is not None or any(v is None for v in levels):
        return NOT_EVALUATED, why or "no line in the resolved part of the band"
    return PASS, None


def _most_common(reasons: list[str | None]) -> str | None:
    known = [r for r in reasons if r]
    return Counter(known).most_common(1)[0][0] if known else None


def margin_db(limit: float, level: float | None) -> float | None:
    """``20 log10(limit / level)`` in dB (None without a positive level)."""
    return 20 * math.log10(limit / level) if level and level > 0 else None


def band_statistics(channel: str, nominal: dict, samples: list[dict], unit: str) -> dict:
    """Median, 5-95 % range and 95 % verdict of every requirement band of one channel.

    Parameters
    ----------
    channel : ``Tz``, ``Fx``, ...
    nominal : the nominal run's analysis (``analysis`` of ``report.json``).
    samples : the completed samples' analyses (the same form).
    unit : the channel's unit.

    Returns
    -------
    ``{"unit", "bands": [...], "status", "worst_margin_95_db"}``.
    """
    bands = []
    for k, nb in enumerate(nominal[channel].get("verdicts", [])):
        vs = [s[channel]["verdicts"][k] for s in samples]
        levels = [v["level"] for v in vs]
        stats = percentiles(levels)
        status, reason = verdict_95(nb["limit"], levels, [v["reason"] for v in vs],
                                    [s["meta"].get("not_evaluated") for s in samples])
        bands.append({"f_lo_hz": nb["f_lo"], "f_hi_hz": nb["f_hi"], "limit": nb["limit"], "unit": unit,
                      "nominal": nb["level"], "nominal_status": nb["status"], **stats,
                      "margin_95_db": margin_db(nb["limit"], stats["p95"]), "status": status, "reason": reason,
                      "samples_failing": sum(1 for v in vs if v["status"] == FAIL),
                      "resolved_from_hz": nb["resolved_from_hz"]})
    status, worst = channel_status([{"status": b["status"], "margin_db": b["margin_95_db"]} for b in bands])
    return {"unit": unit, "bands": bands, "status": status, "worst_margin_95_db": worst}


def by_level(levels: list[float | None], draws: list[dict], factor: str) -> dict[str, float | None]:
    """Median of a band level over the samples at each level of a discrete factor (``{"0": median, ...}``):
    which alternative (a friction law) moves the band."""
    groups: dict[str, list] = {}
    for x, d in zip(levels, draws, strict=True):
        groups.setdefault(str(d[factor]), []).append(x)
    return {k: percentiles(v)["median"] for k, v in sorted(groups.items())}


def line_amplitude(f: np.ndarray, a: np.ndarray, f0: float) -> float | None:
    """Largest amplitude within :data:`LINE_BINS` bins of ``f0`` (None: ``f0`` outside the spectrum)."""
    if len(f) < 2 or not f[0] <= f0 <= f[-1]:
        return None
    df = float(f[1] - f[0])
    sel = np.abs(f - f0) <= LINE_BINS * df + 1e-9 * df
    return float(np.max(a[sel])) if np.any(sel) else None


def line_statistics(nominal_lines: list[dict], spectra: list[tuple[np.ndarray, np.ndarray]], unit: str,
                    bands: list[dict], f_min: float = 0.0, count: int = MAIN_LINES) -> list[dict]:
    """The ``count`` strongest nominal lines at or above ``f_min`` (Hz: the lowest frequency the window
    resolves), each as median and 5-95 % range over the samples' spectra."""
    out = []
    strong = [ln for ln in nominal_lines if ln["freq_hz"] >= f_min]
    for ln in sorted(strong, key=lambda d: -d["amplitude"])[:count]:
        f0 = ln["freq_hz"]
        stats = percentiles([line_amplitude(f, a, f0) for f, a in spectra])
        band = next((b for b in bands if b["f_lo_hz"] <= f0 < b["f_hi_hz"]), None)
        out.append({"freq_hz": f0, "unit": unit, "nominal": ln["amplitude"], **stats,
                    "band_limit": band["limit"] if band else None,
                    "margin_95_db": margin_db(band["limit"], stats["p95"]) if band else None})
    return sorted(out, key=lambda d: d["freq_hz"])


def spectrum_envelope(spectra: list[tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray] | None:
    """``(f Hz, percentiles (3, n_bins))``: 5th, 50th, 95th percentile of the amplitude in every bin
    over the samples (None without a sample)."""
    if not spectra:
        return None
    n = min(len(f) for f, _ in spectra)
    stack = np.vstack([np.asarray(a[:n], dtype=float) for _, a in spectra])
    return np.asarray(spectra[0][0][:n], dtype=float), np.percentile(stack, PERCENTILES, axis=0)
