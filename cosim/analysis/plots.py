"""Figures of a micro-vibration analysis (matplotlib, PNG, Agg backend).

Time history (the whole window as an envelope, and a zoom on a few periods of the strongest line),
flat-top amplitude spectrum with the requirement mask (paper Figs. 9, 13), PSD with cumulative RMS.
Log scales where engineers read them; the frequency axis stops at the analysis range (the
requirement's highest band edge, else the highest analysis band); every axis has its unit.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np

from cosim.analysis.records import CHANNEL_UNITS
from cosim.analysis.requirements import MASK_AXES, Requirement

ENVELOPE_BINS = 1500  # columns of the time-history envelope (about one per pixel at dpi 110)
ZOOM_PERIODS = 5  # periods of the strongest line in the zoomed time history
LABEL_MERGE = 0.03  # lines closer than 3 % in frequency share one label (decades: log10(1.03) = 0.013)


def pyplot():
    """matplotlib.pyplot with the non-interactive Agg backend (figures are files, no screen)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def analysis_f_max(requirement: Requirement | None, bands, fs: float) -> float:
    """Upper end (Hz) of the figures' frequency axis: the scope of the analysis, not Nyquist."""
    edges = [float(b["f_hi"]) for b in requirement.bands] if requirement is not None else []
    edges += [float(hi) for _, hi in (bands or ())]
    return min(max(edges), fs / 2) if edges else fs / 2


def line_labels(lines: list[dict], n: int = 8,
                namer: Callable[[float], str | None] | None = None) -> list[tuple[float, float, str]]:
    """Labels for the ``n`` strongest lines: lines within 3 % of each other share one label
    ("22.6/23.2/24.2 Hz") placed at the strongest, so that labels do not print over each other.

    ``namer``: ``f -> name or None`` of the drive order a line sits on (mathtext,
    :func:`cosim.analysis.drive_orders.order_namer`); the label then ends with the names of its lines
    ("23.7 Hz $f_\\mu$")."""
    groups: list[list[dict]] = []
    for ln in sorted(lines, key=lambda d: -d["amplitude"])[:n]:
        for g in groups:
            if abs(ln["freq_hz"] / g[0]["freq_hz"] - 1.0) < LABEL_MERGE:
                g.append(ln)
                break
        else:
            groups.append([ln])
    out = []
    for g in groups:
        ordered = sorted(g, key=lambda d: d["freq_hz"])
        freqs = "/".join(f"{d['freq_hz']:.3g}" for d in ordered)
        names = []
        for d in ordered:
            name = namer(d["freq_hz"]) if namer is not None else None
            if name and name not in names:
                names.append(name)
        out.append((g[0]["freq_hz"], g[0]["amplitude"], f"{freqs} Hz" + (f" {'/'.join(names)}" if names else "")))
    return out


def _text_box(ann, renderer):
    """Display-space box of an annotation's text (without its leader line)."""
    from matplotlib.text import Text

    ann.update_positions(renderer)
    return Text.get_window_extent(ann, renderer)


def place_labels(ax, labels: list[tuple[float, float, str]], obstacles=(), fontsize: float = 7) -> list:
    """Annotate lines so that no label overlaps another, an obstacle (legend, title) or leaves the axes.

    Call it once the figure's layout is final (the boxes are measured in display space): each
    label, in the order given (strongest first), takes the first free place among: above its line
    (centred, right, left), stacked upward, then below it; a displaced label gets a leader line.  Returns the
    annotations."""
    fig = ax.figure
    renderer = fig.canvas.get_renderer()
    area = ax.get_window_extent(renderer)
    taken = [o.get_window_extent(renderer) for o in obstacles if o is not None]
    anns = []
    for f, a, text in labels:
        ann = ax.annotate(text, (f, a), fontsize=fontsize, textcoords="offset points", xytext=(3, 3),
                          arrowprops={"arrowstyle": "-", "lw": 0.5, "color": "0.35"})
        h = _text_box(ann, renderer).height * 72.0 / fig.dpi + 1.0  # points
        spots = [(dx, 3.0 + k * h) for k in range(7) for dx in (0.0, 3.0, -3.0)] \
            + [(dx, -3.0 - k * h) for k in range(1, 5) for dx in (3.0, -3.0)]
        chosen = None
        for dx, dy in spots:
            ann.xyann = (dx, dy)
            ann.set_horizontalalignment("center" if dx == 0 else "left" if dx > 0 else "right")
            ann.set_verticalalignment("bottom" if dy > 0 else "top")
            box = _text_box(ann, renderer)
            inside = box.x0 >= area.x0 and box.x1 <= area.x1 and box.y0 >= area.y0 and box.y1 <= area.y1
            if inside and not any(box.overlaps(t) for t in taken):
                chosen = (dx, dy, box)
                break
        if chosen is None:  # no free place: the first one (an overlap rather than a lost label)
            dx, dy = spots[0]
            ann.xyann = (dx, dy)
            ann.set_horizontalalignment("center")
            ann.set_verticalalignment("bottom")
            chosen = (dx, dy, _text_box(ann, renderer))
        ann.arrow_patch.set_visible((chosen[0], chosen[1]) != spots[0])
        taken.append(chosen[2])
        anns.append(ann)
    return anns


