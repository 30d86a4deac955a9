"""What a prediction writes: ``prediction.json``, ``prediction.md``, ``samples.json`` (docs/prediction.md).

Units: levels, limits and amplitudes in the channel's unit (``N`` for Fx, Fy, Fz; ``N.m`` for Tx, Ty,
Tz), frequencies in Hz, margins in dB (``20 log10(limit / level)``), times in s; every carried value
and factor carries its SI unit (``si_unit``, as the FMU declares it).
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

from cosim.analysis.records import CHANNEL_UNITS
from cosim.analysis.requirements import FLATTOP_HALF_LOBE_BINS
from cosim.doe.outputs import write_json
from cosim.prediction.bands import band_statistics, by_level, line_statistics, percentiles
from cosim.prediction.uncertainty import TRUNCATE

if TYPE_CHECKING:
    from cosim.prediction.run import Prepared

VERDICT_RULE = ("per band, over the completed samples: fail if the 95th percentile of the level is over the limit, "
                "pass if it is at or under the limit and every sample resolved the whole band, not evaluated "
                "otherwise (with the runs' reason) or when no sample completed")
UNITS = {"frequency": "Hz", "level, limit, amplitude, rms": "N (Fx, Fy, Fz) or N.m (Tx, Ty, Tz)", "margin": "dB",
         "time": "s", "carried values and factors": "the si_unit of each entry"}


def build_prediction(prep: Prepared, nominal_run, nominal_spectra: dict | None, samples: list[dict],
                     timing: dict) -> dict:
    """The prediction (``prediction.json``) from the nominal run and the samples."""
    ok = [s for s in samples if s["status"] == "ok"]
    analyses = [s["report"]["analysis"] for s in ok]
    nominal = nominal_run.report.get("analysis", {})
    discrete = [f for f in prep.factors if f.kind == "levels"]
    channels = {}
    for ch, r in nominal.items():
        if ch == "meta":
            continue
        unit = CHANNEL_UNITS.get(ch, "")
        entry = band_statistics(ch, nominal, analyses, unit) if "verdicts" in r else {
            "unit": unit, "bands": [], "status": None, "worst_margin_95_db": None}
        f_min = FLATTOP_HALF_LOBE_BINS * r["frequency_resolution_hz"]
        entry["lines"] = line_statistics(r["lines"], [s["spectra"][ch] for s in ok if s.get("spectra")], unit,
                                         entry["bands"], f_min)
        entry["nominal_status"] = r.get("status")
        entry["rms"] = {"unit": unit, "nominal": r["rms"], **percentiles([a[ch]["rms"] for a in analyses])}
        draws = [prep.draws[s["run_id"]] for s in ok]
        for k, b in enumerate(entry["bands"]):  # the median per alternative of each discrete factor
            levels = [a[ch]["verdicts"][k]["level"] for a in analyses]
            b["median_by_alternative"] = {f.name: by_level(levels, draws, f.name) for f in discrete}
        channels[ch] = entry
    meta = nominal.get("meta", {})
    return {
        "flight": str(prep.flight_path), "flight_scenario": "flight_scenario.toml", "nominal": "nominal",
        "correlations": [{"folder": str(c.folder), "record": c.record} for c in prep.correlations],
        "carried": [c.as_dict() for c in prep.carry.carried],
        "not_carried": [n.as_dict() for n in prep.carry.not_carried],
        "combination": prep.carry.combination,
        "uncertainty": {"design": "Latin hypercube (scipy.stats.qmc.LatinHypercube)", "samples": len(prep.draws),
                        "seed": prep.seed, "normal_truncated_at_sigma": TRUNCATE,
                        "factors": [f.as_dict() for f in prep.factors]},
        "runs": {"samples": len(samples), "ok": len(ok),
                 "failed": [{"run": s["run_id"], "error": s.get("error")} for s in samples if s["status"] != "ok"]},
        "window": {"settle_time_s": meta.get("settle_time_s"), "duration_s": meta.get("duration_s"),
                   "sampling_rate_hz": meta.get("sampling_rate_hz"), "stop_s": prep.scenario.experiment.stop},
        "requirement": meta.get("requirement"),
        "verdict_rule": VERDICT_RULE,
        "channels": channels,
        "wall_time_s": timing,
        "units": UNITS,
    }


def sample_rows(prep: Prepared, samples: list[dict]) -> list[dict]:
    """``samples.json``: each sample's parameters, status and band levels."""
    rows = []
    for s in samples:
        row = {"run": s["run_id"], "status": s["status"], "error": s.get("error"),
               "parameters": prep.draws[s["run_id"]], "wall_time_s": s.get("wall_time_s"), "worker": s.get("worker")}
        ana = (s.get("report") or {}).get("analysis")
        if ana:
            row["channels"] = {ch: {"unit": CHANNEL_UNITS.get(ch, ""), "rms": r["rms"],
                                    "bands": [{"f_lo_hz": v["f_lo"], "f_hi_hz": v["f_hi"], "level": v["level"],
                                               "status": v["status"]} for v in r.get("verdicts", [])]}
                               for ch, r in ana.items() if ch != "meta"}
        rows.append(row)
    return rows


