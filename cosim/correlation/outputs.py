"""Files a correlation writes: the markdown summary, the correlated scenario, the figures."""

from __future__ import annotations

import os
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from cosim.analysis.records import CHANNEL_UNITS
from cosim.analysis.spectra import amplitude_spectrum
from cosim.model.scenario import Scenario
from cosim.model.toml_write import toml_value

if TYPE_CHECKING:
    from cosim.correlation.loop import Correlator


def write_scenario(sc: Scenario, params: dict[str, object], path: Path, title: str) -> Path:
    """Write ``sc`` with parameter overrides ``{"unit.param": v}`` as a runnable TOML file."""
    path = Path(path)
    base = path.parent
    exp = sc.experiment
    lines = [f"# {title}", f"title = {toml_value(title)}", "", "[experiment]"]
    values = {k: getattr(exp, k) for k in ("start", "stop", "step", "algorithm", "extrapolation")}
    if exp.order:
        values["order"] = exp.order
    merged = {n: dict(u.parameters) for n, u in sc.units.items()}
    for key, v in params.items():
        unit, name = key.split(".", 1)
        if unit == "experiment":
            values[name] = v
        else:
            merged[unit][name] = v
    lines += [f"{k} = {toml_value(v)}" for k, v in values.items()]
    for n, u in sc.units.items():
        lines += ["", f"[units.{n}]", f"fmu = {toml_value(os.path.relpath(u.fmu, base))}"]
        if merged[n]:
            lines.append(f"[units.{n}.parameters]")
            for k, v in merged[n].items():
                lines.append(f"{k} = {toml_value(v)}")
    for c in sc.connections:
        lines += ["", "[[connections]]", f"from = \"{c.src_unit}.{c.src_var}\"", f"to = \"{c.dst_unit}.{c.dst_var}\""]
        if c.factor != 1.0:
            lines.append(f"factor = {toml_value(c.factor)}")
        if c.offset != 0.0:
            lines.append(f"offset = {toml_value(c.offset)}")
    if sc.record:
        lines += ["", "[record]", f"variables = {toml_value(sc.record)}", f"decimation = {sc.decimation}"]
    if sc.analysis:
        lines += ["", "[analysis]"]
        for k, v in sc.analysis.items():
            if k == "requirement":
                v = os.path.relpath(sc.path.parent / v, base)
            lines.append(f"{k} = {toml_value(v)}")
    path.write_text("\n".join(lines) + "\n")
    return path


def transfer_text(rep: dict) -> str:
    """The transfer-path error as the fits use it, with what it was measured on: the rms over the strong lines
    the model predicts, clipped to the fits' range (a clipped value is said to be one), or the model-form
    floor assumed when no such line stands 10 times above the floor."""
    eps, meas = rep["transfer_path_error"], rep.get("transfer_path_error_measured")
    n = rep.get("transfer_path_lines", 0)
    if "transfer_path_error_measured" not in rep:  # a report written before these keys
        return f"{100 * eps:.1f} %"
    if meas is None:
        return f"{100 * eps:.1f} % assumed (no strong line that the model predicts too: not measured)"
    text = f"{100 * meas:.1f} % rms of ln(model / record) over {n} line(s)"
    return text if abs(meas - eps) <= 1e-12 * max(eps, 1e-300) else f"{text}, taken as {100 * eps:.1f} % in the fits"


def _iv(iv) -> str:
    return "" if not iv else f" [{iv[0]:.3g}, {iv[1]:.3g}]"


def _open_sign(effect: dict) -> str:
    """A note for the sizes whose interval includes zero: the record shows the effect's lines, not the sign
    of each size (a line on the output-body resonance, where the hardware's stiffness turns its phase)."""
    open_ = [k for k, iv in effect.get("intervals", {}).items()
             if iv and iv[0] < 0 < iv[1] and not k.endswith("_phase")]
    if not open_:
        return ""
    return (f" The interval of {', '.join(open_)} includes zero: this record shows the effect's lines but does "
            "not tell that size from zero nor its sign; a record at another operating point may (`cosim validate`).")


def _u(unit: str | None) -> str:
    """`` unit`` after a value (nothing for a value without a declared unit or of unit 1)."""
    return f" {unit}" if unit and unit != "1" else ""


