"""What a test campaign's joint correlation reports (``correlation_report.json`` / ``.md``).

The shared parameters (``effects_added``, ``parameter_updates``: the keys of a single record's report,
read by ``cosim predict``) with their intervals and each record's own estimate, the errors before and
after per record and jointly (the mean over the records, as ``cosim validate``), the lines the final
model misses followed across the records (fixed tone or drive order,
:func:`cosim.correlation.validate.campaign_lines`), and per record the full report of a single
correlation (``records``; its ``unexplained`` says what stays unexplained at that operating point).
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

from cosim.correlation.outputs import _iv, _open_sign, _u
from cosim.correlation.report import build
from cosim.correlation.validate import campaign_lines, joint

if TYPE_CHECKING:
    from cosim.correlation.campaign import Campaign


def build_campaign(camp: Campaign) -> dict:
    """The campaign's report (module docstring)."""
    per = [build(m) for m in camp.members]
    names = [m.name for m in camp.members]
    by_label = {a.proposal.effect.label(): a for a in camp.accepted}
    effects = []
    for e in per[0]["effects_added"]:
        a = by_label[e["label"]]
        mine = [_effect(p, e["label"]) for p in per]
        e = {**e, **{k: {n: x[k] for n, x in zip(names, mine, strict=True)}
                     for k in ("signature_hz", "explained_fraction", "held_out_fraction")},
             "per_record": a.fit.data.get("per_record", {}), "birge_ratio": a.fit.data.get("birge_ratio", 1.0)}
        effects.append(e)
    updates = []
    for u in per[0]["parameter_updates"]:
        if u["label"] in by_label:  # a correction an effect made (the detent): each record's own value of it
            extra = {"per_record": {r: vals.get(u["parameter"]) for r, vals in
                                    by_label[u["label"]].fit.data.get("per_record", {}).items()}}
        else:
            extra = {}
        u = {**u, **extra}
        u.pop("evidence_hz", None)
        updates.append(u)
    pairs = [{"record": r["record"], "before": r["error_before"], "after": r["error_after"]} for r in per]
    missed = campaign_lines([{"record": m.name, "residual_lines": m.residual_lines(m.final, part="full"),
                              "f_e_hz": m.drive.f_e, "line_tolerance_hz": m.s.line_tol_bins * m.win["full"].bin_hz}
                             for m in camp.members])
    return {
        "record": " + ".join(names),
        "records": names,
        "operating_point": per[0]["operating_point"],
        "operating_points": {n: p["operating_point"] for n, p in zip(names, per, strict=True)},
        "effects_added": effects,
        "parameter_updates": updates,
        "errors": {r["record"]: {"before": r["error_before"], "after": r["error_after"]} for r in per},
        "joint": joint(pairs),
        "missed_lines": missed,
        "fixed_tones": [x for x in missed if x["kind"] == "fixed"],
        "rejected": camp.rejected,
        "contradictions": camp.contradictions,
        "notes": list(dict.fromkeys(f"{m.name}: {n}" for m in camp.members for n in m.notes)),
        "log": camp.log,
        "model_runs": camp.runs,
        "simulated_s": sum(m.runner.simulated_s for m in camp.members),
        "per_record": per,
        "units": per[0]["units"],
    }


def _effect(rep: dict, label: str) -> dict:
    return next(x for x in rep["effects_added"] if x["label"] == label)


