"""Campaign benchmark: leave-one-record-out on test campaigns of two records of one hardware.

    python benchmarks/campaign_benchmark.py [--quick] [--only NAME|INDEX ...] [--out DIR] [--workers 1]
    python benchmarks/campaign_benchmark.py --table DIR/campaign_benchmark.json

A campaign is one emulated hardware (:mod:`cosim.testbench.emulator`: the same off-nominal factors,
modelling choices, hidden effects and values, and brush-noise seed) recorded at two operating
points of the breadboard that differ in step rate (some in current or micro-step count too), 6 s
records as the correlation benchmark's (benchmarks/correlation_benchmark.py, whose generators this
script imports).  Each record has its own sensor noise and drive time.

With two records, "fit on every record but one" is fitting on the other record (the joint
correlation of both is ``benchmarks/campaign_joint.py``), so for each campaign and each direction
(fit on A, hold out B; fit on B, hold out A) the script

1. correlates the fit record as ``cosim correlate`` does (``cosim.correlation.correlate``);
2. validates the correlated scenario on both records together as ``cosim validate`` does
   (``cosim.correlation.validate.validate``: nothing refitted, each record at its own operating
   point, the nominal model's alignment kept for the model);
3. scores what was added against the truth (the correlation benchmark's ``score``), the errors
   before (nominal) and after (correlated model) on both records, the **carry** = held-out gain /
   fit-record gain of the log-spectral distance (dB) and of the NRMSE, the held-out gain over the
   gain the held-out record's own correlation reached, and for a facility tone at one
   fixed frequency in both records whether it was fitted and how ``validate``'s campaign
   missed-lines classification calls it.

Results: the markdown table on stdout and ``DIR/campaign_benchmark.json`` (docs/correlation.md,
"Leave-one-record-out").
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
import tempfile
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))
import correlation_benchmark as bench  # noqa: E402

# (name, injected effect kind, a fixed facility tone in both records, the two operating points
# (mode, microsteps, peak current A, full steps/s; a rate "k f_res" puts the k-th multiple of f_e
# of the effect's first line on the hardware's output-body resonance)
CAMPAIGNS = [
    ("clean", "clean", False, [("microstep", 16, 0.4, 50.0), ("microstep", 16, 0.4, 80.0)]),
    ("fixed_tone", "clean", True, [("microstep", 16, 0.4, 40.0), ("microstep", 16, 0.4, 70.0)]),
    ("offset", "phase_current_offset", False, [("microstep", 8, 0.3, 80.0), ("microstep", 8, 0.4, 50.0)]),
    ("offset_on_resonance", "phase_current_offset", False,
     [("microstep", 16, 0.4, "f_e on f_res"), ("microstep", 16, 0.4, 60.0)]),
    ("gain_on_resonance", "phase_gain_imbalance", False,
     [("microstep", 16, 0.4, "2 f_e on f_res"), ("microstep", 16, 0.4, 90.0)]),
    ("gain", "phase_gain_imbalance", False, [("microstep", 32, 0.5, 120.0), ("microstep", 16, 0.4, 80.0)]),
    ("harmonic_tone", "torque_harmonic", True, [("microstep", 32, 0.5, 120.0), ("microstep", 8, 0.5, 80.0)]),
    ("harmonic_fullstep", "torque_harmonic", False,
     [("fullstep_current", 1, 0.4, 40.0), ("fullstep_current", 1, 0.4, 60.0)]),
]
QUICK = ("clean", "fixed_tone", "gain_on_resonance")
DURATION = 6.0  # s, as the correlation benchmark's records (kinematic errors, not here, need 10 s)
DUMMY_INERTIA = 0.5  # kg.m^2, the TestPoint default
# a held-out gain is compared with a fit gain only when the fit gained something: below these the
# carry is undefined (0.25 dB is the whole-record tolerance of the loop's falsification)
MIN_GAIN = {"lsd": 0.25, "nrmse": 0.01}
TONE_TOL_HZ = 0.5  # a fitted signature line or a missed line within this of the tone is the tone
ABBREV = {"torque_constant": "Km", "stiffness": "K", "structural_damping": "c", "detent_torque": "detent",
          "phase_current_offset": "offset", "phase_gain_imbalance": "gain", "torque_harmonic": "harmonic",
          "mount_resonance": "mount", "slip_ring_noise": "brush noise", "kinematic_error": "kinematic"}


def output_body_resonance_hz(off_nominal: dict[str, float], dummy_inertia: float = DUMMY_INERTIA) -> float:
    """Hz: the hardware's output-body resonance ``sqrt(K / (J_o + J_load)) / 2 pi`` (the loop's
    ``Correlator.output_body_resonance``), K the emulator's nominal stiffness times its factor."""
    from cosim.testbench.emulator import nominal_parameters

    p = nominal_parameters()
    k = p["hd.stiffness"] * off_nominal.get("hd.stiffness", 1.0)
    return math.sqrt(k / (p["hd.output_inertia"] + dummy_inertia)) / (2 * math.pi)