def _g(v, fmt: str = ".3g") -> str:
    return "-" if v is None else format(v, fmt) if isinstance(v, float) else str(v)


def _range(d: dict) -> str:
    return "-" if d.get("p5") is None else f"{d['p5']:.3g} - {d['p95']:.3g}"


def markdown(pred: dict) -> str:
    """``prediction.md``: one page with what was carried, the factors, the bands and the verdicts."""
    records = ", ".join(c["record"] for c in pred["correlations"])
    runs, wall = pred["runs"], pred["wall_time_s"]
    w = pred["window"]
    md = [f"# Flight prediction: {Path(pred['flight']).name} with the hardware of {records}", "",
          f"Nominal run `{pred['nominal']}/` (the flight report, as `cosim run` of `{pred['flight_scenario']}`); "
          f"{runs['ok']} of {runs['samples']} sample runs completed ({pred['uncertainty']['design']}, seed "
          f"{pred['uncertainty']['seed']}); window {_g(w['duration_s'])} s after a settle time of "
          f"{_g(w['settle_time_s'])} s (stop {_g(w['stop_s'])} s). Requirement: {pred['requirement']}. "
          f"Wall time {wall['total_s']:.0f} s ({wall['executor']}).", "",
          "## Carried from the correlation", "", f"Combination of several correlations: {pred['combination']}.", "",
          "| unit.parameter | value | 95 % interval | SI unit | from | flight value before |",
          "|---|---|---|---|---|---|"]
    for c in pred["carried"]:
        iv = f"[{c['interval'][0]:.4g}, {c['interval'][1]:.4g}]" if c["interval"] else "-"
        md.append(f"| `{c['unit']}.{c['parameter']}` | {c['value']:.4g} | {iv} | {c['si_unit']} | "
                  f"{'/'.join(c['labels'])} ({', '.join(c['sources'])}) | {_g(c['flight_before'], '.4g')} |")
    if not pred["carried"]:
        md.append("| nothing: the correlations identified no hardware value | | | | | |")
    md += ["", "## Not carried", ""]
    for n in pred["not_carried"]:
        md.append(f"- {n['item']} = {n['value']!r}: {n['reason']} ({', '.join(n['sources'])})")
    md += ["", "## Uncertain factors", "", "| parameter | kind | centre | sigma | SI unit | source |",
           "|---|---|---|---|---|---|"]
    for f in pred["uncertainty"]["factors"]:
        if f["kind"] == "levels":
            md.append(f"| `{f['parameter']}` | levels | {f['levels']} ({', '.join(f['names'])}) | - | - | "
                      f"{f['source']} |")
        else:
            sig = f"{f['sigma']:.3g}" + (" (of ln)" if f["kind"] == "lognormal" else "")
            md.append(f"| `{f['parameter']}` | {f['kind']} | {f['center']:.4g} | {sig} | {f['si_unit']} | "
                      f"{f['source']} |")
    md += ["", "## Requirement bands at the 95 % level", "", f"Rule: {pred['verdict_rule']}.", ""]
    for ch, e in pred["channels"].items():
        if not e["bands"]:
            continue
        u = e["unit"]
        md += [f"### {ch}: {(e['status'] or 'no verdict').upper()} at 95 %"
               + (f" (worst margin {e['worst_margin_95_db']:.1f} dB)" if e["worst_margin_95_db"] is not None else "")
               + f"; nominal {e['nominal_status']}", "",
               f"| band [Hz] | limit [{u}] | nominal [{u}] | median [{u}] | 5 - 95 % [{u}] | margin at 95 % [dB] "
               f"| verdict at 95 % |", "|---|---|---|---|---|---|---|"]
        for b in e["bands"]:
            why = f" ({b['reason']})" if b["reason"] else ""
            md.append(f"| {b['f_lo_hz']:g} - {b['f_hi_hz']:g} | {b['limit']:.3g} | {_g(b['nominal'])} | "
                      f"{_g(b['median'])} | {_range(b)} | {_g(b['margin_95_db'], '.1f')} | {b['status']}{why} |")
        md.append("")
    md += alternatives_table(pred)
    md += ["## Main lines (median and 5 - 95 % over the samples)", ""]
    for ch, e in pred["channels"].items():
        if not e["lines"]:
            continue
        u = e["unit"]
        md += [f"### {ch}", "", f"| f [Hz] | nominal [{u}] | median [{u}] | 5 - 95 % [{u}] | band limit [{u}] |",
               "|---|---|---|---|---|"]
        md += [f"| {ln['freq_hz']:.4g} | {ln['nominal']:.3g} | {_g(ln['median'])} | {_range(ln)} | "
               f"{_g(ln['band_limit'])} |" for ln in e["lines"]]
        md.append("")
    if runs["failed"]:
        md += ["## Failed sample runs", ""] + [f"- run {f['run']}: {f['error']}" for f in runs["failed"]] + [""]
    figs = pred.get("figures") or []
    if figs:
        md += ["## Figures", ""] + [f"![{p}]({p})" for p in figs] + [""]
    return "\n".join(md)