def campaign_markdown(rep: dict, path: Path) -> None:
    """``correlation_report.md`` of a campaign; each record's own report is in ``records/STEM/``."""
    names = rep["records"]
    md = [f"# Joint correlation of a test campaign: {len(names)} records of one hardware", "",
          "One model explains every record: the hardware's parameters and the effects' sizes are shared; "
          "operating point, drive time and alignment are each record's. Each record's full report (lines, "
          "what stays unexplained there) is in `records/<record>/correlation_report.md`.", "",
          "## Records", "", "| record | operating point | log-spectral distance before -> after [dB] | "
          "NRMSE before -> after [1] |", "|---|---|---|---|"]
    for n in names:
        op = rep["operating_points"][n]
        ch = next(iter(rep["errors"][n]["before"]))
        b, a = rep["errors"][n]["before"][ch], rep["errors"][n]["after"][ch]
        md.append(f"| {n} | {op['mode']}, {op['microsteps']} microsteps, {op['peak_current']} A, {op['step_rate']} "
                  f"full steps/s | {b['log_spectral_distance_db']:.2f} -> {a['log_spectral_distance_db']:.2f} | "
                  f"{b['nrmse']:.3f} -> {a['nrmse']:.3f} |")
    for ch, j in rep["joint"].items():
        md.append(f"| **joint** ({ch}, mean of {j['records']}) | | {j['log_spectral_distance_db_before']:.2f} -> "
                  f"{j['log_spectral_distance_db_after']:.2f} (better on "
                  f"{j['log_spectral_distance_db_improved_on']}) | "
                  f"{j['nrmse_before']:.3f} -> {j['nrmse_after']:.3f} (better on {j['nrmse_improved_on']}) |")
    md += ["", "## Effects added, shared (value [95 % interval]; each record's own fit at the round's hardware)", ""]
    for e in rep["effects_added"]:
        own = "; ".join(f"{r}: " + ", ".join(f"{k} = {v:.4g}" for k, v in vals.items())
                        for r, vals in e["per_record"].items())
        md.append(f"- **{e['label']}** in `{e['unit']}`: "
                  + ", ".join(f"{k} = {v:.4g}{_u(e.get('parameter_units', {}).get(k))}{_iv(e['intervals'].get(k))}"
                              for k, v in e["parameters"].items())
                  + f" (dBIC {e['delta_bic']:+.1f} on the joint evidence; Birge ratio {e['birge_ratio']:.2f}). "
                  f"Each record's own fit: {own}." + _open_sign(e).replace("this record shows", "the records show"))
    if not rep["effects_added"]:
        md.append("- none: no candidate paid for its parameters on the joint evidence and passed every test on "
                  "every record.")
    md += ["", "## Parameters corrected, shared (value [95 % interval])", ""]
    for u in rep["parameter_updates"]:
        own = ", ".join(f"{r}: {v:.4g}" for r, v in u.get("per_record", {}).items() if v is not None)
        md.append(f"- `{u['unit']}.{u['parameter']}`: {u['before']:.4g} -> {u['after']:.4g}"
                  f"{_u(u.get('parameter_unit'))}{_iv(u['interval'])} ({u['reason']})"
                  + (f"; each record's own fit: {own}" if own else ""))
    if not rep["parameter_updates"]:
        md.append("- none")
    md += ["", "## Lines the correlated model misses, across the records", "",
           "A line at one frequency in records of different electrical frequencies is a **fixed** tone (facility "
           "or structure: never fitted as an effect of the drive); one at one multiple of each record's electrical "
           "frequency is a drive **order** no candidate explains.", ""]
    for x in rep["missed_lines"]:
        md.append(f"- {x['kind']}: " + ", ".join(f"{f:.3f} Hz ({o:.3f} f_e) in {r}" for f, o, r in
                                                 zip(x["freq_hz"], x["order_of_f_e"], x["records"], strict=True)))
    if not rep["missed_lines"]:
        md.append("- none above the detection threshold")
    if rep["contradictions"]:
        md += ["", "## Records that disagree", ""] + [f"- {c['note']}" for c in rep["contradictions"]]
    md += ["", "## Candidates rejected", ""]
    md += [f"- {r['label']}: {r['reason']}" for r in rep["rejected"]] or ["- none"]
    if rep["notes"]:
        md += ["", "## Notes", ""] + [f"- {n}" for n in rep["notes"]]
    md += ["", f"Model runs: {rep['model_runs']} ({rep['simulated_s']:.0f} s simulated).", ""]
    Path(path).write_text("\n".join(md))