def resonant_rate(order: int, f_res: float) -> float:
    """Full steps/s whose ``order`` x f_e (f_e = rate / 4) is ``f_res``, on a 0.5 /s grid."""
    return round(2 * 4 * f_res / order) / 2


def fixed_tone(rng, rates: list[tuple[float, int]], f_lo: float = 20.0, f_hi: float = 300.0) -> tuple[float, float]:
    """(Hz, N.m) of a facility tone more than 1 Hz from every drive order of every record."""
    amp = float(rng.uniform(1e-3, 3e-3))
    while True:
        f = float(rng.uniform(f_lo, f_hi))
        if all(min(abs(f - o) for o in bench.drive_orders(r, mu)) > 1.0 for r, mu in rates):
            return f, amp


def plan(seed: int = 2026) -> list[dict]:
    """The campaigns, deterministic: each draws its hardware from its own stream ``[seed, index]``."""
    out = []
    for ci, (name, kind, tone, points) in enumerate(CAMPAIGNS):
        rng = np.random.default_rng([seed, ci])
        off = bench.draw_off_nominal(rng, kind)
        choices = asdict(bench.draw_choices(rng))
        f_res = output_body_resonance_hz(off)
        pts = []
        for mode, mu, ipk, rate in points:
            if isinstance(rate, str):  # "f_e on f_res", "2 f_e on f_res"
                rate = resonant_rate(int(rate.split()[0]) if rate[0].isdigit() else 1, f_res)
            pts.append((mode, mu, ipk, float(rate)))
        hidden, _ = bench.hidden_for(kind, rng, pts[0][2], pts[0][3])  # one value: the hardware's
        seed_hw = int(rng.integers(1 << 30))
        tone_hz, tone_amp = fixed_tone(rng, [(p[3], p[1]) for p in pts]) if tone else (None, None)
        recs = []
        for j, (mode, mu, ipk, rate) in enumerate(pts):
            tones = [(tone_hz, tone_amp, float(rng.uniform(0, 2 * math.pi)))] if tone else []
            recs.append({"index": 2 * ci + j, "kind": kind, "mode": mode, "microsteps": mu, "peak_current": ipk,
                         "step_rate": rate, "hidden": hidden, "mount": {}, "off_nominal": off, "choices": choices,
                         "tones": tones, "duration": DURATION, "drive_time": float(rng.uniform(1.0, 2.0)),
                         "seed": seed_hw, "facility_seed": int(rng.integers(1 << 30))})
        out.append({"index": ci, "name": name, "kind": kind, "tone_hz": tone_hz, "output_body_resonance_hz": f_res,
                    "records": recs})
    return out


def select(camps: list[dict], names: tuple[str, ...] | None, only: list[str] | None) -> list[dict]:
    """The campaigns named in ``names`` (None: all), then those of ``only`` (names or indices; None: all)."""
    if names is not None:
        camps = [c for c in camps if c["name"] in names]
    if only:
        camps = [c for c in camps if c["name"] in only or str(c["index"]) in only]
    return camps


def out_folder(path: str | None, prefix: str) -> Path:
    """The results folder (made if need be); a new temporary one without ``path``."""
    out = Path(path) if path else Path(tempfile.mkdtemp(prefix=prefix))
    out.mkdir(parents=True, exist_ok=True)
    return out


def op_label(case: dict) -> str:
    mode = {"microstep": "", "fullstep_current": "full-step current ", "fullstep_voltage": "full-step voltage "}
    mu = f"{case['microsteps']} us " if case["mode"] == "microstep" else ""
    return f"{mode[case['mode']]}{mu}{case['peak_current']:g} A {case['step_rate']:g}/s"


def gain(pair: list[float]) -> float:
    """before - after: what the model gained (positive: better)."""
    return float(pair[0] - pair[1])


def carry(fit: list[float], held: list[float], min_gain: float) -> float | None:
    """Held-out gain / fit-record gain, for one error's [before, after] on each record; None when the
    fit record gained less than ``min_gain`` (there is nothing to carry)."""
    g = gain(fit)
    if not g >= min_gain:
        return None
    return gain(held) / g


