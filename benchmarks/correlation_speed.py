"""What a correlation costs, in model runs: ``cosim correlate`` on a 30 s test-bench record next to
one ``cosim run`` of the same breadboard for the record's length plus its drive time, in one run.

    python benchmarks/correlation_speed.py [--duration 30] [--workers 2] [--before] [--repeat N] [--out DIR]
                                           [--json FILE]
    python benchmarks/correlation_speed.py --dask 1 2 4 [--duration 10]

The record comes from the test bench's hardware emulator (``cosim.testbench.emulate_record``: physics
independent of the FMUs, hardware off its datasheet, a phase-current offset of 3 % of the peak
current, sensor noise at the datasheet floor).  Measured, side by side on the same machine and
load:

- ``run``: ``cosim run scenarios/breadboard.toml`` at the record's operating point for drive time +
  duration, as a user would (a new process: imports, FMU extraction, the run, results, analysis;
  ``--no-figures``), and the model run alone in this process (``cosim.pipeline.simulate``, recording
  Tz only, as the correlation's runs do);
- ``correlate``: the correlation in this process with ``--workers`` local worker processes, with the
  model runs and simulated seconds at the end of each phase (baseline, identification, transfer
  error, each round of candidates, verification; from ``Correlator.progress``).

``--before``: the correlation also without its prefetch (``Settings.prefetch = False``: the
identification's sensitivity runs after the baseline instead of beside it, and the joint refit's
after an accepted candidate's verification run instead of beside it), first, on the same record and
load, with both fits compared.

``--dask N ...``: the same correlation on a fresh ``distributed.LocalCluster`` of N worker processes
(one thread each) per N, through ``Settings.scheduler`` (``cosim correlate --scheduler``), next to
the local pool of ``--workers`` processes, with each report's effects and their values compared
to the local one's (the runs are the same, so the reports must be).

The figure of merit is the ratio: "a correlation costs N model runs of wall time" (issue:
correlation in minutes on a laptop).  Absolute times differ threefold between machines of the same
kind; the ratio, measured in one run, is what to compare (docs/performance.md).
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def make_record(folder: Path, duration: float) -> Path:
    from cosim.testbench import emulate_record
    from cosim.testbench.record_io import Facility, TestPoint

    point = TestPoint(mode="microstep", microsteps=16, peak_current=0.4, step_rate=50.0, drive_time=1.5,
                      duration=duration)
    return emulate_record(folder / "speed_record", point, hidden={"sade.offset_coil1": 0.012},
                          off_nominal={"motor.torque_constant": 0.93, "hd.stiffness": 1.08}, facility=Facility())


def time_cli_run(record: Path, out: Path) -> tuple[float, float]:
    """Wall time (s) of ``cosim run`` of the breadboard at the record's operating point, and its stop (s)."""
    from cosim.analysis.records import read_record
    from cosim.correlation.operating import OperatingPoint, operating_overrides, unit_roles
    from cosim.model.scenario import load_scenario, on_step_grid

    op = OperatingPoint.from_record(read_record(record, require_sidecar=True))
    sc = load_scenario(ROOT / "scenarios" / "breadboard.toml")
    over = operating_overrides(op, unit_roles(sc))
    stop = on_step_grid(0.0, op.drive_time + op.duration, sc.experiment.step)
    cmd = [sys.executable, "-m", "cosim", "run", str(ROOT / "scenarios" / "breadboard.toml"), "-o", str(out),
           "--stop", repr(stop), "--no-progress", "--no-figures"]
    for k, v in over.items():
        cmd += ["--set", f"{k}={v}"]
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, capture_output=True, text=True, cwd=ROOT)
    return time.perf_counter() - t0, stop