def alternatives_table(pred: dict, channel: str = "Tz") -> list[str]:
    """Markdown: the median band level of ``channel`` at each alternative of each discrete factor."""
    e = pred["channels"].get(channel)
    if not e or not e["bands"] or not e["bands"][0].get("median_by_alternative"):
        return []
    u = e["unit"]
    md = [f"## {channel}: median band level per friction-law alternative [{u}]", "",
          "| factor = level | " + " | ".join(f"{b['f_lo_hz']:g} - {b['f_hi_hz']:g} Hz" for b in e["bands"]) + " |",
          "|---|" + "---|" * len(e["bands"])]
    for name in e["bands"][0]["median_by_alternative"]:
        for level in e["bands"][0]["median_by_alternative"][name]:
            md.append(f"| `{name}` = {level} | "
                      + " | ".join(_g(b["median_by_alternative"][name].get(level)) for b in e["bands"]) + " |")
    return md + [""]


def write_outputs(pred: dict, prep: Prepared, samples: list[dict], nominal_spectra: dict | None, out: Path,
                  figures: bool = True) -> None:
    """Write the figures, ``prediction.json``, ``prediction.md`` and ``samples.json`` into ``out``."""
    from cosim.prediction.figures import plot_prediction

    pred["figures"] = []
    if figures:
        ok = [s for s in samples if s["status"] == "ok" and s.get("spectra")]
        for ch, e in pred["channels"].items():
            p = plot_prediction(ch, e, [s["spectra"][ch] for s in ok], (nominal_spectra or {}).get(ch), pred, out)
            if p is not None:
                pred["figures"].append(p.name)
    write_json(out / "samples.json", sample_rows(prep, samples))
    write_json(out / "prediction.json", pred)
    (out / "prediction.md").write_text(markdown(pred))
