"""Micro-vibration report of a run or a record: ``report.json`` / ``analysis.json`` + PNGs."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from cosim.analysis import json_out
from cosim.analysis.records import LOAD_CHANNELS
from cosim.analysis.requirements import load_requirement
from cosim.analysis.ringing import stationarity
from cosim.analysis.spectra import (
    DEFAULT_BANDS,
    analyze,
    channel_results,
    strip_spectra,
    uniform_channels,
)
from cosim.errors import InputError


def _json_default(o):
    if isinstance(o, np.floating | np.integer):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(type(o))


def analysis_settings(settings: dict, base: Path) -> tuple[list, object, float, list[str] | None]:
    bands = settings.get("bands", DEFAULT_BANDS)
    try:
        bands = [(float(lo), float(hi)) for lo, hi in bands]
    except (TypeError, ValueError):
        raise InputError("analysis.bands must be a list of [f_lo, f_hi] pairs") from None
    req = settings.get("requirement")
    requirement = load_requirement(base / req) if req else None
    settle = float(settings.get("settle_time", 0.0))
    channels = settings.get("channels")
    return bands, requirement, settle, channels


def load_channels_of(columns: list[str], data: np.ndarray, wanted: list[str] | None) -> dict[str, np.ndarray]:
    """Pick the interface-load columns (``unit.Tz`` -> ``Tz``) or the named columns."""
    out = {}
    if wanted:
        for w in wanted:
            if w not in columns:
                raise InputError(f"analysis.channels: no recorded column {w!r}")
            out[w.rsplit(".", 1)[-1] if w.rsplit(".", 1)[-1] in LOAD_CHANNELS else w] = data[:, columns.index(w)]
        return out
    for i, c in enumerate(columns):
        short = c.rsplit(".", 1)[-1]
        if short in LOAD_CHANNELS and short not in out:
            out[short] = data[:, i]
    return out


def write_analysis(time: np.ndarray, channels: dict[str, np.ndarray], out_dir: Path, bands=DEFAULT_BANDS,
                   requirement=None, settle_time: float = 0.0, figures: bool = True, title: str = "",
                   name: str = "analysis.json", extra: dict | None = None,
                   not_evaluated: str | None = None, drive=None, on_figure=None,
                   units: dict[str, str | None] | None = None) -> dict:
    """Analyse ``channels`` (:func:`cosim.analysis.spectra.analyze`), write ``out_dir/name`` and the figures.

    ``drive``: the run's :class:`cosim.analysis.drive_orders.DriveFrequencies`, whose orders label the
    spectra's lines (None: frequencies only); ``on_figure``: called with each PNG's path once written;
    ``units``: channel -> its unit (from the FMU's model description or the record's header), written
    as each channel's ``unit`` and on the figures' axes; ``extra``: blocks written beside ``analysis``.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    if not channels:
        raise InputError("no load channel (Fx, Fy, Fz, Tx, Ty, Tz) to analyse")
    time, channels = uniform_channels(time, channels)  # variable step (ECCO): resample
    res = analyze(time, channels, bands, requirement, settle_time, not_evaluated, units=units)
    if figures:
        from cosim.analysis.drive_orders import order_namer
        from cosim.analysis.plots import plot_channel

        sel = time >= time[0] + settle_time
        for ch, r in channel_results(res).items():
            plot_channel(ch, time[sel], np.asarray(channels[ch])[sel], r, out_dir, requirement, title,
                         bands=bands, namer=order_namer(drive, r["frequency_resolution_hz"]), on_figure=on_figure)
    clean = strip_spectra(res)
    # stationarity of the analysed window (cosim.analysis.ringing): in report.json and on the console
    clean["meta"].update(stationarity(time, channels, bands, res["meta"]["settle_time_s"], units=units))
    for message in clean["meta"]["warnings"]:
        print(f"warning: {message}", file=sys.stderr)
    if extra:
        clean = {**extra, "analysis": clean}
    (out_dir / name).write_text(json_out.dumps(clean, indent=2, default=_json_default))
    return clean
