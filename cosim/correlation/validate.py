"""Cross-validation (``cosim validate MODEL.toml RECORD.csv ... -o DIR``): the errors of a given model
on records it was not fitted on, next to the nominal model's, without refitting anything.

Each record is compared at its own operating point (its sidecar's, which replaces the one the model
was correlated at) over its whole length, with the facility delay aligned once on the nominal model
and kept for the model under test (so the model cannot gain by a better alignment).  The errors are
those of ``cosim correlate``'s report (``cosim.correlation.report.errors``: log-spectral distance,
NRMSE, per-band rms error, the strongest lines), per record and jointly (the mean over the records
and the share of records the model improves).
"""

from __future__ import annotations

from pathlib import Path

from cosim.analysis import json_out


def validate(model: str | Path, records: list[str | Path], out_dir: str | Path, *, fmu_dir: str | Path | None = None,
             baseline: str | Path | None = None, workers: int = 2, scheduler: str | None = None,
             echo=None) -> dict:
    """Evaluate ``model`` on every record; write ``validation_report.json`` and ``.md`` in ``out_dir``.

    Parameters
    ----------
    model : a scenario (``correlated_scenario.toml`` of a correlation, or any scenario of the
        record's configuration).
    records : record CSVs with their sidecars.
    baseline : the scenario to compare with (None: the nominal model of each record's configuration).
    echo : callable(str) told of each record as it is done.

    Returns
    -------
    dict
        The report: ``records`` (per record ``before`` and ``after`` errors per channel), ``joint``.
    """
    from cosim.analysis.records import read_record
    from cosim.correlation import evaluate_scenario
    from cosim.errors import InputError

    model = Path(model)
    if not model.is_file():
        raise InputError("model scenario not found", file=str(model))
    for r in records:  # every record readable before any model run
        read_record(r, require_sidecar=True)
    out = Path(out_dir)
    per: list[dict] = []
    for r in records:
        ev = evaluate_scenario(r, model, fmu_dir=fmu_dir, baseline=baseline, workers=workers, scheduler=scheduler)
        per.append(ev)
        if echo is not None:
            ch = next(iter(ev["after"]))
            echo(f"{ev['record']} {ch}: log-spectral distance {ev['before'][ch]['log_spectral_distance_db']:.2f} -> "
                 f"{ev['after'][ch]['log_spectral_distance_db']:.2f} dB, NRMSE {ev['before'][ch]['nrmse']:.3f} -> "
                 f"{ev['after'][ch]['nrmse']:.3f}")
    report = {"model": str(model), "baseline": str(baseline) if baseline else "nominal model of each record",
              "records": per, "joint": joint(per), "missed_lines": campaign_lines(per)}
    out.mkdir(parents=True, exist_ok=True)
    (out / "validation_report.json").write_text(json_out.dumps(report, indent=2))
    (out / "validation_report.md").write_text(markdown(report))
    return report


def joint(per: list[dict]) -> dict:
    """Mean errors over the records per channel, and how many records the model improves."""
    out: dict = {}
    channels = sorted({ch for ev in per for ch in ev["after"]})
    for ch in channels:
        evs = [ev for ev in per if ch in ev["after"] and ch in ev["before"]]
        if not evs:
            continue
        entry = {"records": len(evs)}
        for key in ("log_spectral_distance_db", "nrmse"):
            b = [ev["before"][ch][key] for ev in evs]
            a = [ev["after"][ch][key] for ev in evs]
            entry[f"{key}_before"] = sum(b) / len(b)
            entry[f"{key}_after"] = sum(a) / len(a)
            entry[f"{key}_improved_on"] = sum(1 for x, y in zip(b, a, strict=True) if y < x)
        out[ch] = entry
    return out


