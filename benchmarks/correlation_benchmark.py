"""Correlation benchmark: records the model did not make, with its detection and false-discovery rates.

    python benchmarks/correlation_benchmark.py [--quick] [--out DIR] [--only N ...] [--seed N]

Every record comes from the test bench's hardware emulator (:mod:`cosim.testbench.emulator`):
physics independent of the FMUs with other modelling choices (friction law and regularisation,
DAC convention, damping law, integrator and rate, causal or zero-phase anti-alias filter), hardware
off its datasheet by 5-20 % (stiffness, detent, resistance, friction, torque constant), facility
tones at random frequencies that are not drive orders (some within a line-width of one), and clean
records.  Operating points: 8-64 microsteps, 20-120 full steps/s, 0.2-0.5 A, both full-step modes.

For each record the loop runs as ``cosim correlate`` would; the table counts, per injected effect,
found / sized within 25 % / true value inside the 95 % interval / missed, and per record the false
effects added (an effect that was not injected) and the facility tones (listed under
``unexplained`` and never fitted).  Targets (issue: correlation that adds only what is real):
false effect on at most 5 % of records; every injected effect found in at least 90 % of its
records and sized within 25 %; tones unexplained in at least 95 %; intervals cover the truth in at
least 90 %.  Results: ``DIR/benchmark.json`` and the table on stdout (docs/correlation.md).

``--seed`` draws another benchmark of the same design (operating points and kinds; new hardware,
effect sizes, modelling choices, tones and noise): the default seed's 42 records have guided the
loop's development, a new seed's have not (a held-out benchmark).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

OPERATING_POINTS = [  # (mode, microsteps, peak current A, full steps/s)
    ("microstep", 16, 0.4, 50.0),
    ("microstep", 8, 0.3, 80.0),
    ("microstep", 64, 0.2, 20.0),
    ("microstep", 32, 0.5, 120.0),
    ("fullstep_current", 1, 0.4, 40.0),
    ("fullstep_voltage", 1, 0.4, 60.0),
    ("microstep", 4, 0.4, 100.0),
]
# what each record of an operating point holds; the last kind rotates with the operating point
KINDS = ["clean", "tone", "phase_current_offset", "phase_gain_imbalance", "torque_harmonic"]
ROTATING = ["mount_resonance", "detent_torque", "tone_near_order", "kinematic_error", "slip_ring_noise",
            "tone_near_order", "kinematic_error"]
# kinematic errors sit at n f_wg (0.5-1.2 Hz here): their records hold enough wave-generator turns
DURATION = {"kinematic_error": 10.0}
SADE_EFFECTS = {"phase_current_offset", "phase_gain_imbalance"}  # no current loop in the voltage mode
OFF_NOMINAL = ("hd.stiffness", "motor.detent_torque", "motor.resistance", "hd.output_bearing_coulomb",
               "slip_ring.coulomb", "motor.torque_constant")
# main amplitude parameter of each effect (sized within 25 %, interval coverage)
MAIN = {"phase_current_offset": "offset_coil1", "phase_gain_imbalance": "gain_error_coil2",
        "torque_harmonic": "torque_harmonic_4", "kinematic_error": "kinematic_error_2x",
        "mount_resonance": "mount_frequency", "detent_torque": "detent_torque", "slip_ring_noise": "noise_rms"}


def drive_orders(step_rate: float, microsteps: int) -> list[float]:
    f_e = step_rate / 4
    return [n * f_e for n in range(1, 200)] + [microsteps * step_rate]


def random_tone(rng, f_lo: float, f_hi: float, step_rate: float, microsteps: int, near: bool, bin_hz: float):
    orders = drive_orders(step_rate, microsteps)
    amp = float(rng.uniform(6e-4, 3e-3))
    if near:  # within a line-width of the first line of an effect's signature (f_e, 2 f_e, 3 f_e): tracing
        n = int(rng.choice([1, 2, 3]))  # matches it to an effect, the falsification tests must not keep it
        f = n * step_rate / 4 + float(rng.choice([-1, 1])) * float(rng.uniform(0.4, 1.0)) * bin_hz
        return (f, amp, float(rng.uniform(0, 2 * math.pi)))
    while True:
        f = float(rng.uniform(f_lo, f_hi))
        if min(abs(f - o) for o in orders) > 1.0:
            return (f, amp, float(rng.uniform(0, 2 * math.pi)))


def hidden_for(kind: str, rng, ipk: float, step_rate: float) -> tuple[dict, dict]:
    """(hidden effects, facility mount) of a record kind; values the emulator takes."""
    if kind == "phase_current_offset":
        return {"sade.offset_coil1": float(rng.uniform(0.02, 0.04) * ipk * rng.choice([-1, 1]))}, {}
    if kind == "phase_gain_imbalance":
        return {"sade.gain_error_coil2": float(rng.uniform(0.04, 0.08) * rng.choice([-1, 1]))}, {}
    if kind == "torque_harmonic":
        return {"motor.torque_harmonic_4": float(rng.uniform(0.03, 0.06)),
                "motor.torque_harmonic_4_phase": float(rng.uniform(-math.pi, math.pi))}, {}
    if kind == "kinematic_error":
        return {"hd.kinematic_error_2x": float(rng.uniform(1.0e-4, 2.0e-4) * (100.0 / step_rate) ** 0.5),
                "hd.kinematic_error_2x_phase": float(rng.uniform(-math.pi, math.pi))}, {}
    if kind == "detent_torque":
        return {"motor.detent_torque": float(0.01 * rng.choice([0.6, 1.5]))}, {}
    if kind == "slip_ring_noise":
        return {"slip_ring.noise_rms": float(rng.uniform(0.006, 0.012)),
                "slip_ring.noise_bandwidth": float(rng.uniform(60.0, 150.0))}, {}
    if kind == "mount_resonance":
        return {}, {"mount_frequency": float(rng.uniform(140.0, 260.0)),
                    "mount_damping": float(rng.uniform(0.03, 0.08))}
    return {}, {}


LAWS = ["tanh", "linear_saturated", "stribeck_exp", "karnopp"]


def draw_off_nominal(rng, kind: str) -> dict[str, float]:
    """Factors of the hardware off its datasheet (5-20 % either way); a detent record's detent is the
    injected one, not a factor."""
    keys = [k for k in OFF_NOMINAL if k != "motor.detent_torque"] if kind == "detent_torque" else list(OFF_NOMINAL)
    return {k: float(1.0 + rng.choice([-1, 1]) * rng.uniform(0.05, 0.20)) for k in keys}


def draw_choices(rng):
    """The emulator's modelling choices, each drawn where the datasheet leaves room."""
    from cosim.testbench.emulator import ModellingChoices

    # DAC rounding stays "round": truncation or an offset-binary DAC *is* a phase-current offset
    # of LSB/2 (0.24 mA), which a correct loop would find on a "clean" record
    return ModellingChoices(
        friction_law=str(rng.choice(LAWS)), friction_regularisation=float(rng.choice([3e-4, 1e-3, 3e-3])),
        dac_full_scale_convention=str(rng.choice(["2^n-1", "2^n"])),
        damping_law=str(rng.choice(["viscous", "loss_factor"])),
        integrator=str(rng.choice(["rk4", "rk2"])), rate_hz=float(rng.choice([20000.0, 40000.0])),
        pi_form=str(rng.choice(["velocity", "positional"])), stribeck_exponent=float(rng.uniform(1.0, 2.0)),
        anti_alias=str(rng.choice(["causal", "zero_phase"])))