def write_markdown(rep: dict, path: Path) -> None:
    """One-page summary of a correlation report (values with their 95 % intervals)."""
    ch = next(iter(rep["error_before"]))
    eb, ea = rep["error_before"][ch], rep["error_after"][ch]
    op = rep["operating_point"]
    unit = eb.get("unit") or CHANNEL_UNITS.get(ch, "unit not declared")
    det = rep["detection"]
    md = [f"# Correlation of {rep['record']}", "",
          f"Operating point: {op['mode']}, {op['microsteps']} microsteps, {op['peak_current']} A, "
          f"{op['step_rate']} full steps/s, {op['temperature']} degC"
          + (f", load inertia {op['dummy_inertia']:.4g} kg m^2" if op.get("dummy_inertia") is not None else "")
          + ". Drive frequencies: "
          + ", ".join(f"{k} = {v:.4g} Hz" for k, v in rep["drive_frequencies_hz"].items()) + ".",
          f"Noise floor (median flat-top amplitude, {ch}): {rep['noise_floor'][ch]:.3g} {unit}. "
          f"Detection: lines {det['threshold_db_over_median_floor']:.1f} dB above the local floor "
          f"(family-wise false alarm {det['false_alarm_probability']:.0%} over {det['bins_tested']} bins), "
          "above the model by 3 noise amplitudes and 25 %.",
          f"Fit window {rep['fit_window_s']:.2f} s, held out {rep['held_out_s']:.2f} s; errors on the whole record. "
          f"Transfer-path error of the model (its strong lines): {transfer_text(rep)}.", "",
          "## Error before and after (whole record)", "",
          "| metric | before | after |", "|---|---|---|",
          f"| log-spectral distance [dB] | {eb['log_spectral_distance_db']:.2f} | "
          f"{ea['log_spectral_distance_db']:.2f} |",
          f"| NRMSE (time domain, aligned) [1] | {eb['nrmse']:.3f} | {ea['nrmse']:.3f} |"]
    for (lo, hi), b, a in zip(eb["bands_hz"], eb["band_rms_error_db"], ea["band_rms_error_db"], strict=True):
        md.append(f"| band rms error [{lo:g}:{hi:g}] Hz [dB] | {b:+.1f} | {a:+.1f} |")
    md += ["", "## Effects added (value [95 % interval])", ""]
    for e in rep["effects_added"]:
        md.append(f"- **{e['label']}** in `{e['unit']}`: "
                  + ", ".join(f"{k} = {v:.4g}{_u(e.get('parameter_units', {}).get(k))}{_iv(e['intervals'].get(k))}"
                              for k, v in e["parameters"].items())
                  + (", " + ", ".join(f"{k} = {v:.4g} (set)" for k, v in e["fixed"].items()) if e["fixed"] else "")
                  + f"; signature {', '.join(f'{x:.4g}' for x in e['signature_hz'])} Hz; explains "
                  f"{100 * e['explained_fraction']:.0f} % of its residual in the fit window, "
                  f"{100 * e['held_out_fraction']:.0f} % held out (dBIC {e['delta_bic']:+.1f})."
                  + _open_sign(e))
    if not rep["effects_added"]:
        md.append("- none: no candidate paid for its parameters and passed every falsification test.")
    md += ["", "## Parameters corrected (value [95 % interval])", ""]
    md += [f"- `{u['unit']}.{u['parameter']}`: {u['before']:.4g} -> {u['after']:.4g}{_u(u.get('parameter_unit'))}"
           f"{_iv(u['interval'])} "
           f"({u['reason']})" for u in rep["parameter_updates"]] or ["- none"]
    md += ["", "## Candidates rejected", ""]
    md += [f"- {r['label']}: {r['reason']}" for r in rep["rejected"]] or ["- none"]
    md += ["", f"## Lines (record vs model, flat-top amplitude of {ch})", "",
           f"| f [Hz] | order | record [{unit}] | model before [{unit}] | model after [{unit}] |",
           "|---|---|---|---|---|"]
    for lb, la in zip(eb["lines"], ea["lines"], strict=True):
        md.append(f"| {lb['freq_hz']:.3f} | {lb['order'] or 'fixed'} | {lb['measured']:.3g} | {lb['model']:.3g} "
                  f"({lb['error_pct']:+.0f} %) | {la['model']:.3g} ({la['error_pct']:+.0f} %) |")
    md += ["", "## Unexplained", ""]
    for u in rep["unexplained"]:
        if u["kind"] == "broadband":
            md.append(f"- broadband {u['band_hz'][0]:.3g}-{u['band_hz'][1]:.3g} Hz, floor up to "
                      f"{u['excess_db']:.1f} dB above the model: {u['note']}")
        else:
            md.append(f"- {u['freq_hz']:.3f} Hz, amplitude {u['amplitude']:.3g} {unit} (model {u['model']:.3g}), "
                      f"{u['kind']}{' (' + u['order'] + ')' if u['order'] else ''}: {u['note']}")
    if not rep["unexplained"]:
        md.append("- nothing above the detection threshold")
    if rep["notes"]:
        md += ["", "## Notes", ""] + [f"- {n}" for n in rep["notes"]]
    md += ["", f"Model runs: {rep['model_runs']} ({rep['simulated_s']:.0f} s simulated); "
           f"alignment delay {1e3 * rep['alignment_delay_s']:.3f} ms.", ""]
    Path(path).write_text("\n".join(md))