def own_fit_ratios(rows: list[dict]) -> None:
    """Set ``vs_own_fit_lsd`` / ``_nrmse`` of each direction: its held-out gain over the gain the
    held-out record's own correlation reached (the other direction's fit gain; None when that is
    below ``MIN_GAIN`` or not measured).  The carry divides by the *fit* record's gain, so it also
    measures how much more there was to gain on one record than on the other; this ratio does not."""
    own = {(r["campaign"], r["fit_record"]): r for r in rows}
    for r in rows:
        o = own.get((r["campaign"], r["held_record"]))
        for key, ek in (("lsd", "lsd_db"), ("nrmse", "nrmse")):
            r[f"vs_own_fit_{key}"] = carry(o["fit_eval"][ek], r["held_eval"][ek], MIN_GAIN[key]) if o else None


def tone_verdict(missed: list[dict], freq: float | None, tol: float = TONE_TOL_HZ) -> str | None:
    """How ``validate``'s ``missed_lines`` call the tone at ``freq`` ("fixed", "order", "single record",
    ...; "not missed" when no missed line is within ``tol``; None without a tone)."""
    if freq is None:
        return None
    kinds = [m["kind"] for m in missed if any(abs(f - freq) <= tol for f in m["freq_hz"])]
    if not kinds:
        return "not missed"
    return "fixed" if "fixed" in kinds else " + ".join(dict.fromkeys(kinds))


def errors_of(ev_side: dict) -> tuple[float, float]:
    tz = ev_side["Tz"]
    return float(tz["log_spectral_distance_db"]), float(tz["nrmse"])


def direction_row(camp: dict, fit_case: dict, held_case: dict, rep: dict, val: dict) -> dict:
    """Everything one direction measured, from the correlation report ``rep`` of the fit record and
    the validation report ``val`` of the correlated model on [fit record, held-out record]."""
    sc = bench.score(fit_case, rep)
    ev_fit, ev_held = val["records"]
    fit_b, fit_a = errors_of(ev_fit["before"]), errors_of(ev_fit["after"])
    held_b, held_a = errors_of(ev_held["before"]), errors_of(ev_held["after"])
    row = {"campaign": camp["name"], "campaign_index": camp["index"], "kind": camp["kind"],
           "fit": op_label(fit_case), "held_out": op_label(held_case),
           "fit_record": fit_case["index"], "held_record": held_case["index"],
           "effects": sc["effects"], "false": sc["false"], "update_checks": sc["update_checks"],
           "effects_added": [{"name": e["name"], "parameters": e["parameters"], "intervals": e["intervals"]}
                             for e in rep["effects_added"]],
           "parameter_updates": [{k: u.get(k) for k in ("parameter", "before", "after", "interval")}
                                 for u in rep["parameter_updates"]],
           # the correlation's own report (its final model realigned) and the validation's (the
           # nominal's alignment kept on both records: the carry is computed on these, alike on both)
           "fit_correlate": {"lsd_db": sc["lsd_db"], "nrmse": sc["nrmse"]},
           "fit_eval": {"lsd_db": [fit_b[0], fit_a[0]], "nrmse": [fit_b[1], fit_a[1]]},
           "held_eval": {"lsd_db": [held_b[0], held_a[0]], "nrmse": [held_b[1], held_a[1]]},
           "held_band_rms_error_db": {"before": ev_held["before"]["Tz"]["band_rms_error_db"],
                                      "after": ev_held["after"]["Tz"]["band_rms_error_db"],
                                      "bands_hz": ev_held["after"]["Tz"]["bands_hz"]},
           "missed_lines": val["missed_lines"], "model_runs": rep["model_runs"]}
    row["carry_lsd"] = carry(row["fit_eval"]["lsd_db"], row["held_eval"]["lsd_db"], MIN_GAIN["lsd"])
    row["carry_nrmse"] = carry(row["fit_eval"]["nrmse"], row["held_eval"]["nrmse"], MIN_GAIN["nrmse"])
    if camp["tone_hz"] is not None:
        t = next(t for t in sc["tones"] if abs(t["freq_hz"] - camp["tone_hz"]) < 1e-9)
        row["tone"] = {"freq_hz": camp["tone_hz"], "fitted_on_fit_record": t["fitted"],
                       "unexplained_on_fit_record": t["unexplained"],
                       "validate_class": tone_verdict(val["missed_lines"], camp["tone_hz"])}
    return row