def plan(seed: int = 2026) -> list[dict]:
    rng = np.random.default_rng(seed)
    cases = []
    for i, (mode, mu, ipk, rate) in enumerate(OPERATING_POINTS):
        for kind in KINDS + [ROTATING[i]]:
            if mode == "fullstep_voltage" and kind in SADE_EFFECTS:
                kind = "detent_torque" if kind == "phase_current_offset" else "mount_resonance"
            hidden, mount = hidden_for(kind, rng, ipk, rate)
            off = draw_off_nominal(rng, kind)
            choices = draw_choices(rng)
            duration = DURATION.get(kind, 6.0)
            tones = []
            if kind in ("tone", "tone_near_order"):
                bin_hz = 1.0 / (2 * duration / 3)  # of the fit window (two thirds of the record)
                tones.append(random_tone(rng, 3.0, 480.0, rate, mu, kind == "tone_near_order", bin_hz))
            elif rng.uniform() < 0.3:  # a tone next to a real effect, too
                tones.append(random_tone(rng, 3.0, 480.0, rate, mu, False, 0.25))
            cases.append({"index": len(cases), "kind": kind, "mode": mode, "microsteps": mu, "peak_current": ipk,
                          "step_rate": rate, "hidden": hidden, "mount": mount, "off_nominal": off,
                          "choices": asdict(choices), "tones": tones, "duration": duration,
                          "drive_time": float(rng.uniform(1.0, 2.0)), "seed": int(rng.integers(1 << 30))})
    return cases


