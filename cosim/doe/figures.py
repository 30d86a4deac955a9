"""A sweep's figures: spectra overlaid per band (the paper's Figs. 15-18), waterfall, band levels
against each varied parameter (docs/doe.md section 4)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from cosim.doe.outputs import band_label, run_dir
from cosim.doe.plan import DoePlan
from cosim.doe.sensitivity import numeric
from cosim.doe.spec import is_number


def _short(p: str) -> str:
    return p.split(".", 1)[-1]


def _run_label(plan: DoePlan, params: dict, run_id: int) -> str:
    parts = [f"{_short(p)}={params[p]:.4g}" if is_number(params.get(p)) else f"{_short(p)}={params.get(p)}"
             for p in plan.varying[:3] if p in params]
    return f"{run_id:04d} " + ", ".join(parts)


def write_figures(plan: DoePlan, out: Path, rows: list[dict], channels: list[str], sens: dict) -> list[Path]:
    """Overlay of the runs' spectra per band (paper Figs. 15-18), waterfall, band levels per factor."""
    from cosim.analysis.plots import pyplot
    from cosim.analysis.records import CHANNEL_UNITS
    plt = pyplot()
    bands, requirement, _, _ = plan.settings()
    metric = plan.analysis.get("metric", "peak")
    fig_dir = out / "figures"
    fig_dir.mkdir(exist_ok=True)
    ok = [r for r in rows if r.get("status") == "ok"]
    spectra: dict[str, list] = {}
    for r in ok:
        rid = int(r["run"])
        try:
            with np.load(run_dir(out, rid) / "spectra.npz") as z:
                for key in z.files:
                    if key.endswith("_freq_hz"):
                        ch = key[: -len("_freq_hz")]
                        spectra.setdefault(ch, []).append((rid, z[key], z[f"{ch}_amplitude"]))
        except (OSError, KeyError, ValueError):
            continue
    files = []
    # colour by the top-ranked parameter of the first band of the first channel
    top = None
    for ch_sens in sens.get("channels", {}).values():
        for entry in ch_sens.values():
            if entry["ranking"]:
                top = entry["ranking"][0]["parameter"]
                break
        if top:
            break
    cmap = plt.get_cmap("viridis")
    for ch, items in spectra.items():
        unit = CHANNEL_UNITS.get(ch, "")
        params = {rid: (plan.runs[rid] if rid < len(plan.runs) else {}) for rid, _, _ in items}
        if top and all(is_number(params[rid].get(top)) for rid, _, _ in items):
            vals = np.array([float(params[rid][top]) for rid, _, _ in items])
            lo_v, hi_v = vals.min(), vals.max()
            f_log = plan.spec.factors and any(f.parameter == top and f.log_scale for f in plan.spec.factors)
            use_log = bool(f_log and lo_v > 0)
            if use_log:
                vals, lo_v, hi_v = np.log10(vals), math.log10(lo_v), math.log10(hi_v)
            colours = [cmap(0.9 * (v - lo_v) / (hi_v - lo_v) if hi_v > lo_v else 0.5) for v in vals]
            colour_key = (f"log10 {top}" if use_log else top, lo_v, hi_v)
        else:
            colours = [cmap(0.9 * k / max(1, len(items) - 1)) for k in range(len(items))]
            colour_key = ("run", 0.0, float(max(1, len(items) - 1)))
        legend = len(items) <= 12
        for lo, hi in bands:
            fig, ax = plt.subplots(figsize=(8, 4))
            for (rid, f, a), col in zip(items, colours, strict=True):
                sel = (f >= lo) & (f <= hi) & (f > 0)
                if np.any(sel):
                    ax.semilogy(f[sel], np.maximum(a[sel], 1e-16), lw=0.8, color=col,
                                label=_run_label(plan, params[rid], rid) if legend else None)
            axis = None
            if requirement is not None:
                from cosim.analysis.requirements import MASK_AXES

                axis = MASK_AXES.get(ch)
                for b in requirement.bands:
                    if axis and axis in b and b["f_hi"] > lo and b["f_lo"] < hi:
                        ax.hlines(b[axis], max(lo, b["f_lo"]), min(hi, b["f_hi"]), colors="r", lw=1.5)
            ax.set_xlabel("frequency [Hz]")
            ax.set_ylabel(f"{ch} FFT amplitude [{unit}]")
            ax.set_title(f"{plan.spec.title}: {ch} [{lo:g}:{hi:g}] Hz")
            ax.grid(True, which="both", alpha=0.3)
            if legend:
                ax.legend(fontsize=7)
            else:  # many runs: a colour bar names the colouring parameter
                from matplotlib.cm import ScalarMappable
                from matplotlib.colors import LinearSegmentedColormap, Normalize

                key, k_lo, k_hi = colour_key
                sub = LinearSegmentedColormap.from_list("sub", [cmap(0.0), cmap(0.45), cmap(0.9)])
                fig.colorbar(ScalarMappable(Normalize(k_lo, k_hi if k_hi > k_lo else k_lo + 1), sub), ax=ax,
                             label=key)
            fig.tight_layout()
            path = fig_dir / f"overlay_{ch}_{band_label(lo, hi)}.png"
            fig.savefig(path, dpi=110)
            plt.close(fig)
            files.append(path)
        # waterfall: one row per run (run id order), colour = dB re 1 unit
        f_ref = items[0][1]
        if all(len(f) == len(f_ref) for _, f, _ in items) and len(f_ref) > 2:
            fig, ax = plt.subplots(figsize=(8, max(3.0, 0.25 * len(items) + 1.5)))
            img = np.array([20 * np.log10(np.maximum(a[1:], 1e-16)) for _, _, a in items])
            top_db = float(np.max(img))
            df = f_ref[2] - f_ref[1]
            f_edges = np.concatenate([f_ref[1:] - 0.5 * df, [f_ref[-1] + 0.5 * df]])
            im = ax.pcolormesh(f_edges, np.arange(len(items) + 1) - 0.5, img, cmap="magma", vmin=top_db - 120,
                               vmax=top_db, shading="flat")
            ax.set_yticks(range(len(items)))
            ax.set_yticklabels([_run_label(plan, params[rid], rid) for rid, _, _ in items], fontsize=6)
            ax.set_xscale("log")
            ax.set_xlabel("frequency [Hz]")
            ax.set_title(f"{plan.spec.title}: {ch} spectra (dB re 1 {unit})")
            fig.colorbar(im, ax=ax, label="dB")
            fig.tight_layout()
            path = fig_dir / f"waterfall_{ch}.png"
            fig.savefig(path, dpi=110)
            plt.close(fig)
            files.append(path)
    # band levels against each varied parameter
    chans = channels
    params_num = [p for p in plan.varying if numeric([r.get(p) for r in ok]) is not None][:6]
    for ch in chans:
        if not params_num or not ok:
            break
        fig, axes = plt.subplots(1, len(params_num), figsize=(4 * len(params_num), 3.6), squeeze=False)
        for ax, p in zip(axes[0], params_num, strict=True):
            x = numeric([r.get(p) for r in ok])
            uniq = np.unique(x)
            for k, (lo, hi) in enumerate(bands):
                col = f"{ch}_{band_label(lo, hi)}_{metric}"
                y = numeric([r.get(col) for r in ok])
                if y is None:
                    continue
                y = np.maximum(y, 1e-16)
                colour = f"C{k}"
                if len(uniq) <= 10:  # main effect: geometric mean per level, runs as faint points
                    means = [float(np.exp(np.mean(np.log(y[x == u])))) for u in uniq]
                    ax.semilogy(uniq, means, "o-", color=colour, ms=4, lw=1.0, label=f"[{lo:g}:{hi:g}] Hz")
                    if len(uniq) < len(x):
                        ax.semilogy(x, y, ".", color=colour, alpha=0.3, ms=4)
                else:
                    ax.semilogy(x, y, "o", color=colour, ms=3, label=f"[{lo:g}:{hi:g}] Hz")
            f = next((f for f in plan.spec.factors if f.parameter == p), None)
            if f is not None and f.log_scale and np.all(x > 0):
                pow2 = all(float(np.log2(v)).is_integer() for v in uniq)
                ax.set_xscale("log", base=2 if pow2 else 10)
                from matplotlib.ticker import NullFormatter

                ax.xaxis.set_minor_formatter(NullFormatter())
            ax.set_xlabel(p)
            ax.set_ylabel(f"{ch} band {metric} [{CHANNEL_UNITS.get(ch, '')}]")
            ax.grid(True, which="both", alpha=0.3)
        axes[0][0].legend(fontsize=7)
        fig.suptitle(f"{plan.spec.title}: {ch} band levels")
        fig.tight_layout()
        path = fig_dir / f"effects_{ch}.png"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        files.append(path)
    return files
