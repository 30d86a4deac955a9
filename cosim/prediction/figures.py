"""The prediction figure of a channel: flight spectrum median, 5-95 % band, nominal, requirement mask."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from cosim.analysis.requirements import FLATTOP_HALF_LOBE_BINS
from cosim.prediction.bands import spectrum_envelope

VERDICT_TEXT = {"pass": "pass", "fail": "FAIL", "not evaluated": "not eval."}


def plot_prediction(channel: str, entry: dict, spectra: list, nominal, pred: dict, out: Path) -> Path | None:
    """``out/prediction_CH.png``: per frequency bin, the median and the 5-95 % range of the samples'
    flat-top amplitude, the nominal run's spectrum, the requirement mask with the verdict at 95 % of
    each band, and the frequencies the window does not resolve (shaded).  None for a channel without
    a mask or without signal (identically zero)."""
    env = spectrum_envelope(spectra)
    if env is None or not entry["bands"] or not np.any(env[1][2] > 0):
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    f, (p5, med, p95) = env
    unit = entry["unit"]
    sel = f > 0
    fig, ax = plt.subplots(figsize=(10, 5.5))
    ax.fill_between(f[sel], p5[sel] + 1e-16, p95[sel] + 1e-16, color="tab:blue", alpha=0.3, lw=0,
                    label=f"5 - 95 % over {len(spectra)} samples")
    ax.loglog(f[sel], med[sel] + 1e-16, color="tab:blue", lw=0.8, label="median")
    if nominal is not None:
        fn, an = nominal
        s = np.asarray(fn) > 0
        ax.loglog(np.asarray(fn)[s], np.asarray(an)[s] + 1e-16, color="k", lw=0.5, alpha=0.6, label="nominal")
    f_res = FLATTOP_HALF_LOBE_BINS * float(f[1] - f[0])  # lowest line the window resolves
    first, first_p95 = True, True
    for b in entry["bands"]:
        lo, hi = max(b["f_lo_hz"], f[sel][0]), b["f_hi_hz"]
        ax.plot([lo, hi], [b["limit"], b["limit"]], color="tab:red", lw=2, label="requirement" if first else None)
        first = False
        ax.annotate(VERDICT_TEXT.get(b["status"], b["status"]), (np.sqrt(lo * hi), b["limit"]), fontsize=8,
                    ha="center", va="bottom", textcoords="offset points", xytext=(0, 3), color="tab:red")
        if b["p95"] is not None:
            ax.plot([lo, hi], [b["p95"], b["p95"]], color="tab:orange", lw=1, ls="--",
                    label="95th percentile of the band level" if first_p95 else None)
            first_p95 = False
    if f_res > f[sel][0]:
        ax.axvspan(f[sel][0], f_res, color="0.85", zorder=0,
                   label=f"not resolved by the {pred['window']['duration_s']:.3g} s window")
    ax.set_xlim(f[sel][0], f[-1])
    ax.set_xlabel("frequency [Hz]")
    ax.set_ylabel(f"{channel} flat-top amplitude [{unit}]")
    records = ", ".join(c["record"] for c in pred["correlations"])
    ax.set_title(f"{Path(pred['flight']).stem} with the hardware of {records}: {channel}, "
                 f"{(entry['status'] or 'no verdict').upper()} at 95 %", fontsize=10)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8, loc="lower left")
    fig.tight_layout()
    path = out / f"prediction_{channel}.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