def truth(case: dict) -> dict[str, dict]:
    """Injected effect name -> {param: true value}."""
    out: dict[str, dict] = {}
    for key, v in case["hidden"].items():
        name = key.split(".", 1)[1]
        for eff, main in MAIN.items():
            if name == main:
                out[eff] = {name: v}
    if case["mount"]:
        out["mount_resonance"] = {"mount_frequency": case["mount"]["mount_frequency"]}
    return out


NOMINAL = {"motor.detent_torque": 0.01, "hd.stiffness": 1.4e4, "hd.structural_damping": 5.0,
           "motor.torque_constant": 0.6}
UPDATE_KEYS = {"detent_torque": "motor.detent_torque", "stiffness": "hd.stiffness",
               "structural_damping": "hd.structural_damping", "torque_constant": "motor.torque_constant"}


def true_hardware(case: dict, parameter: str) -> float | None:
    """The emulated hardware's value of a parameter the loop may correct (nominal x off-nominal factor)."""
    key = UPDATE_KEYS.get(parameter)
    if key is None:
        return None
    if key in case["hidden"]:
        return case["hidden"][key]
    return NOMINAL[key] * case["off_nominal"].get(key, 1.0)


def emulate_case(case: dict, folder: Path, name: str | None = None) -> Path:
    """Emulate a case's record into ``folder`` (``name``: the file stem, default ``recNN``); returns the CSV.

    The hardware's brush noise is drawn from ``case["seed"]``, the sensor noise from it and the
    facility's seed (``case["facility_seed"]``, default the same seed): records of one hardware share
    the first and differ in the second."""
    from cosim.testbench import Facility, TestPoint
    from cosim.testbench.emulator import ModellingChoices, emulate_record

    point = TestPoint(mode=case["mode"], microsteps=case["microsteps"], peak_current=case["peak_current"],
                      step_rate=case["step_rate"], drive_time=case["drive_time"], duration=case["duration"],
                      description=f"benchmark record {case['index']}")
    fac = Facility(seed=case.get("facility_seed", case["seed"]),
                   **({"mount_frequency": case["mount"]["mount_frequency"],
                       "mount_damping": case["mount"]["mount_damping"]} if case["mount"] else {}))
    return emulate_record(folder / (name or f"rec{case['index']:02d}"), point, hidden=case["hidden"],
                          off_nominal=case["off_nominal"], facility=fac, choices=ModellingChoices(**case["choices"]),
                          tones=tuple(tuple(t) for t in case["tones"]), seed=case["seed"])


def correlate_record(record: Path, out: Path, workers: int, fmu_dir: Path | None = None) -> dict:
    """``cosim correlate RECORD -o OUT`` through the library, as the benchmark runs it (no figures)."""
    from cosim.correlation import Settings, correlate

    return correlate(record, out, settings=Settings(fit_window=0.0, workers=workers), fmu_dir=fmu_dir, figures=False)


def run_case(case: dict, folder: Path, workers: int, fmu_dir: Path | None = None) -> dict:
    t0 = time.perf_counter()
    rec = emulate_case(case, folder)
    t1 = time.perf_counter()
    rep = correlate_record(rec, folder / f"rec{case['index']:02d}_out", workers, fmu_dir)
    return {"report": rep, "emulate_s": t1 - t0, "correlate_s": time.perf_counter() - t1}


