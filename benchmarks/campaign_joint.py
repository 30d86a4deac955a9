"""Joint campaign benchmark: each campaign of ``campaign_benchmark.py`` correlated jointly, next to its records alone.

    python benchmarks/campaign_joint.py [--only NAME|INDEX ...] [--out DIR] [--workers 2]
        [--alone benchmarks/results/campaign_benchmark_COMMIT.json]
    python benchmarks/campaign_joint.py --table DIR/campaign_joint.json

The campaigns (one emulated hardware, two operating points, 6 s records) are those of
``benchmarks/campaign_benchmark.py`` (same plan, same records byte for byte).  For each one
``cosim correlate A.csv B.csv`` runs once (:func:`cosim.correlation.correlate` with both records:
one model, shared parameters), and the result is scored against the truth as the correlation
benchmark scores a record (found, sized within 25 %, interval covers the truth, false effects, the
fixed tone fitted or listed, how the campaign's missed lines call it), with the errors before and after
on each record.  ``--alone`` reads the leave-one-record-out results of the same campaigns (each record
correlated alone) and prints them beside the joint ones: the issue's test is a campaign that gives the
injected effects within 25 % and nothing else where a record alone may not.

Results: the markdown table on stdout and ``DIR/campaign_joint.json`` (docs/correlation.md, "Joint
correlation of a campaign").
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))
import campaign_benchmark as cb  # noqa: E402
import correlation_benchmark as bench  # noqa: E402


def run_campaign(camp: dict, out: Path, workers: int, fmu_dir: Path | None = None) -> dict:
    """Emulate the campaign's records, correlate them jointly and score the result."""
    from cosim.correlation import Settings, correlate

    cases = camp["records"]
    recs = [bench.emulate_case(c, out, f"c{camp['index']}_rec{c['index']:02d}") for c in cases]
    t0 = time.perf_counter()
    rep = correlate(recs, out / f"c{camp['index']}_joint", settings=Settings(fit_window=0.0, workers=workers),
                    fmu_dir=fmu_dir, figures=False)
    seconds = time.perf_counter() - t0
    scores = [bench.score(c, r) for c, r in zip(cases, rep["per_record"], strict=True)]
    row = {"campaign": camp["name"], "campaign_index": camp["index"], "kind": camp["kind"],
           "records": [cb.op_label(c) for c in cases], "record_index": [c["index"] for c in cases],
           "effects": scores[0]["effects"], "false": scores[0]["false"], "update_checks": scores[0]["update_checks"],
           "effects_added": [{"name": e["name"], "parameters": e["parameters"], "intervals": e["intervals"],
                              "per_record": e["per_record"], "birge_ratio": e["birge_ratio"]}
                             for e in rep["effects_added"]],
           "parameter_updates": [{k: u.get(k) for k in ("parameter", "before", "after", "interval", "per_record")}
                                 for u in rep["parameter_updates"]],
           "lsd_db": [s["lsd_db"] for s in scores], "nrmse": [s["nrmse"] for s in scores],
           "joint": rep["joint"], "missed_lines": rep["missed_lines"], "rejected": rep["rejected"],
           "model_runs": rep["model_runs"], "seconds": seconds}
    if camp["tone_hz"] is not None:
        tones = [next(t for t in s["tones"] if abs(t["freq_hz"] - camp["tone_hz"]) < 1e-9) for s in scores]
        row["tone"] = {"freq_hz": camp["tone_hz"], "fitted": any(t["fitted"] for t in tones),
                       "listed_per_record": [t["unexplained"] for t in tones],
                       "campaign_class": cb.tone_verdict(rep["missed_lines"], camp["tone_hz"])}
    return row


def alone_of(rows_alone: list[dict], camp_name: str) -> list[str]:
    """What each record alone added (the leave-one-record-out rows of that campaign, fit side)."""
    return [f"{r['fit']}: {cb.added_label(r)}" for r in rows_alone if r["campaign"] == camp_name]