def fit_layout(fig) -> None:
    """``tight_layout``, twice: legends anchored beside or above an axes move with it, and one
    pass does not settle them.  :func:`save_figure` then keeps whatever still reaches past an edge."""
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # "not able to make room": save_figure keeps it all
        fig.tight_layout()
        fig.tight_layout()


def save_figure(plt, fig, path: Path, layout: bool = True) -> Path:
    """Write ``fig`` as a PNG (110 dpi) that holds everything it draws: tick labels, legends and
    titles past the figure's edges widen the image instead of being clipped
    (``bbox_inches="tight"``); ``layout``: :func:`fit_layout` first (not for a figure whose labels
    were placed on its final layout)."""
    if layout:
        fit_layout(fig)
    fig.savefig(path, dpi=110, bbox_inches="tight", pad_inches=0.1)
    plt.close(fig)
    return path


def channel_unit(name: str, result: dict) -> str:
    """The unit of a channel's axes: its analysis' ``unit`` (the declared one; None: not declared),
    else the load channel's unit of the record format."""
    if "unit" in result:
        return result["unit"] or "unit not declared"
    return CHANNEL_UNITS.get(name.rsplit(".", 1)[-1], "")


def _envelope(time: np.ndarray, x: np.ndarray, bins: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(t, min, max) per column: a dense record drawn as its envelope instead of a solid block."""
    n = len(x) // bins
    if n < 2:
        return time, x, x
    m = n * bins
    xs = x[:m].reshape(bins, n)
    return time[:m].reshape(bins, n).mean(axis=1), xs.min(axis=1), xs.max(axis=1)


def _time_figure(plt, name: str, unit: str, time: np.ndarray, x: np.ndarray, result: dict, title: str):
    lines = result.get("lines", [])
    f0 = lines[0]["freq_hz"] if lines else None
    span = float(time[-1] - time[0]) if len(time) > 1 else 0.0
    dense = f0 is not None and span * f0 > 4 * ZOOM_PERIODS and len(x) > 2 * ENVELOPE_BINS
    if not dense:
        fig, ax = plt.subplots(figsize=(8, 3.5))
        ax.plot(time, x, lw=0.6)
        ax.set_title(f"{title} {name}: time history".strip())
        axes = [ax]
    else:
        fig, axes = plt.subplots(2, 1, figsize=(8, 5.5))
        t_e, lo, hi = _envelope(time, x, ENVELOPE_BINS)
        axes[0].fill_between(t_e, lo, hi, lw=0.0, alpha=0.8, label="envelope (min/max)")
        axes[0].set_title(f"{title} {name}: time history ({span:.3g} s)".strip())
        zoom = time >= time[-1] - ZOOM_PERIODS / f0
        axes[1].plot(time[zoom], x[zoom], lw=0.8)
        axes[1].set_title(f"last {ZOOM_PERIODS} periods of the strongest line ({f0:.4g} Hz)", fontsize=9)
    for ax in axes:
        ax.set_xlabel("time [s]")
        ax.set_ylabel(f"{name} [{unit}]")
        ax.grid(True, alpha=0.3)
    if not np.any(x):
        axes[0].text(0.5, 0.5, "identically zero: nothing in the model produces this channel",
                     transform=axes[0].transAxes, ha="center", va="center")
    fig.tight_layout()
    return fig


def spectrum_figure(plt, name: str, result: dict, requirement: Requirement | None = None, title: str = "",
                    f_max: float | None = None, bands=None, namer: Callable[[float], str | None] | None = None,
                    zero: bool = False):
    """The flat-top amplitude spectrum of one channel with its requirement mask and its strongest
    lines labelled (frequency, drive order from ``namer``); ``zero``: the channel is identically
    zero.  The layout is final: save the figure as it is."""
    unit = channel_unit(name, result)
    f_a, a = result["_spectra"][0], result["_spectra"][1]
    f_max = f_max or analysis_f_max(requirement, bands, 2.0 * float(f_a[-1]))
    fig, ax = plt.subplots(figsize=(8, 4.4))
    sel = (f_a > 0) & (f_a <= f_max)
    if zero:
        ax.text(0.5, 0.5, "identically zero: no spectrum", transform=ax.transAxes, ha="center", va="center")
        ax.set_xscale("log")
    else:
        ax.loglog(f_a[sel], np.maximum(a[sel], 1e-16), lw=0.7, label="flat-top amplitude")
    axis = MASK_AXES.get(name.rsplit(".", 1)[-1])
    if requirement is not None and axis:
        first = True
        for b in requirement.bands:
            if axis in b and b["f_lo"] < f_max:
                ax.hlines(b[axis], max(b["f_lo"], f_a[1]), min(b["f_hi"], f_max), colors="r", lw=1.5,
                          label=f"requirement ({requirement.quantity})" if first else None)
                first = False
    ax.set_xlim(f_a[1], f_max)
    ax.set_xlabel("frequency [Hz]")
    ax.set_ylabel(f"{name} amplitude [{unit}]")
    heading = ax.set_title(f"{title} {name}: FFT line amplitudes (flat-top)".strip(), pad=22)
    ax.grid(True, which="both", alpha=0.3)
    legend = None
    if ax.get_legend_handles_labels()[0]:
        # above the axes, outside the data and the mask
        legend = ax.legend(fontsize=8, loc="lower left", bbox_to_anchor=(0.0, 1.0), ncol=2, frameon=False)
    fit_layout(fig)
    if not zero:
        place_labels(ax, line_labels([ln for ln in result.get("lines", []) if ln["freq_hz"] <= f_max],
                                     namer=namer), obstacles=(legend, heading))
    return fig


def plot_channel(name: str, time: np.ndarray, x: np.ndarray, result: dict, out_dir: Path,
                 requirement: Requirement | None = None, title: str = "", f_max: float | None = None,
                 bands=None, namer: Callable[[float], str | None] | None = None,
                 on_figure: Callable[[Path], None] | None = None) -> list[Path]:
    """Write ``NAME_time.png``, ``NAME_spectrum.png`` and ``NAME_psd.png`` of one load channel.

    Parameters
    ----------
    name : channel (``Tz``, ``Fx``, ...).
    time, x : the analysed window (s; channel unit).
    result : this channel's analysis (``analyze_channel``), with its ``_spectra`` and its ``unit``
        (the declared one, None: not declared; without the key, the load channel's unit of the
        record format).
    out_dir : folder of the PNGs.
    requirement : mask drawn on the spectrum.
    f_max : upper end of the frequency axes (Hz); default: the analysis range
        (:func:`analysis_f_max` of the requirement and ``bands``).
    namer : ``f (Hz) -> drive order name or None`` for the spectrum's line labels
        (:func:`cosim.analysis.drive_orders.order_namer`).
    on_figure : called with each PNG's path once it is written (progress).
    """
    plt = pyplot()
    unit = channel_unit(name, result)
    f_a, a, f_p, p = result["_spectra"]
    fs = 2.0 * float(f_a[-1])
    f_max = f_max or analysis_f_max(requirement, bands, fs)
    zero = not np.any(x)
    files = []

    def save(fig, path: Path, layout: bool = True) -> None:
        files.append(save_figure(plt, fig, path, layout))
        if on_figure is not None:
            on_figure(path)

    save(_time_figure(plt, name, unit, np.asarray(time), np.asarray(x), result, title), out_dir / f"{name}_time.png")
    save(spectrum_figure(plt, name, result, requirement, title, f_max, bands, namer, zero),
         out_dir / f"{name}_spectrum.png", layout=False)

    from cosim.analysis.spectra import cumulative_rms

    fig, ax = plt.subplots(figsize=(8, 4.4))
    sel = (f_p > 0) & (f_p <= f_max)
    ax2 = ax.twinx()
    if zero:
        ax.text(0.5, 0.5, "identically zero: no PSD", transform=ax.transAxes, ha="center", va="center")
        ax.set_xscale("log")
    else:
        ax.loglog(f_p[sel], np.maximum(p[sel], 1e-30), lw=0.7, label="PSD (Welch)")
        ax2.semilogx(f_p[sel], cumulative_rms(f_p, p)[sel], "k--", lw=0.9, label="cumulative RMS")
        ax2.set_ylim(bottom=0.0)  # an rms is never negative
        h1, l1 = ax.get_legend_handles_labels()
        h2, l2 = ax2.get_legend_handles_labels()
        ax.legend(h1 + h2, l1 + l2, fontsize=8, loc="lower left", bbox_to_anchor=(0.0, 1.0), ncol=2,
                  frameon=False)
    ax.set_xlim(f_p[1], f_max)
    ax.set_xlabel("frequency [Hz]")
    ax.set_ylabel(f"PSD [{unit}$^2$/Hz]")
    ax2.set_ylabel(f"cumulative RMS [{unit}]")
    ax.set_title(f"{title} {name}: PSD and cumulative RMS".strip(), pad=22)
    ax.grid(True, which="both", alpha=0.3)
    save(fig, out_dir / f"{name}_psd.png")
    return files
