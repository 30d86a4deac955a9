"""A sweep's figures: spectra overlaid per band (the paper's Figs. 15-18), waterfall, band levels
against each varied parameter (docs/doe.md section 4).

Every axis carries its unit (the parameters' units are those their FMUs declare); the figures grow
to hold their tick labels, legends and colour bars (:func:`cosim.analysis.plots.save_figure`).  The
band levels against a parameter are level means joined by lines only for a complete full factorial
(the balanced contrast, :mod:`cosim.doe.sensitivity`); the runs of a Latin hypercube, a Monte Carlo
or an incomplete factorial are scattered points.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from cosim.doe.outputs import band_label, run_dir
from cosim.doe.plan import DoePlan
from cosim.doe.sensitivity import LEVEL_MEANS, numeric
from cosim.doe.spec import is_number


def parameter_unit(plan: DoePlan, parameter: str) -> str:
    """The unit the FMU declares for ``unit.parameter`` (``"1"`` when it declares none)."""
    from cosim.errors import InputError
    from cosim.fmi.description import read_description

    unit, name = parameter.split(".", 1)
    spec = plan.scenario.units.get(unit)
    if spec is None:
        return "1"
    try:
        desc = read_description(spec.fmu)
    except InputError:
        return "1"
    var = next((v for v in desc.md.modelVariables if v.name == name), None)
    return (var.unit if var is not None and var.unit else None) or "1"


def short_names(parameters: list[str]) -> dict[str, str]:
    """``unit.name`` -> ``name``, or the full name where two units' parameters share a name."""
    short = {p: p.split(".", 1)[-1] for p in parameters}
    counts: dict[str, int] = {}
    for s in short.values():
        counts[s] = counts.get(s, 0) + 1
    return {p: s if counts[s] == 1 else p for p, s in short.items()}


def _run_label(plan: DoePlan, params: dict, run_id: int, names: dict[str, str]) -> str:
    parts = [f"{names.get(p, p)}={params[p]:.4g}" if is_number(params.get(p)) else f"{names.get(p, p)}={params.get(p)}"
             for p in plan.varying[:3] if p in params]
    return f"{run_id:04d} " + ", ".join(parts)


def _save(plt, fig, path: Path) -> Path:
    from cosim.analysis.plots import save_figure

    return save_figure(plt, fig, path)


def waterfall_figure(plt, title: str, channel: str, unit: str, items: list, labels: list[str]):
    """Every run's spectrum as one row (``items``: ``(run, f Hz, amplitude)``, one frequency grid),
    colour = dB re 1 ``unit``; ``labels`` name the rows (run and parameters)."""
    f_ref = items[0][1]
    fig, ax = plt.subplots(figsize=(8, max(3.0, 0.25 * len(items) + 1.5)))
    img = np.array([20 * np.log10(np.maximum(a[1:], 1e-16)) for _, _, a in items])
    top_db = float(np.max(img))
    df = f_ref[2] - f_ref[1]
    f_edges = np.concatenate([f_ref[1:] - 0.5 * df, [f_ref[-1] + 0.5 * df]])
    im = ax.pcolormesh(f_edges, np.arange(len(items) + 1) - 0.5, img, cmap="magma", vmin=top_db - 120,
                       vmax=top_db, shading="flat")
    ax.set_yticks(range(len(items)))
    ax.set_yticklabels(labels, fontsize=6)
    ax.set_xscale("log")
    ax.set_xlabel("frequency [Hz]")
    ax.set_ylabel("run (id, parameters)")
    ax.set_title(f"{title}: {channel} spectra")
    fig.colorbar(im, ax=ax, label=f"{channel} FFT amplitude [dB re 1 {unit}]")
    return fig


def _spectra(out: Path, ok: list[dict]) -> dict[str, list]:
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
    return spectra