def score(case: dict, rep: dict) -> dict:
    true = truth(case)
    added = {e["name"]: e for e in rep["effects_added"]}
    updates = {u["parameter"]: u for u in rep["parameter_updates"]}
    out = {"index": case["index"], "kind": case["kind"], "op": f"{case['mode']} {case['microsteps']} "
           f"{case['peak_current']} A {case['step_rate']:g}/s", "effects": {}, "false": [], "tones": []}
    for eff, params in true.items():
        (pname, tv), = params.items()
        got, iv = None, None
        if eff in added:
            got, iv = added[eff]["parameters"].get(pname), added[eff]["intervals"].get(pname)
        elif pname in updates:
            got, iv = updates[pname]["after"], updates[pname]["interval"]
        r = {"found": got is not None, "true": tv, "fitted": got, "interval": iv}
        if got is not None:
            r["sized"] = abs(abs(got) - abs(tv)) <= 0.25 * abs(tv) and (got * tv >= 0 or eff in MAIN and
                                                                          "phase" in pname)
            r["covered"] = iv is not None and iv[0] <= got and min(iv) <= tv <= max(iv)
        out["effects"][eff] = r
    out["false"] = [n for n in added if n not in true]
    out["updates"] = [u["parameter"] for u in rep["parameter_updates"]]
    out["update_checks"] = []
    for u in rep["parameter_updates"]:
        tv = true_hardware(case, u["parameter"])
        if tv is None or u["parameter"] in {p for d in true.values() for p in d}:
            continue
        iv = u["interval"]
        out["update_checks"].append({"parameter": u["parameter"], "true": tv, "before": u["before"],
                                     "after": u["after"], "closer": abs(u["after"] - tv) < abs(u["before"] - tv),
                                     "covered": iv is not None and min(iv) <= tv <= max(iv)})
    for f, amp, _ in case["tones"]:
        fitted = any(abs(f - s) < 0.5 for e in rep["effects_added"] for s in e["signature_hz"])
        listed = any(u["freq_hz"] is not None and abs(u["freq_hz"] - f) < 0.5 and u["kind"] != "broadband"
                     for u in rep["unexplained"])
        out["tones"].append({"freq_hz": f, "amplitude": amp, "fitted": fitted, "unexplained": listed})
    eb, ea = rep["error_before"]["Tz"], rep["error_after"]["Tz"]
    out["lsd_db"] = [eb["log_spectral_distance_db"], ea["log_spectral_distance_db"]]
    out["nrmse"] = [eb["nrmse"], ea["nrmse"]]
    out["model_runs"] = rep["model_runs"]
    return out