def time_model_run(record: Path) -> float:
    """Wall time (s) of the model run alone, in this process, recording Tz (a correlation's run)."""
    from cosim.analysis.records import read_record
    from cosim.correlation.operating import OperatingPoint, operating_overrides, unit_roles
    from cosim.model.scenario import apply_overrides, load_scenario, on_step_grid
    from cosim.pipeline import simulate

    op = OperatingPoint.from_record(read_record(record, require_sidecar=True))
    sc = load_scenario(ROOT / "scenarios" / "breadboard.toml")
    roles = unit_roles(sc)
    apply_overrides(sc, {**operating_overrides(op, roles),
                         "experiment.stop": on_step_grid(0.0, op.drive_time + op.duration, sc.experiment.step)})
    t0 = time.perf_counter()
    res = simulate(sc, record=[f"{roles['loads']}.Tz"], decimation=1, progress=False)
    assert res.completed, res.error
    return time.perf_counter() - t0


def time_correlation(record: Path, workers: int, scheduler: str | None = None, prefetch: bool = True
                     ) -> tuple[float, list[dict], dict]:
    from cosim.analysis.records import read_record
    from cosim.correlation.loop import Correlator, Settings
    from cosim.correlation.report import build

    cor = Correlator(read_record(record, require_sidecar=True),
                     settings=Settings(workers=workers, scheduler=scheduler, prefetch=prefetch))
    phases: list[dict] = []

    def progress(p) -> None:
        phases.append({"phase": p.phase, "runs": p.runs, "elapsed_s": round(p.elapsed_s, 2),
                       "simulated_s": round(cor.runner.simulated_s, 2)})

    cor.progress = progress
    t0 = time.perf_counter()
    try:
        cor.run()
        rep = build(cor)
    finally:
        cor.runner.close()
    wall = time.perf_counter() - t0
    phases.append({"phase": "total (incl. the final full-length runs)", "runs": cor.runner.runs,
                   "elapsed_s": round(wall, 2), "simulated_s": round(cor.runner.simulated_s, 2)})
    return wall, phases, rep


def fitted(rep: dict) -> dict:
    """``{label: {parameter: value}}`` of a report's added effects and parameter updates."""
    out = {e["label"]: e["parameters"] for e in rep.get("effects_added", [])}
    out.update({f"update {u['parameter']}": {u["parameter"]: u["after"]} for u in rep.get("parameter_updates", [])})
    return out