def residual_figure(plt, f: np.ndarray, residual: np.ndarray, threshold: np.ndarray, lines: list[dict], channel: str,
                    unit: str):
    """The residual ``|measured - model|`` before correlation with the detection threshold and the
    detected lines (``{freq_hz, amplitude, order}``), each labelled with its frequency and drive order
    in mathtext (``$2f_e$``, ``$f_s$``); labels never overlap (:func:`cosim.analysis.plots.place_labels`)."""
    from cosim.analysis.drive_orders import order_mathtext
    from cosim.analysis.plots import fit_layout, line_labels, place_labels

    fig, ax = plt.subplots(figsize=(9, 4.5))
    ax.loglog(f, residual + 1e-16, lw=0.6, label="|measured - model| (before)")
    ax.loglog(f, threshold, "k--", lw=0.8, label="detection threshold")
    shown = lines[:15]
    if shown:
        ax.plot([r["freq_hz"] for r in shown], [r["amplitude"] for r in shown], "rv", ms=4, ls="none",
                label="detected residual line (label: frequency, drive order)")
    ax.set_xlabel("frequency [Hz]")
    ax.set_ylabel(f"{channel} residual amplitude [{unit}]")
    heading = ax.set_title("Residual lines detected before correlation", pad=22)
    ax.grid(True, which="both", alpha=0.3)
    legend = ax.legend(fontsize=8, loc="lower left", bbox_to_anchor=(0.0, 1.0), ncol=3, frameon=False)
    fit_layout(fig)
    order = {r["freq_hz"]: r.get("order") for r in shown}
    place_labels(ax, line_labels(shown, n=len(shown),
                                 namer=lambda fr: order_mathtext(order[fr]) if order.get(fr) else None),
                 obstacles=(legend, heading))
    return fig


def plot_correlation(cor: Correlator, rep: dict, out: Path) -> list[Path]:
    from cosim.analysis.plots import pyplot, save_figure

    plt = pyplot()
    meas = cor.meas_full
    ch = cor.primary
    unit = cor.rec.unit_of(ch) or "unit not declared"
    f, a = amplitude_spectrum(meas[ch], cor.fs)
    _, b = amplitude_spectrum(cor.baseline.model[ch], cor.fs)
    _, c = amplitude_spectrum(cor.final.model[ch], cor.fs)
    sel = (f > 0) & (f <= 0.5 * cor.fs)
    files = []
    fig, axes = plt.subplots(2, 1, figsize=(9, 7), sharex=True)
    for ax, m, title in ((axes[0], b, "before"), (axes[1], c, "after")):
        ax.loglog(f[sel], a[sel] + 1e-16, lw=0.6, label="measured")
        ax.loglog(f[sel], m[sel] + 1e-16, lw=0.6, label=f"model {title}", alpha=0.8)
        ax.set_ylabel(f"{ch} amplitude [{unit}]")
        ax.set_title(f"{rep['record']}: flat-top spectra, model {title} correlation")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
    axes[1].set_xlabel("frequency [Hz]")
    files.append(save_figure(plt, fig, out / "spectra_before_after.png"))

    thr = 10 ** (rep["detection"]["threshold_db_over_median_floor"] / 20)
    fig = residual_figure(plt, f[sel], np.abs(a - b)[sel], cor.win["full"].fl[sel] * thr,
                          rep["detection"]["initial_residual_lines"], ch, unit)
    files.append(save_figure(plt, fig, out / "residual_lines.png", layout=False))
    return files