def table(scores: list[dict]) -> str:
    lines = ["| effect | records | found | sized within 25 % | interval covers truth | missed |",
             "|---|---|---|---|---|---|"]
    effects = sorted({e for s in scores for e in s["effects"]})
    tot = {"n": 0, "found": 0, "sized": 0, "covered": 0}
    for eff in effects:
        rs = [s["effects"][eff] for s in scores if eff in s["effects"]]
        n, found = len(rs), sum(r["found"] for r in rs)
        sized, covered = sum(r.get("sized", False) for r in rs), sum(r.get("covered", False) for r in rs)
        tot["n"] += n
        tot["found"] += found
        tot["sized"] += sized
        tot["covered"] += covered
        lines.append(f"| {eff} | {n} | {found} | {sized} | {covered} | {n - found} |")
    lines.append(f"| **all** | {tot['n']} | {tot['found']} ({100 * tot['found'] / max(tot['n'], 1):.0f} %) | "
                 f"{tot['sized']} ({100 * tot['sized'] / max(tot['n'], 1):.0f} %) | {tot['covered']} "
                 f"({100 * tot['covered'] / max(tot['found'], 1):.0f} % of found) | {tot['n'] - tot['found']} |")
    nrec = len(scores)
    false = [s for s in scores if s["false"]]
    tones = [t for s in scores for t in s["tones"]]
    ok_tones = sum(t["unexplained"] and not t["fitted"] for t in tones)
    clean = [s for s in scores if s["kind"] in ("clean", "tone", "tone_near_order")]
    ups = [c for s in scores for c in s["update_checks"]]
    finals = [c for s in scores for c in {c["parameter"]: c for c in s["update_checks"]}.values()]
    lines += ["", f"- records: {nrec} over {len({s['op'] for s in scores})} operating points",
              f"- records with a false effect added: {len(false)} ({100 * len(false) / max(nrec, 1):.1f} %, target "
              "<= 5 %): " + (", ".join(f"#{s['index']} {s['kind']} -> {'+'.join(s['false'])}" for s in false)
                             or "none"),
              f"- clean records (with or without a tone) with nothing added: "
              f"{sum(not s['false'] for s in clean)} of {len(clean)}",
              f"- facility tones listed unexplained and never fitted: {ok_tones} of {len(tones)} "
              f"({100 * ok_tones / max(len(tones), 1):.0f} %, target >= 95 %)",
              "- parameter updates made: " + (", ".join(f"#{s['index']} {'+'.join(s['updates'])}" for s in scores
                                                          if s["updates"]) or "none"),
              f"- parameter updates that moved toward the hardware's true value: {sum(c['closer'] for c in ups)} of "
              f"{len(ups)}; true value inside the interval: {sum(c['covered'] for c in ups)} of {len(ups)}; false "
              f"(moved away from the true value, which its interval misses): "
              f"{sum(not c['closer'] and not c['covered'] for c in ups)}",
              f"- the values the correlated model carries (the last update of each parameter: a joint refit "
              f"supersedes the identification's): toward the true value {sum(c['closer'] for c in finals)} of "
              f"{len(finals)}, covered {sum(c['covered'] for c in finals)}, false "
              f"{sum(not c['closer'] and not c['covered'] for c in finals)}",
              "- parameter updates by parameter (after / true): " + (", ".join(
                  f"#{s['index']} {c['parameter']} {c['after'] / c['true']:.3g}x "
                  f"(before {c['before'] / c['true']:.3g}x)"
                  for s in scores for c in s["update_checks"]) or "none"),
              f"- median log-spectral distance before -> after: {np.median([s['lsd_db'][0] for s in scores]):.2f} -> "
              f"{np.median([s['lsd_db'][1] for s in scores]):.2f} dB; records where it got worse: "
              f"{sum(s['lsd_db'][1] > s['lsd_db'][0] + 0.25 for s in scores)}"]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="one record of each kind (7 records)")
    ap.add_argument("--only", type=int, nargs="*", help="record indices to run")
    ap.add_argument("--out", help="folder for the records, reports and benchmark.json (default: a temp folder)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--update", help="an earlier benchmark.json: run only --only records again, keep the others' "
                    "scores, print the whole table (the plan is deterministic)")
    ap.add_argument("--seed", type=int, default=2026, help="seed of the plan (default 2026, the development set; "
                    "another seed draws a held-out benchmark of the same design)")
    args = ap.parse_args(argv)
    cases = plan(args.seed)
    if args.quick:
        seen, sub = set(), []
        for c in cases:
            if c["kind"] not in seen:
                seen.add(c["kind"])
                sub.append(c)
        cases = sub[:7]
    if args.only:
        cases = [c for c in cases if c["index"] in set(args.only)]
    out = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="corr_bench_"))
    out.mkdir(parents=True, exist_ok=True)
    scores = []
    if args.update:
        keep = json.loads(Path(args.update).read_text())["scores"]
        redo = {c["index"] for c in cases}
        scores = [sc for sc in keep if sc["index"] not in redo]
        cases_all = plan(args.seed)
    t0 = time.perf_counter()
    for c in cases:
        r = run_case(c, out, args.workers)
        s = score(c, r["report"])
        s.update(emulate_s=r["emulate_s"], correlate_s=r["correlate_s"])
        scores.append(s)
        print(f"#{c['index']:02d} {c['kind']:22s} {s['op']:32s} added={[e for e in r['report']['effects_added']]!s:.0}"
              f"{[e['label'] for e in r['report']['effects_added']]} updates={s['updates']} false={s['false']} "
              f"tones={[(round(t['freq_hz'], 2), t['unexplained'], t['fitted']) for t in s['tones']]} "
              f"({r['correlate_s']:.0f} s)", flush=True)
        scores.sort(key=lambda sc: sc["index"])
        (out / "benchmark.json").write_text(json.dumps({"cases": cases_all if args.update else cases,
                                                        "scores": scores}, indent=1, default=float))
    print()
    print(table(scores))
    print(f"\n{len(scores)} records in {time.perf_counter() - t0:.0f} s; results in {out}/benchmark.json")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