def added_label(row: dict, coverage: bool = False) -> str:
    """What the fit added, with fitted / true of each injected effect's main amplitude and of each
    corrected hardware parameter (a negative ratio: the wrong sign); ``coverage``: say when an effect's
    interval misses the truth."""
    parts = []
    for eff, r in row["effects"].items():
        name = ABBREV.get(eff, eff)
        miss = " (not covered)" if coverage and r["found"] and not r.get("covered") else ""
        parts.append(f"{name} {r['fitted'] / r['true']:.2f}x{miss}" if r["found"] and r["true"] else f"{name} missed")
    parts += [f"{ABBREV.get(n, n)} (false)" for n in row["false"]]
    parts += [f"{ABBREV.get(c['parameter'], c['parameter'])} {c['after'] / c['true']:.2f}x "
              f"({c['before'] / c['true']:.2f}x)" for c in row["update_checks"]]
    return "; ".join(parts) or "nothing"


def _pair(p: list[float], fmt: str) -> str:
    return f"{p[0]:{fmt}} -> {p[1]:{fmt}}"


def _num(v: float | None) -> str:
    return "n/a" if v is None else f"{v:.2f}"


def _median(xs: list[float]) -> float | None:
    xs = [x for x in xs if x is not None]
    return float(np.median(xs)) if xs else None


def summary(rows: list[dict]) -> dict:
    """Medians over the directions, pooled carries (sum of held-out gains / sum of fit gains over the
    directions whose carry is defined), and the counts a reader asks first."""
    out: dict = {"directions": len(rows)}
    for key, ek in (("lsd", "lsd_db"), ("nrmse", "nrmse")):
        ok = [r for r in rows if r[f"carry_{key}"] is not None]
        out[f"median_carry_{key}"] = _median([r[f"carry_{key}"] for r in ok])
        g_fit = sum(gain(r["fit_eval"][ek]) for r in ok)
        out[f"pooled_carry_{key}"] = sum(gain(r["held_eval"][ek]) for r in ok) / g_fit if ok and g_fit > 0 else None
        out[f"carry_{key}_defined_on"] = len(ok)
        out[f"median_vs_own_fit_{key}"] = _median([r.get(f"vs_own_fit_{key}") for r in rows])
        for side in ("fit_eval", "held_eval"):
            out[f"median_{side}_{key}"] = [_median([r[side][ek][i] for r in rows]) for i in (0, 1)]
        out[f"held_{key}_worse_on"] = sum(r["held_eval"][ek][1] > r["held_eval"][ek][0] + MIN_GAIN[key]
                                          for r in rows)
    tones = [r["tone"] for r in rows if "tone" in r]
    out["tone_directions"] = len(tones)
    out["tone_fitted"] = sum(t["fitted_on_fit_record"] for t in tones)
    out["tone_called_fixed"] = sum(t["validate_class"] == "fixed" for t in tones)
    out["false_effects"] = sum(len(r["false"]) for r in rows)
    return out


