"""What a correlation reports: errors before and after, effects with intervals, what stays unexplained.

Errors on the whole record (per channel):

- ``log_spectral_distance_db``: RMS over the Welch bins of the band that carry signal (10x the
  facility floor in record or model) of ``10 log10((P_model + P_facility) / P_record)``;
- ``nrmse``: RMS(model - record) / RMS(record - mean), after alignment;
- ``band_rms_error_db``: ``20 log10`` of the band-RMS ratio for the bands ``bands_hz``;
- ``lines``: the strongest record lines and every line an added effect explains, record vs model.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

from cosim.analysis.spectra import DEFAULT_BANDS, power_spectral_density
from cosim.correlation.rivals import shared_lines
from cosim.correlation.spectral import complex_lines, merge_lines

if TYPE_CHECKING:
    from cosim.correlation.loop import Correlator
    from cosim.correlation.residual import Evaluation


def errors(cor: Correlator, ev: Evaluation, lines: list[float] | None = None) -> dict:
    """Whole-record errors of a full-length evaluation ``ev`` (module docstring)."""
    out = {}
    white = cor.white_psd
    for ch, d in cor.meas_full.items():
        unit = cor.rec.unit_of(ch)  # the record's (CSV header or sidecar), else the measured format's
        m = ev.model[ch]
        fp, pd = power_spectral_density(d, cor.fs, resolution=0.5)
        _, pm = power_spectral_density(m, cor.fs, resolution=0.5)
        band = cor.in_band(fp)
        pm_n = pm + white
        sig = band & (np.maximum(pd, pm_n) > 10 * max(white, 1e-30))
        if sig.sum() < 3:
            sig = band
        lsd = float(np.sqrt(np.mean((10 * np.log10((pm_n[sig] + 1e-30) / (pd[sig] + 1e-30))) ** 2)))
        nrmse = float(np.sqrt(np.mean((m - d) ** 2)) / max(np.sqrt(np.mean((d - d.mean()) ** 2)), 1e-300))
        bands, edges, pwr_d, pwr_m = [], [], [], []
        df = fp[1] - fp[0]
        for lo, hi in DEFAULT_BANDS:
            hi = min(hi, 0.4 * cor.fs)
            sel = (fp >= lo) & (fp < hi)
            rd = math.sqrt(max(pd[sel].sum() * df, 1e-300))
            rm = math.sqrt(max(pm_n[sel].sum() * df, 1e-300))
            bands.append(float(20 * math.log10(rm / rd)))
            edges.append([float(lo), float(hi)])
            pwr_d.append(rd ** 2)
            pwr_m.append(rm ** 2)
        entry = {"unit": unit, "log_spectral_distance_db": lsd, "nrmse": nrmse, "band_rms_error_db": bands,
                 "bands_hz": edges, "band_record_power": pwr_d, "band_model_power": pwr_m,
                 "band_power_unit": f"({unit})^2" if unit else None}
        if ch == cor.primary and lines is not None:
            dl = np.abs(complex_lines(d, cor.fs, lines))
            ml = np.abs(complex_lines(m, cor.fs, lines))
            tol = cor.s.line_tol_bins * cor.fs / len(d)
            entry["lines"] = [{"freq_hz": float(f), "measured": float(a), "model": float(b), "unit": unit,
                               "error_pct": float(100 * (b - a) / a) if a > 0 else None,
                               "order": cor.line_order(f, tol)} for f, a, b in zip(lines, dl, ml, strict=True)]
        out[ch] = entry
    return out


def parameter_unit(cor: Correlator, unit: str, name: str) -> str | None:
    """The unit the FMU of scenario unit ``unit`` declares for its variable ``name`` (None: none)."""
    from cosim.fmi.description import read_description, variable_unit

    spec = cor.scenario.units.get(unit)
    if spec is None:
        return None
    v = next((v for v in read_description(spec.fmu).md.modelVariables if v.name == name), None)
    return variable_unit(v) if v is not None else None


def unexplained(cor: Correlator, after: Evaluation) -> list[dict]:
    """Residual lines of the final model on the whole record, and its floor mismatch (broadband)."""
    rejected = {}
    for r in cor.rejected:
        for f in r["signature_hz"][:1]:
            rejected[round(f, 3)] = r
    out = []
    tol = cor.s.line_tol_bins * cor.win["full"].bin_hz
    for r in cor.residual_lines(after, part="full"):
        kind = "order" if r["order"] else "fixed"
        why = next((v for f, v in rejected.items() if abs(f - r["freq_hz"]) <= max(tol, cor.tol_hz)), None)
        if why is not None:
            note = f"{why['label']} was fitted to it and rejected: {why['reason']}"
        elif kind == "fixed" and r["model"] > 10 * r["floor"]:  # the model makes it too: of the drive
            note = (f"not an order of the electrical frequency, but the model has this line too "
                    f"({100 * r['model'] / r['amplitude']:.0f} % of the record's amplitude): a line of the drive "
                    f"(its step timing or control) that the model sizes differently, not a facility tone")
        elif kind == "fixed":
            note = "not a drive order: no candidate effect explains it (a facility or structural tone?)"
        else:
            note = f"order {r['order']} of the drive: no candidate paid for its parameters"
        out.append({"freq_hz": r["freq_hz"], "amplitude": r["amplitude"], "model": r["model"], "kind": kind,
                    "order": r["order"], "note": note})
    band = cor.floor_excess_band(after, part="full")
    if band is not None:
        r = -cor.broadband_residuals(after, part="full")
        pts = cor.broadband_points()
        sel = (pts >= band[0]) & (pts <= band[1])
        out.append({"freq_hz": float(np.sqrt(band[0] * band[1])), "band_hz": [band[0], band[1]],
                    "amplitude": None, "model": None, "kind": "broadband", "order": None,
                    "excess_db": float(r[sel].max()),
                    "note": "the record's floor stands above the model's (with the facility noise) over this band; "
                            "no parameter correction within its spread or noise effect with a signature of its own "
                            "explains it (model-form mismatch)"})
    return out


def within_bounds(intervals: dict[str, list[float]], bounds: dict[str, tuple[float, float]]
                  ) -> dict[str, list[float]]:
    """Each interval cut to its value's physical range (the effect's bounds, which the fit also obeys): the
    linearised interval knows nothing of the physics, and a size outside its range is not a candidate."""
    out = {}
    for n, (lo, hi) in intervals.items():
        if n in bounds:
            b_lo, b_hi = bounds[n]
            lo, hi = max(lo, b_lo), min(hi, b_hi)
        out[n] = [float(lo), float(hi)]
    return out


def dummy_inertia(cor: Correlator) -> float | None:
    """kg m^2: the load inertia the model ran with (the record's, else the scenario's Harmonic Drive
    ``load_inertia``; None without a Harmonic Drive unit)."""
    if cor.op.dummy_inertia is not None:
        return cor.op.dummy_inertia
    if "hd" not in cor.roles:
        return None
    return float(cor.nominal("hd", "load_inertia"))


RESONANCE_BAND = 0.1  # relative: the output-body resonance moves by ~10 % over the stiffness's +-20 % spread


def resonance_cautions(effects_added: list[dict], f_res: float | None) -> list[str]:
    """Mark each added effect with a signature line within :data:`RESONANCE_BAND` of the output-body
    resonance ``f_res`` (``near_resonance``: the line and the resonance, Hz) and say what that means.

    There the transfer from the effect to Tz changes by a factor of several within the resonance's
    spread (a Q ~ 15 resonance, 10 % off in frequency): the effect's size, and an offset's split
    between the coils, rest on the stiffness and damping the one record identified, and its interval
    holds only the part of that the record shows (docs/correlation.md, benchmark)."""
    out = []
    if not f_res:
        return out
    for e in effects_added:
        near = [f for f in e["signature_hz"] if abs(f - f_res) <= RESONANCE_BAND * f_res]
        if not near:
            continue
        e["near_resonance"] = {"line_hz": near[0], "resonance_hz": f_res}
        out.append(f"{e['label']}: its line at {near[0]:.4g} Hz lies within {100 * RESONANCE_BAND:.0f} % of the "
                   f"output-body resonance ({f_res:.4g} Hz), where the transfer to Tz changes steeply with the "
                   f"stiffness and damping: its size rests on the values this record gives them; a record at "
                   f"another step rate (a joint correlation of both) sizes it away from the resonance")
    return out


def attribution_cautions(effects_added: list[dict], rejected: list[dict], tol_hz: float) -> list[str]:
    """Mark each added effect whose lines another candidate also explained (``alternatives``) and say so.

    An alternative shares a signature line, was tried in the same round or before, and passed the
    verified criterion, the held-out test and the phase-lock test: only a whole-record test (a band's
    level, the NRMSE, the log-spectral distance) turned it down.  That test guards the model, it does
    not attribute lines: with the transfer wrong where the lines are (an output-body resonance), the
    true effect can fail it and another on the same orders pass (docs/correlation.md, held-out
    benchmark, record 16).  So the report says that this record alone does not attribute those lines
    with certainty.  Nothing is decided here."""
    out = []
    for e in effects_added:
        rnd = e.get("round", 0)
        alts = [r for r in rejected if r.get("stage") == "whole_record" and r["label"] != e["label"]
                and (rnd == 0 or r.get("round", 0) <= rnd)
                and shared_lines(r["signature_hz"], e["signature_hz"], tol_hz)]
        if not alts:
            continue
        e["alternatives"] = [{"label": r["label"], "verified_dbic": r.get("verified_dbic"), "reason": r["reason"]}
                             for r in alts]
        said = "; ".join(f"{r['label']} (verified dBIC {r['verified_dbic']:+.1f}; rejected: {r['reason']})"
                         if r.get("verified_dbic") is not None else f"{r['label']} (rejected: {r['reason']})"
                         for r in alts)
        out.append(f"{e['label']}: its lines were also explained by {said}; only a whole-record test turned "
                   f"{'that one' if len(alts) == 1 else 'those'} down, which guards the model and does not attribute "
                   f"lines: this record alone does not tell them apart with certainty; a record at another step rate "
                   f"(a joint correlation of both) does")
    return out


def build(cor: Correlator) -> dict:
    """The report (``correlation_report.json``); runs the final full-length comparison."""
    before, after = cor.baseline, cor.final
    w = cor.win["full"]
    strong = cor.strong_lines("full", count=10)
    explained = [x for a in cor.accepted for x in a.proposal.signature]
    line_set = [float(fr) for fr in merge_lines(strong + explained, cor.s.line_tol_bins * w.bin_hz)]
    effects_added, parameter_updates = [], []
    latest = {}  # hardware identification (cosim.correlation.identify): a later joint refit supersedes
    for ident in cor.identified:
        for role, name in ident.names:
            latest[(role, name)] = ident
    for (role, name), ident in latest.items():
        parameter_updates.append({"unit": cor.roles[role], "parameter": name,
                                  "parameter_unit": parameter_unit(cor, cor.roles[role], name),
                                  "before": ident.before[name],
                                  "after": ident.after[name], "interval": ident.intervals.get(name),
                                  "reason": f"hardware identification: {ident.why[name]}",
                                  "label": "hardware_identification", "delta_bic": ident.delta_bic,
                                  "held_out_fraction": ident.held_fraction,
                                  "evidence_hz": [float(f) for f in ident.lines]})
    for a in cor.accepted:
        eff, fit = a.proposal.effect, a.fit
        unit = cor.roles[eff.role]
        iv = within_bounds(fit.intervals(), eff.bounds(cor))
        if a.proposal.update:
            for name, v in fit.values.items():
                parameter_updates.append({"unit": unit, "parameter": name,
                                          "parameter_unit": parameter_unit(cor, unit, name),
                                          "before": cor.nominal(eff.role, name),
                                          "after": v, "interval": iv.get(name), "reason": eff.description,
                                          "label": eff.label(), "delta_bic": a.delta_bic,
                                          "held_out_fraction": a.held_out_fraction})
        else:
            effects_added.append({"name": eff.name, "label": eff.label(), "unit": unit, "parameters": fit.values,
                                  "parameter_units": {k: parameter_unit(cor, unit, k) for k in fit.values},
                                  "intervals": iv, "signature_hz": [float(x) for x in a.proposal.signature],
                                  "explained_fraction": a.explained_fraction, "held_out_fraction": a.held_out_fraction,
                                  "delta_bic": a.delta_bic, "searched": a.proposal.searched, "round": a.round,
                                  "fixed": {k.split(".", 1)[1]: v for k, v in a.proposal.fixed.items()}})
    notes = list(cor.notes) + resonance_cautions(effects_added, cor.output_body_resonance(after)) + \
        attribution_cautions(effects_added, cor.rejected, cor.tol_hz)
    floor_level = {ch: float(np.median(w.fl[cor.in_band(w.f)])) for ch in cor.meas_full} if cor.primary else {}
    return {
        "record": cor.rec.path.name,
        "operating_point": {**{k: v for k, v in cor.op.as_dict().items()
                               if k in ("mode", "microsteps", "peak_current", "step_rate", "direction", "temperature")},
                            "dummy_inertia": dummy_inertia(cor)},
        "noise_floor": floor_level,
        "error_before": errors(cor, before, line_set),
        "effects_added": effects_added,
        "parameter_updates": parameter_updates,
        "error_after": errors(cor, after, line_set),
        "unexplained": unexplained(cor, after),
        "rejected": cor.rejected,
        "notes": notes,
        "detection": {"false_alarm_probability": cor.s.alpha,
                      "threshold_db_over_median_floor": 20 * math.log10(cor.s_threshold),
                      "bins_tested": int(cor.in_band(cor.win["fit"].f).sum()), "band_hz": [cor.s.f_min, cor.f_hi],
                      "initial_residual_lines": cor.initial_residual or []},
        "drive_frequencies_hz": cor.drive.named(),
        "alignment_delay_s": cor.delay,
        "transfer_path_error": cor.transfer_eps,
        "transfer_path_error_measured": cor.transfer_measured,
        "transfer_path_lines": cor.transfer_lines,
        "model_runs": cor.runner.runs,
        "simulated_s": cor.runner.simulated_s,
        "fit_window_s": cor.fit_n / cor.fs,
        "held_out_s": (len(cor.t_full) - cor.fit_n) / cor.fs,
        "scenario": str(cor.scenario_path),
        "log": cor.log,
        "units": {"frequency": "Hz", "amplitude": "the channel's unit (error_before.CHANNEL.unit)", "nrmse": "1",
                  "log_spectral_distance_db": "dB", "band_rms_error_db": "dB", "alignment_delay_s": "s"},
    }