def summary(rows: list[dict]) -> dict:
    eff = [r for row in rows for r in row["effects"].values()]
    tones = [row["tone"] for row in rows if "tone" in row]
    return {"campaigns": len(rows), "effects": len(eff), "found": sum(r["found"] for r in eff),
            "sized": sum(bool(r.get("sized")) for r in eff), "covered": sum(bool(r.get("covered")) for r in eff),
            "false_effects": sum(len(row["false"]) for row in rows),
            "clean_with_nothing": sum(1 for row in rows if row["kind"] == "clean" and not row["effects_added"]),
            "clean": sum(1 for row in rows if row["kind"] == "clean"),
            "tones": len(tones), "tone_fitted": sum(t["fitted"] for t in tones),
            "tone_called_fixed": sum(t["campaign_class"] == "fixed" for t in tones),
            "lsd_worse_on": sum(a > b + cb.MIN_GAIN["lsd"] for row in rows for b, a in row["lsd_db"])}


def table(rows: list[dict], rows_alone: list[dict] | None = None) -> str:
    lines = ["| campaign | records | joint: added (fitted / true) | LSD per record (dB) | NRMSE per record | "
             "tone: fitted / called | each record alone |", "|---|---|---|---|---|---|---|"]
    for r in rows:
        tone = r.get("tone")
        tl = f"{'yes' if tone['fitted'] else 'no'} / {tone['campaign_class']}" if tone else ""
        alone = "; ".join(alone_of(rows_alone, r["campaign"])) if rows_alone else ""
        lines.append(f"| {r['campaign']} | {' + '.join(r['records'])} | {cb.added_label(r, coverage=True)} | "
                     + ", ".join(cb._pair(p, ".2f") for p in r["lsd_db"]) + " | "
                     + ", ".join(cb._pair(p, ".3f") for p in r["nrmse"]) + f" | {tl} | {alone} |")
    s = summary(rows)
    lines += ["", f"- injected effects: found {s['found']}/{s['effects']}, sized within 25 % "
              f"{s['sized']}/{s['effects']}, "
              f"interval covers the truth {s['covered']}/{s['effects']}; false effects {s['false_effects']} in "
              f"{s['campaigns']} campaigns; clean campaigns with nothing added {s['clean_with_nothing']}/{s['clean']}",
              f"- fixed tone: fitted in {s['tone_fitted']} of {s['tones']}; called `fixed` in {s['tone_called_fixed']} "
              f"of {s['tones']}; a record's LSD worse than the nominal model's on {s['lsd_worse_on']}"]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--only", nargs="*", help="campaign names or indices to run")
    ap.add_argument("--out", help="folder for the records, reports and campaign_joint.json (default: temp)")
    ap.add_argument("--workers", type=int, default=2, help="worker processes of each joint correlation")
    ap.add_argument("--alone", help="campaign_benchmark.json of the same campaigns (each record alone)")
    ap.add_argument("--table", metavar="JSON", help="an earlier campaign_joint.json: print its table (no runs)")
    args = ap.parse_args(argv)
    rows_alone = json.loads(Path(args.alone).read_text())["rows"] if args.alone else None
    if args.table:
        print(table(json.loads(Path(args.table).read_text())["rows"], rows_alone))
        return 0
    camps = cb.select(cb.plan(), None, args.only)
    out = cb.out_folder(args.out, "campaign_joint_")
    rows: list[dict] = []
    t0 = time.perf_counter()
    for camp in camps:
        r = run_campaign(camp, out, args.workers)
        rows.append(r)
        print(f"{camp['name']:20s} {' + '.join(r['records'])}: {cb.added_label(r, coverage=True)} "
              f"({r['seconds']:.0f} s, {r['model_runs']} runs)", flush=True)
        (out / "campaign_joint.json").write_text(json.dumps(
            {"commit": cb._commit(), "workers": args.workers, "seconds": time.perf_counter() - t0, "campaigns": camps,
             "rows": rows, "summary": summary(rows)}, indent=1, default=float))
    print()
    print(table(rows, rows_alone))
    print(f"\n{len(rows)} campaigns in {time.perf_counter() - t0:.0f} s; results in {out}/campaign_joint.json")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