def table(rows: list[dict]) -> str:
    lines = ["| campaign | fit on -> held out | added on the fit record (fitted / true) | LSD fit (dB) | "
             "LSD held out (dB) | carry LSD | NRMSE fit | NRMSE held out | carry NRMSE | held-out gain / own fit's "
             "(LSD, NRMSE) | tone: fitted / validate |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        tone = r.get("tone")
        tl = f"{'yes' if tone['fitted_on_fit_record'] else 'no'} / {tone['validate_class']}" if tone else ""
        lines.append(f"| {r['campaign']} | {r['fit']} -> {r['held_out']} | {added_label(r)} | "
                     f"{_pair(r['fit_eval']['lsd_db'], '.2f')} | {_pair(r['held_eval']['lsd_db'], '.2f')} | "
                     f"{_num(r['carry_lsd'])} | {_pair(r['fit_eval']['nrmse'], '.3f')} | "
                     f"{_pair(r['held_eval']['nrmse'], '.3f')} | {_num(r['carry_nrmse'])} | "
                     f"{_num(r.get('vs_own_fit_lsd'))}, {_num(r.get('vs_own_fit_nrmse'))} | {tl} |")
    s = summary(rows)
    if rows:
        lines.append(f"| **median** ({s['directions']} directions) | | | "
                     f"{_pair(s['median_fit_eval_lsd'], '.2f')} | {_pair(s['median_held_eval_lsd'], '.2f')} | "
                     f"{_num(s['median_carry_lsd'])} | {_pair(s['median_fit_eval_nrmse'], '.3f')} | "
                     f"{_pair(s['median_held_eval_nrmse'], '.3f')} | {_num(s['median_carry_nrmse'])} | "
                     f"{_num(s['median_vs_own_fit_lsd'])}, {_num(s['median_vs_own_fit_nrmse'])} | |")
    lines += ["", f"- carry defined (fit record gained >= {MIN_GAIN['lsd']} dB / {MIN_GAIN['nrmse']} NRMSE) on "
              f"{s.get('carry_lsd_defined_on', 0)} / {s.get('carry_nrmse_defined_on', 0)} of {len(rows)} directions; "
              f"pooled carry (sum of held-out gains / sum of fit gains): LSD {_num(s.get('pooled_carry_lsd'))}, "
              f"NRMSE {_num(s.get('pooled_carry_nrmse'))}",
              f"- held out worse than the nominal model: LSD on {s.get('held_lsd_worse_on', 0)}, NRMSE on "
              f"{s.get('held_nrmse_worse_on', 0)} of {len(rows)} directions; false effects added: "
              f"{s.get('false_effects', 0)}",
              f"- fixed tone: fitted in {s.get('tone_fitted', 0)} of {s.get('tone_directions', 0)} fits; "
              f"called `fixed` by `validate` in {s.get('tone_called_fixed', 0)} of {s.get('tone_directions', 0)}"]
    return "\n".join(lines)


def run_direction(camp: dict, fit_case: dict, held_case: dict, records: dict[int, Path], out: Path,
                  workers: int, fmu_dir: Path | None = None) -> dict:
    from cosim.correlation.validate import validate

    tag = f"c{camp['index']}_fit{fit_case['index']:02d}"
    t0 = time.perf_counter()
    rep = bench.correlate_record(records[fit_case["index"]], out / f"{tag}_correlation", workers, fmu_dir)
    t1 = time.perf_counter()
    val = validate(out / f"{tag}_correlation" / "correlated_scenario.toml",
                   [records[fit_case["index"]], records[held_case["index"]]], out / f"{tag}_validation",
                   fmu_dir=fmu_dir, workers=workers)
    row = direction_row(camp, fit_case, held_case, rep, val)
    row.update(correlate_s=t1 - t0, validate_s=time.perf_counter() - t1)
    return row


def _commit() -> str | None:
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True,
                              check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return None


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help=f"campaigns {', '.join(QUICK)} only")
    ap.add_argument("--only", nargs="*", help="campaign names or indices to run")
    ap.add_argument("--out", help="folder for the records, reports and campaign_benchmark.json (default: temp)")
    ap.add_argument("--workers", type=int, default=1, help="worker processes of each correlation and validation")
    ap.add_argument("--table", metavar="JSON", help="an earlier campaign_benchmark.json: print its table (no runs)")
    args = ap.parse_args(argv)
    if args.table:
        rows = json.loads(Path(args.table).read_text())["rows"]
        own_fit_ratios(rows)
        print(table(rows))
        return 0
    camps = select(plan(), QUICK if args.quick else None, args.only)
    out = out_folder(args.out, "campaign_bench_")
    rows: list[dict] = []
    t0 = time.perf_counter()
    for camp in camps:
        a, b = camp["records"]
        records = {c["index"]: bench.emulate_case(c, out, f"c{camp['index']}_rec{c['index']:02d}") for c in (a, b)}
        for fit, held in ((a, b), (b, a)):
            r = run_direction(camp, fit, held, records, out, args.workers)
            rows.append(r)
            print(f"{camp['name']:20s} fit {r['fit']:28s} -> {r['held_out']:28s} {added_label(r)}; LSD fit "
                  f"{_pair(r['fit_eval']['lsd_db'], '.2f')}, held {_pair(r['held_eval']['lsd_db'], '.2f')} dB, carry "
                  f"{_num(r['carry_lsd'])}; NRMSE carry {_num(r['carry_nrmse'])}"
                  + (f"; tone {r['tone']}" if "tone" in r else "")
                  + f" ({r['correlate_s']:.0f} + {r['validate_s']:.0f} s)", flush=True)
        own_fit_ratios(rows)
        # written after every campaign: a long run leaves what it measured
        (out / "campaign_benchmark.json").write_text(json.dumps(
            {"commit": _commit(), "workers": args.workers, "seconds": time.perf_counter() - t0, "campaigns": camps,
             "rows": rows, "summary": summary(rows)}, indent=1, default=float))
    print()
    print(table(rows))
    print(f"\n{len(rows)} directions of {len(camps)} campaigns in {time.perf_counter() - t0:.0f} s; results in "
          f"{out}/campaign_benchmark.json")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