def campaign_lines(per: list[dict]) -> list[dict]:
    """The lines the model misses, followed across the records (a test campaign at several operating
    points of one hardware).

    A line the model misses in several records at the same frequency while their electrical
    frequencies differ is a **fixed** tone (the facility or a structure: nothing of the drive); one
    at the same multiple of each record's electrical frequency is an **order** (an effect of the
    drive the model lacks).  Records that share their electrical frequency cannot tell the two
    apart (``undetermined``); a line seen in one record only is ``single record``.  Two lines match
    within the larger of the records' line tolerances (flat-top main lobe).
    """
    seen: list[tuple[int, dict]] = [(i, ln) for i, ev in enumerate(per) for ln in ev.get("residual_lines", [])]
    used: set[tuple[int, int]] = set()
    out = []
    for a, (i, ln) in enumerate(seen):
        if (i, a) in used:
            continue
        fe_i, tol_i = per[i]["f_e_hz"], per[i]["line_tolerance_hz"]
        fixed, order = [(i, a, ln)], [(i, a, ln)]
        for b, (j, other) in enumerate(seen):
            if j == i or b == a or (j, b) in used:
                continue
            tol = max(tol_i, per[j]["line_tolerance_hz"])
            if abs(other["freq_hz"] - ln["freq_hz"]) <= tol and all(k != j for k, _, _ in fixed):
                fixed.append((j, b, other))
            ratio = per[j]["f_e_hz"] / fe_i
            if abs(other["freq_hz"] - ln["freq_hz"] * ratio) <= tol and all(k != j for k, _, _ in order):
                order.append((j, b, other))
        if len(fixed) > 1 and _speeds(per, fixed) > 1 and len(fixed) >= len(order):
            # at a common multiple of every record's f_e (192.5 Hz = 22 x 8.75 = 14 x 13.75) the line is a
            # drive order in each record too: it cannot be told from one the model lacks at both orders
            kind, group = ("undetermined (a drive order in every record)" if all(
                _on_order(per[k], x["freq_hz"]) for k, _, x in fixed) else "fixed"), fixed
        elif len(order) > 1 and _speeds(per, order) > 1:
            kind, group = "order", order
        elif len(fixed) > 1:
            kind, group = "undetermined (same electrical frequency)", fixed
        else:
            kind, group = "single record", fixed
        for k, c, _ in group:
            used.add((k, c))
        out.append({"kind": kind, "freq_hz": [float(x["freq_hz"]) for _, _, x in group],
                    "order_of_f_e": [float(x["freq_hz"] / per[k]["f_e_hz"]) for k, _, x in group],
                    "records": [per[k]["record"] for k, _, _ in group],
                    "amplitude": [float(x["amplitude"]) for _, _, x in group]})
    return out


def _on_order(ev: dict, f: float) -> bool:
    """``f`` (Hz) is an integer multiple of the record's electrical frequency, within its line tolerance."""
    n = round(f / ev["f_e_hz"])
    return n >= 1 and abs(f - n * ev["f_e_hz"]) <= ev["line_tolerance_hz"]


def _speeds(per: list[dict], group: list[tuple]) -> int:
    """Distinct electrical frequencies among the records of a group of ``(record, index, line)``."""
    return len({round(per[k]["f_e_hz"], 9) for k, _, _ in group})


def markdown(report: dict) -> str:
    lines = [f"# Validation of `{Path(report['model']).name}`", "",
             f"Compared with: {report['baseline']}. Nothing was refitted: each record at its own operating point.",
             "", "| record | channel | log-spectral distance before -> after (dB) | NRMSE before -> after (1) |",
             "|---|---|---|---|"]
    for ev in report["records"]:
        for ch in ev["after"]:
            b, a = ev["before"][ch], ev["after"][ch]
            lines.append(f"| {ev['record']} | {ch} | {b['log_spectral_distance_db']:.2f} -> "
                         f"{a['log_spectral_distance_db']:.2f} | {b['nrmse']:.3f} -> {a['nrmse']:.3f} |")
    lines += ["", "## Joint (mean over the records)", "",
              "| channel | records | log-spectral distance (dB) | improved on | NRMSE (1) | improved on |",
              "|---|---|---|---|---|---|"]
    for ch, j in report["joint"].items():
        lines.append(f"| {ch} | {j['records']} | {j['log_spectral_distance_db_before']:.2f} -> "
                     f"{j['log_spectral_distance_db_after']:.2f} | {j['log_spectral_distance_db_improved_on']} | "
                     f"{j['nrmse_before']:.3f} -> {j['nrmse_after']:.3f} | {j['nrmse_improved_on']} |")
    missed = report.get("missed_lines") or []
    if missed:
        lines += ["", "## Lines the model misses, across the records", "",
                  "A fixed tone (same frequency at different drive speeds) is the facility or a structure; an "
                  "order (same multiple of f_e) is an effect of the drive the model lacks.", "",
                  "| kind | frequency (Hz) | order of f_e | records | amplitude (N.m) |", "|---|---|---|---|---|"]
        for m in missed:
            lines.append(f"| {m['kind']} | {', '.join(f'{f:.3f}' for f in m['freq_hz'])} | "
                         f"{', '.join(f'{o:.2f}' for o in m['order_of_f_e'])} | {', '.join(m['records'])} | "
                         f"{', '.join(f'{a:.3g}' for a in m['amplitude'])} |")
    lines += ["", "## Lines of each record (primary channel)", ""]
    for ev in report["records"]:
        ch = next(iter(ev["after"]))
        rows = ev["after"][ch].get("lines") or []
        before = {round(x["freq_hz"], 6): x for x in ev["before"][ch].get("lines") or []}
        if not rows:
            continue
        lines += [f"### {ev['record']}", "",
                  "| line (Hz) | order | measured (N.m) | nominal error (%) | model error (%) |",
                  "|---|---|---|---|---|"]
        for x in rows:
            b = before.get(round(x["freq_hz"], 6), {})
            lines.append(f"| {x['freq_hz']:.3f} | {x['order'] or 'fixed'} | {x['measured']:.3g} | "
                         f"{_pct(b.get('error_pct'))} | {_pct(x['error_pct'])} |")
        lines.append("")
    return "\n".join(lines) + "\n"


def _pct(v: float | None) -> str:
    return f"{v:+.1f}" if v is not None else "n/a"