def _top_parameter(sens: dict) -> str | None:
    """The top-ranked parameter of the first band of the first channel (it colours the overlays)."""
    for ch_sens in sens.get("channels", {}).values():
        for entry in ch_sens.values():
            if entry["ranking"]:
                return entry["ranking"][0]["parameter"]
    return None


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
    spectra = _spectra(out, ok)
    names = short_names(list(plan.varying))
    units = {p: parameter_unit(plan, p) for p in plan.varying}
    files = []
    top = _top_parameter(sens)
    cmap = plt.get_cmap("viridis")
    for ch, items in spectra.items():
        unit = CHANNEL_UNITS.get(ch, "")
        params = {rid: (plan.runs[rid] if rid < len(plan.runs) else {}) for rid, _, _ in items}
        labels = [_run_label(plan, params[rid], rid, names) for rid, _, _ in items]
        if top and all(is_number(params[rid].get(top)) for rid, _, _ in items):
            vals = np.array([float(params[rid][top]) for rid, _, _ in items])
            lo_v, hi_v = vals.min(), vals.max()
            f_log = plan.spec.factors and any(f.parameter == top and f.log_scale for f in plan.spec.factors)
            use_log = bool(f_log and lo_v > 0)
            if use_log:
                vals, lo_v, hi_v = np.log10(vals), math.log10(lo_v), math.log10(hi_v)
            colours = [cmap(0.9 * (v - lo_v) / (hi_v - lo_v) if hi_v > lo_v else 0.5) for v in vals]
            key = f"log10({top} / 1 {units[top]})" if use_log else f"{top} [{units[top]}]"
            colour_key = (key, lo_v, hi_v)
        else:
            colours = [cmap(0.9 * k / max(1, len(items) - 1)) for k in range(len(items))]
            colour_key = ("run", 0.0, float(max(1, len(items) - 1)))
        legend = len(items) <= 12
        for lo, hi in bands:
            fig, ax = plt.subplots(figsize=(12 if legend else 8, 4))  # a legend goes beside the axes
            for (_, f, a), col, label in zip(items, colours, labels, strict=True):
                sel = (f >= lo) & (f <= hi) & (f > 0)
                if np.any(sel):
                    ax.semilogy(f[sel], np.maximum(a[sel], 1e-16), lw=0.8, color=col, label=label if legend else None)
            if requirement is not None:
                from cosim.analysis.requirements import MASK_AXES

                axis = MASK_AXES.get(ch)
                first = True
                for b in requirement.bands:
                    if axis and axis in b and b["f_hi"] > lo and b["f_lo"] < hi:
                        ax.hlines(b[axis], max(lo, b["f_lo"]), min(hi, b["f_hi"]), colors="r", lw=1.5,
                                  label=f"requirement ({requirement.quantity})" if first and legend else None)
                        first = False
            ax.set_xlabel("frequency [Hz]")
            ax.set_ylabel(f"{ch} FFT amplitude [{unit}]")
            ax.set_title(f"{plan.spec.title}: {ch} [{lo:g}:{hi:g}] Hz")
            ax.grid(True, which="both", alpha=0.3)
            if legend:  # beside the axes: the spectra stay visible
                ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0), frameon=False)
            else:  # many runs: a colour bar names the colouring parameter
                from matplotlib.cm import ScalarMappable
                from matplotlib.colors import LinearSegmentedColormap, Normalize

                key, k_lo, k_hi = colour_key
                sub = LinearSegmentedColormap.from_list("sub", [cmap(0.0), cmap(0.45), cmap(0.9)])
                fig.colorbar(ScalarMappable(Normalize(k_lo, k_hi if k_hi > k_lo else k_lo + 1), sub), ax=ax,
                             label=key)
            files.append(_save(plt, fig, fig_dir / f"overlay_{ch}_{band_label(lo, hi)}.png"))
        f_ref = items[0][1]
        if all(len(f) == len(f_ref) for _, f, _ in items) and len(f_ref) > 2:
            fig = waterfall_figure(plt, plan.spec.title, ch, unit, items, labels)
            files.append(_save(plt, fig, fig_dir / f"waterfall_{ch}.png"))
    files += _effects_figures(plt, plan, fig_dir, ok, channels, bands, metric, units,
                              sens.get("main_effects") == LEVEL_MEANS)
    return files


def _effects_figures(plt, plan: DoePlan, fig_dir: Path, ok: list[dict], channels: list[str], bands, metric: str,
                     units: dict[str, str], grid: bool) -> list[Path]:
    files = []
    for ch in channels:
        fig = effects_figure(plt, plan, ok, ch, bands, metric, units, grid)
        if fig is None:
            break
        files.append(_save(plt, fig, fig_dir / f"effects_{ch}.png"))
    return files


def effects_figure(plt, plan: DoePlan, ok: list[dict], channel: str, bands, metric: str, units: dict[str, str],
                   grid: bool):
    """Band level of ``channel`` against each numeric varied parameter (at most six), units on both
    axes: level means joined by lines for a complete full factorial (``grid``) with the runs as faint
    points, else every run as a point.  None when no parameter is numeric or no run succeeded."""
    from matplotlib.ticker import NullFormatter

    from cosim.analysis.records import CHANNEL_UNITS

    params_num = [p for p in plan.varying if numeric([r.get(p) for r in ok]) is not None][:6]
    if not params_num or not ok:
        return None
    fig, axes = plt.subplots(1, len(params_num), figsize=(4 * len(params_num), 3.6), squeeze=False)
    for ax, p in zip(axes[0], params_num, strict=True):
        x = numeric([r.get(p) for r in ok])
        uniq = np.unique(x)
        for k, (lo, hi) in enumerate(bands):
            y = numeric([r.get(f"{channel}_{band_label(lo, hi)}_{metric}") for r in ok])
            if y is None:
                continue
            y = np.maximum(y, 1e-16)
            colour = f"C{k}"
            if grid and len(uniq) <= 10:  # main effect: geometric mean per level, runs as faint points
                means = [float(np.exp(np.mean(np.log(y[x == u])))) for u in uniq]
                ax.semilogy(uniq, means, "o-", color=colour, ms=4, lw=1.0, label=f"[{lo:g}:{hi:g}] Hz")
                if len(uniq) < len(x):
                    ax.semilogy(x, y, ".", color=colour, alpha=0.3, ms=4)
            else:
                ax.semilogy(x, y, "o", color=colour, ms=4, ls="none", label=f"[{lo:g}:{hi:g}] Hz")
        f = next((f for f in plan.spec.factors if f.parameter == p), None)
        if f is not None and f.log_scale and np.all(x > 0):
            pow2 = all(float(np.log2(v)).is_integer() for v in uniq)
            ax.set_xscale("log", base=2 if pow2 else 10)
            ax.xaxis.set_minor_formatter(NullFormatter())
        ax.set_xlabel(f"{p} [{units.get(p, '1')}]")
        ax.set_ylabel(f"{channel} band {metric} [{CHANNEL_UNITS.get(channel, '')}]")
        ax.grid(True, which="both", alpha=0.3)
    axes[0][0].legend(fontsize=7)
    how = "level means (complete full factorial)" if grid else "one point per run"
    fig.suptitle(f"{plan.spec.title}: {channel} band levels, {how}")
    return fig
