"""Figures of a micro-vibration analysis (matplotlib, PNG, Agg backend).

Time history, flat-top amplitude spectrum with the requirement mask (paper Figs. 9, 13),
PSD with cumulative RMS.  Log scales where engineers read them.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from cosim.analysis.records import CHANNEL_UNITS
from cosim.analysis.spectra import MASK_AXES, Requirement


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_channel(name: str, time: np.ndarray, x: np.ndarray, result: dict, out_dir: Path,
                 requirement: Requirement | None = None, title: str = "") -> list[Path]:
    plt = _plt()
    unit = CHANNEL_UNITS.get(name.rsplit(".", 1)[-1], "")
    f_a, a, f_p, p = result["_spectra"]
    files = []
    fig, ax = plt.subplots(figsize=(8, 3.5))
    ax.plot(time, x, lw=0.6)
    ax.set_xlabel("time [s]")
    ax.set_ylabel(f"{name} [{unit}]")
    ax.set_title(f"{title} {name}: time history".strip())
    ax.grid(True, alpha=0.3)
    fig.tight_layout()
    path = out_dir / f"{name}_time.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    files.append(path)

    fig, ax = plt.subplots(figsize=(8, 4))
    sel = f_a > 0
    ax.loglog(f_a[sel], np.maximum(a[sel], 1e-16), lw=0.7, label="flat-top amplitude")
    axis = MASK_AXES.get(name.rsplit(".", 1)[-1])
    if requirement is not None and axis:
        first = True
        for b in requirement.bands:
            if axis in b:
                ax.hlines(b[axis], max(b["f_lo"], f_a[1]), b["f_hi"], colors="r", lw=1.5,
                          label=f"requirement ({requirement.quantity})" if first else None)
                first = False
    for ln in result.get("lines", [])[:8]:
        ax.annotate(f"{ln['freq_hz']:.3g} Hz", (ln["freq_hz"], ln["amplitude"]), fontsize=7,
                    textcoords="offset points", xytext=(3, 3))
    ax.set_xlabel("frequency [Hz]")
    ax.set_ylabel(f"{name} amplitude [{unit}]")
    ax.set_title(f"{title} {name}: FFT line amplitudes (flat-top)".strip())
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    path = out_dir / f"{name}_spectrum.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    files.append(path)

    from cosim.analysis.spectra import cumulative_rms

    fig, ax = plt.subplots(figsize=(8, 4))
    sel = f_p > 0
    ax.loglog(f_p[sel], np.maximum(p[sel], 1e-30), lw=0.7, label="PSD (Welch)")
    ax.set_xlabel("frequency [Hz]")
    ax.set_ylabel(f"PSD [{unit}$^2$/Hz]")
    ax2 = ax.twinx()
    ax2.semilogx(f_p[sel], cumulative_rms(f_p, p)[sel], "k--", lw=0.9, label="cumulative RMS")
    ax2.set_ylabel(f"cumulative RMS [{unit}]")
    ax.set_title(f"{title} {name}: PSD and cumulative RMS".strip())
    ax.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    path = out_dir / f"{name}_psd.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    files.append(path)
    return files
