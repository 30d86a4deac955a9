"""Requirement masks and honest verdicts: pass, fail or not evaluated, with the reason.

A mask (``scenarios/requirements/*.toml``) gives, per frequency band and axis, a limit on the FFT
line amplitude (flat-top window) or on the band rms (Welch PSD) of an interface load.  A band's
verdict is

- ``"fail"`` when the level over the part of the band the window resolves exceeds the limit
  (a part of the band already over the limit fails the band, whatever the rest holds);
- ``"pass"`` when the window resolves the whole band and its level is within the limit;
- ``"not evaluated"`` otherwise, with the reason: the band (or its lower part) lies below the
  lowest frequency the window resolves, the run is shorter than its settle time, or the channel is
  identically zero (nothing in the model produces it).

The lowest resolved frequency of an FFT of a window of length T is the half-width of the window's
main lobe: the flat-top window's first null is 5 bins from the line (scipy.signal.windows.flattop,
a 5-term window), so lines below 5/T Hz merge with the leakage of the removed mean.  For the Welch
PSD the Hann main lobe is 2 bins of its segment.  A channel passes only when every band was
evaluated and passed; it fails when a band fails; otherwise it is not evaluated.  No sentinel
numbers: a margin that does not exist is ``None``.

Units: limits and levels in the channel's unit (N or N.m), frequencies in Hz, margins in dB
(``20 log10(limit / level)``).
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cosim.errors import InputError
from cosim.model.files import read_text_bounded

MASK_AXES = {"Tz": "Tz", "Tx": "Txy", "Ty": "Txy", "Fx": "F", "Fy": "F", "Fz": "F"}
FLATTOP_HALF_LOBE_BINS = 5.0  # first null of scipy's 5-term flat-top window, in bins
HANN_HALF_LOBE_BINS = 2.0  # first null of the Hann window, in bins
PASS, FAIL, NOT_EVALUATED = "pass", "fail", "not evaluated"


@dataclass
class Requirement:
    name: str
    quantity: str
    bands: list[dict]
    path: Path | None = None


def load_requirement(path: str | Path) -> Requirement:
    """Read a requirement mask TOML (format of ``scenarios/requirements/*.toml``)."""
    path = Path(path)
    try:
        data = tomllib.loads(read_text_bounded(path, "requirement file"))
    except tomllib.TOMLDecodeError as exc:
        raise InputError(f"TOML syntax error: {exc}", file=str(path)) from None
    bands = data.get("band")
    if not isinstance(bands, list) or not bands:
        raise InputError("requirement has no [[band]] entries", file=str(path))
    for i, b in enumerate(bands):
        if "f_lo" not in b or "f_hi" not in b or not b["f_hi"] > b["f_lo"]:
            raise InputError(f"band {i + 1}: needs f_lo < f_hi", file=str(path))
    quantity = data.get("quantity", "fft_line_amplitude")
    if quantity not in ("fft_line_amplitude", "band_rms"):
        raise InputError(f"quantity {quantity!r} unknown (fft_line_amplitude | band_rms)", file=str(path))
    return Requirement(data.get("name", path.stem), quantity, bands, path)


def lowest_resolved_hz(req: Requirement, f_a: np.ndarray, f_p: np.ndarray) -> float:
    """Lowest frequency (Hz) whose level the spectra of this analysis window resolve."""
    if req.quantity == "fft_line_amplitude":
        return FLATTOP_HALF_LOBE_BINS * float(f_a[1] - f_a[0])
    return HANN_HALF_LOBE_BINS * float(f_p[1] - f_p[0])


def window_needed_s(req: Requirement, f_lo: float, f_a: np.ndarray, f_p: np.ndarray) -> float:
    """Analysis window (s) that resolves lines down to ``f_lo`` (Hz) with this quantity's spectrum."""
    if req.quantity == "fft_line_amplitude":
        return FLATTOP_HALF_LOBE_BINS / f_lo
    # Welch: the segment length sets the resolution; the window holds len(x) / nperseg segments
    seg_ratio = float(f_p[1] - f_p[0]) / float(f_a[1] - f_a[0])
    return HANN_HALF_LOBE_BINS * seg_ratio / f_lo


def _level(req: Requirement, lo: float, hi: float, f_a, a, f_p, p) -> tuple[float | None, float | None]:
    """Level in [lo, hi) Hz: the largest line (and its frequency) or the band rms."""
    from cosim.analysis.spectra import band_rms

    if req.quantity == "fft_line_amplitude":
        sel = (f_a >= lo) & (f_a < hi) & (f_a > 0)
        if not np.any(sel):
            return None, None
        i = int(np.argmax(np.where(sel, a, -1.0)))
        return float(a[i]), float(f_a[i])
    return band_rms(f_p, p, lo, hi), None


def verdicts(channel: str, f_a, a, f_p, p, req: Requirement, not_evaluated: str | None = None) -> list[dict]:
    """Verdict per band for one channel.

    Parameters
    ----------
    channel : load channel name (``Tz``, ``Fx``, ...); channels without a mask axis get no verdicts.
    f_a, a : flat-top amplitude spectrum (Hz, channel unit).
    f_p, p : Welch PSD (Hz, unit^2/Hz).
    req : the mask.
    not_evaluated : a reason that applies to every band (run shorter than its settle time, channel
        identically zero); the levels are still reported.

    Returns
    -------
    One dict per band with a limit for this axis: ``f_lo``, ``f_hi`` (Hz), ``limit``, ``level``
    (channel unit, over the resolved part; None if no line falls in it), ``freq_hz``,
    ``margin_db`` (None without a finite margin), ``status`` (pass | fail | not evaluated),
    ``reason`` (None for a full evaluation), ``resolved_from_hz``, ``window_needed_s`` (when the
    band is not resolved) and ``pass`` (True / False / None, kept for the older schema).
    """
    axis = MASK_AXES.get(channel)
    if axis is None:
        return []
    f_min = lowest_resolved_hz(req, f_a, f_p)
    f_top = float(f_a[-1])
    out = []
    for b in req.bands:
        limit = b.get(axis)
        if limit is None:
            continue
        lo, hi = float(b["f_lo"]), float(b["f_hi"])
        reason, needed = not_evaluated, None
        if hi > f_top:
            reason = reason or (f"band above the Nyquist frequency {f_top:.4g} Hz of the record" if lo >= f_top
                                else f"lines above the Nyquist frequency {f_top:.4g} Hz not observed")
        # a band starting at 0 Hz means "every line up to f_hi": it is resolved from f_min on
        resolved_lo = max(lo, f_min)
        level, f_at = _level(req, resolved_lo, hi, f_a, a, f_p, p) if resolved_lo < hi else (None, None)
        if reason is None and lo > 0 and f_min > lo:
            needed = window_needed_s(req, lo, f_a, f_p)
            part = "the band" if f_min >= hi else f"lines below {f_min:.3g} Hz"
            reason = (f"{part} not resolved: the {1 / float(f_a[1] - f_a[0]):.3g} s analysis window resolves "
                      f"lines above {f_min:.3g} Hz; a window of {needed:.4g} s resolves {lo:g} Hz")
        margin = 20 * math.log10(limit / level) if level and level > 0 else None
        exceeded = level is not None and level > limit
        status = FAIL if exceeded and not_evaluated is None else NOT_EVALUATED if reason else PASS
        out.append({"f_lo": lo, "f_hi": hi, "limit": float(limit), "level": level, "freq_hz": f_at,
                    "margin_db": margin, "status": status, "reason": reason if status != FAIL else None,
                    "resolved_from_hz": resolved_lo, "window_needed_s": needed,
                    "pass": legacy_pass(status)})
    return out


def legacy_pass(status: str | None) -> bool | None:
    """The older schema's ``pass``: True / False, None when not evaluated (or no verdict)."""
    return {PASS: True, FAIL: False}.get(status)


def channel_status(v: list[dict]) -> tuple[str | None, float | None]:
    """(status, worst margin in dB over the evaluated bands) of a channel's verdicts."""
    if not v:
        return None, None
    statuses = {d["status"] for d in v}
    status = FAIL if FAIL in statuses else PASS if statuses == {PASS} else NOT_EVALUATED
    margins = [d["margin_db"] for d in v if d["status"] != NOT_EVALUATED and d["margin_db"] is not None]
    return status, min(margins, default=None)


def verdict_line(r: dict) -> str:
    """One console phrase for a channel's result: status, worst margin, bands not evaluated and why."""
    status = r.get("status")
    if status is None:
        return ""
    margin = r.get("worst_margin_db")
    text = f"requirement {status.upper()}" + (f" (worst margin {margin:.1f} dB)" if margin is not None else "")
    by_reason: dict[str, list[str]] = {}
    for d in r.get("verdicts", []):
        if d["status"] == NOT_EVALUATED:
            by_reason.setdefault(d["reason"], []).append(f"[{d['f_lo']:g}:{d['f_hi']:g}]")
    n = len(r.get("verdicts", []))
    for reason, bands in by_reason.items():
        which = f"all {n} bands" if len(bands) == n > 1 else ", ".join(bands) + " Hz"
        text += f"; {which} not evaluated: {reason}"
    return text