def dask_scaling(record: Path, counts: list[int], workers: int) -> dict:
    """Wall time of the correlation on a LocalCluster of each worker count, next to the local pool."""
    from distributed import LocalCluster

    local_wall, _, local_rep = time_correlation(record, workers)
    rows = [{"executor": f"local pool, {workers} processes", "workers": workers, "start_s": 0.0,
             "correlate_wall_s": round(local_wall, 2), "model_runs": local_rep["model_runs"], "same_report": True}]
    for n in counts:
        t0 = time.perf_counter()
        with LocalCluster(n_workers=n, processes=True, threads_per_worker=1, dashboard_address=None,
                          silence_logs=40) as cluster:
            start = time.perf_counter() - t0
            wall, _, rep = time_correlation(record, n, cluster.scheduler_address)
        rows.append({"executor": f"dask LocalCluster, {n} workers", "workers": n, "start_s": round(start, 2),
                     "correlate_wall_s": round(wall, 2), "model_runs": rep["model_runs"],
                     "same_report": fitted(rep) == fitted(local_rep)})
    return {"record_s": None, "effects": fitted(local_rep), "rows": rows}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=30.0, help="record length (s)")
    ap.add_argument("--workers", type=int, default=2, help="local worker processes of the correlation")
    ap.add_argument("--out", help="folder for the record and the run (default: a temporary folder)")
    ap.add_argument("--json", help="write the measurements here as JSON")
    ap.add_argument("--before", action="store_true",
                    help="also the correlation without its prefetch (Settings.prefetch=False), first")
    ap.add_argument("--repeat", type=int, default=1,
                    help="alternating repetitions of every variant (and of the cosim run); medians reported")
    ap.add_argument("--dask", type=int, nargs="+", metavar="N",
                    help="instead: the correlation on a dask LocalCluster of each N workers, next to the local pool")
    args = ap.parse_args()
    folder = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="corr_speed_"))
    folder.mkdir(parents=True, exist_ok=True)
    record = make_record(folder, args.duration)
    if args.dask:
        out = dask_scaling(record, args.dask, args.workers)
        out["record_s"] = args.duration
        print(f"record {args.duration:g} s; effects found (local pool): {out['effects']}")
        print(f"  {'executor':<34} {'start s':>8} {'correlate s':>12} {'runs':>5}  same report")
        for r in out["rows"]:
            print(f"  {r['executor']:<34} {r['start_s']:>8.1f} {r['correlate_wall_s']:>12.1f} {r['model_runs']:>5}  "
                  f"{r['same_report']}")
        if args.json:
            Path(args.json).write_text(json.dumps(out, indent=2))
        return 0
    variants = (False, True) if args.before else (True,)
    names = {True: "with the prefetch", False: "one phase after the other (no prefetch)"}
    cli_s, model_s, corr_s = [], [], {v: [] for v in variants}
    runs: dict[bool, list] = {v: [] for v in variants}
    stop = 0.0
    for rep_i in range(args.repeat):  # alternating, so that a change of the machine's load hits every variant
        t_cli, stop = time_cli_run(record, folder / "run")
        cli_s.append(t_cli)
        model_s.append(time_model_run(record))
        for prefetch in variants:
            corr, phases, rep = time_correlation(record, args.workers, prefetch=prefetch)
            corr_s[prefetch].append(corr)
            runs[prefetch].append((phases, rep))
            print(f"  [{rep_i + 1}/{args.repeat}] cosim run {t_cli:.1f} s; cosim correlate, {names[prefetch]}: "
                  f"{corr:.1f} s", flush=True)
    run_cli, run_model = statistics.median(cli_s), statistics.median(model_s)
    out = {"record_s": args.duration, "run_stop_s": stop, "workers": args.workers, "repeat": args.repeat,
           "cosim_run_wall_s": round(run_cli, 2), "model_run_wall_s": round(run_model, 2),
           "cosim_run_wall_s_all": [round(x, 2) for x in cli_s], "model_run_wall_s_all": [round(x, 2) for x in model_s],
           "correlations": []}
    print(f"record {args.duration:g} s (+ drive {stop - args.duration:.2f} s); correlation with {args.workers} "
          f"worker(s); medians of {args.repeat} alternating runs")
    print(f"  cosim run (new process, no figures): {run_cli:7.1f} s")
    print(f"  model run alone (in process, Tz):    {run_model:7.1f} s")
    for prefetch in variants:
        corr = statistics.median(corr_s[prefetch])
        walls = corr_s[prefetch]
        phases, rep = runs[prefetch][min(range(len(walls)), key=lambda i: abs(walls[i] - corr))]  # the median run's
        name = names[prefetch]
        out["correlations"].append({
            "variant": name, "prefetch": prefetch, "correlate_wall_s": round(corr, 2),
            "correlate_wall_s_all": [round(x, 2) for x in corr_s[prefetch]],
            "ratio_to_cosim_run": round(corr / run_cli, 2), "ratio_to_model_run": round(corr / run_model, 2),
            "phases": phases, "fitted": fitted(rep),
            "same_fit_every_run": all(fitted(r) == fitted(rep) for _, r in runs[prefetch])})
        print(f"  cosim correlate, {name}: {corr:7.1f} s = {corr / run_cli:.1f} cosim runs "
              f"= {corr / run_model:.1f} model runs")
        print(f"    {'phase':<42} {'runs':>5} {'elapsed s':>10} {'simulated s':>12}")
        for p in phases:
            print(f"    {p['phase']:<42} {p['runs']:>5} {p['elapsed_s']:>10.1f} {p['simulated_s']:>12.1f}")
        print(f"    fitted: {fitted(rep)}")
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
