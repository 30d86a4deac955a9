"""Command line: ``cosim run | analyze | correlate | validate | predict | doe | inspect | export-ssp |
export-fmu`` (docs/architecture.md section 6): parses the arguments, calls the library and prints; no
library module imports it.  Also installed as ``sada-cosim`` (the Open Simulation Platform's CLI is
named ``cosim`` too; README).

Exit status, with or without ``--debug`` (which adds the Python traceback): 0 done; 1 a run that
failed or stopped early (a unit failure: what was recorded is written; a DoE with a failed run);
2 bad input, one line ``error: ...`` naming the file, line, unit, variable or override; 130 Ctrl-C
(what was recorded is written; docs/reliability.md).
"""

from __future__ import annotations

import argparse
import json
import math
import signal
import sys
import time
import traceback
from pathlib import Path

from cosim.errors import CosimError, InputError, Terminated
from cosim.model.scenario import ALGORITHMS, use_fmu_dir

SET_HELP = ("override UNIT.PARAM, experiment.KEY, analysis.KEY (settle_time, bands, channels, requirement) or "
            "record.KEY (decimation, variables); repeatable; `cosim inspect SCENARIO` lists them")


def _overrides(args, options: tuple[str, ...] = ("stop", "step", "algorithm")) -> tuple[dict, dict]:
    """``--set`` and ``--stop/--step/--algorithm`` as ``(values, given)`` (cosim.model.overrides)."""
    from cosim.model.overrides import parse_set

    values, given = parse_set(args.set)
    for key in options:
        value = getattr(args, key, None)
        if value is not None:
            values[f"experiment.{key}"] = value
            given[f"experiment.{key}"] = f"--{key.replace('_', '-')} {value}"
    return values, given


def _check_output(path: str, kind: str = "folder") -> None:
    """``-o``: refuse before any work a path of the wrong kind (exit status 2)."""
    p = Path(path)
    if kind == "folder" and p.exists() and not p.is_dir():
        raise InputError("the output path exists and is not a folder (-o names a folder)", file=str(p))
    if kind == "file" and p.is_dir():
        raise InputError("the output path is a folder (-o names the file to write)", file=str(p))


def _figure_lines(enabled: bool, t0: float):
    """A callback that prints one line per figure written, with the time since ``t0`` (stderr, only
    on a terminal), or None."""
    if not enabled or not sys.stderr.isatty():
        return None
    import time

    def on_figure(path: Path) -> None:
        print(f"  [{time.perf_counter() - t0:6.1f} s] figure {path.name}", file=sys.stderr, flush=True)

    return on_figure


def cmd_run(args) -> int:
    from cosim.analysis.requirements import verdict_line
    from cosim.interop.ssp import load_any
    from cosim.pipeline import run_to_folder

    t0 = time.perf_counter()
    _check_output(args.output)
    sc = load_any(args.scenario, *_overrides(args, ("stop", "step", "algorithm", "real_time")))
    try:  # an SSP's extraction folder goes on every exit path (cosim/model/workdir.py)
        if args.fmu_dir:
            use_fmu_dir(sc, Path(args.fmu_dir))
        done = run_to_folder(sc, args.output, analysis=not args.no_analysis, figures=not args.no_figures,
                             progress=not args.no_progress and sc.experiment.progress,
                             on_figure=_figure_lines(not args.no_progress, t0))
    finally:
        sc.close()
    result, report, out = done.result, done.report, done.folder
    streamed = result.metadata.get("stream_write_s")
    writing = f" (of which {streamed:.1f} s writing results.csv as it goes)" if streamed else ""
    print(f"{sc.path.name}: {result.steps} steps, {result.wall_time:.1f} s wall{writing}, "
          f"{(result.time[-1] - result.time[0]) / max(result.wall_time, 1e-9):.2f} x real time -> {out}")
    for ch, r in report.get("analysis", {}).items():
        if ch == "meta":
            continue
        verdict = verdict_line(r)
        unit = r.get("unit") or "(unit not declared)"
        top = r["lines"][0] if r["lines"] else None
        line = f", strongest line {top['amplitude']:.3g} {unit} at {top['freq_hz']:.4g} Hz" if top else ""
        print(f"  {ch}: rms {r['rms']:.3g} {unit}{line}" + (f", {verdict}" if verdict else ""))
    rt = result.metadata.get("real_time")
    if rt:
        c = rt["interval_cost_s"]
        print(f"  real time x{rt['factor']:g}: {rt['deadline_misses']} of {rt['deadlines']} deadlines missed "
              f"(worst {rt['worst_lateness_s'] * 1e3:.3g} ms late); {rt['steps_per_deadline']} steps per deadline cost "
              f"median {c['p50'] * 1e6:.3g} us, p99 {c['p99'] * 1e6:.3g} us, max {c['max'] * 1e6:.3g} us of a "
              f"{rt['interval_budget_s'] * 1e6:.3g} us budget (load {rt['load']:.2f})")
    total = time.perf_counter() - t0
    print(f"  total {total:.1f} s wall: simulation {result.wall_time:.3g} s, loading, results, analysis and "
          f"figures {max(total - result.wall_time, 0.0):.1f} s")
    if not result.completed:
        print(f"error: {result.error} (results up to the failure are in {out})", file=sys.stderr)
        return {"interrupted": 130, "terminated": 143}.get(result.stop_reason, 1)
    return 0


def cmd_analyze(args) -> int:
    from cosim.analysis.records import read_record
    from cosim.analysis.report import analysis_settings, write_analysis
    from cosim.analysis.requirements import verdict_line

    _check_output(args.output)
    rec = read_record(args.record)
    settings = {}
    if args.requirement:
        settings["requirement"] = str(Path(args.requirement).resolve())
    if args.bands:
        try:
            settings["bands"] = json.loads(args.bands)
        except ValueError as exc:
            raise InputError(f"--bands {args.bands!r}: not JSON ({exc}); expected e.g. [[1, 10], [10, 100]]") from None
    bands, requirement, settle, _ = analysis_settings(settings, Path.cwd())
    channels = rec.load_channels()
    if not channels:
        raise InputError("record has no load channel (Fx, Fy, Fz, Tx, Ty, Tz)", file=str(rec.path))
    res = write_analysis(rec.time, channels, Path(args.output), bands, requirement, args.settle,
                         figures=not args.no_figures, title=rec.path.stem,
                         units={ch: rec.unit_of(ch) for ch in channels})
    for ch, r in res.items():
        if ch != "meta":
            verdict = verdict_line(r)
            print(f"{rec.path.name} {ch}: rms {r['rms']:.3g} {r.get('unit') or '(unit not declared)'}, "
                  f"{len(r['lines'])} lines" + (f", {verdict}" if verdict else ""))
    return 0


def cmd_validate(args) -> int:
    from cosim.correlation.validate import validate

    rep = validate(args.model, args.records, args.output, fmu_dir=args.fmu_dir, baseline=args.baseline,
                   workers=args.workers, scheduler=args.scheduler,
                   echo=None if args.no_progress else (lambda line: print(line, file=sys.stderr, flush=True)))
    for ch, j in rep["joint"].items():
        print(f"{Path(args.model).name} on {j['records']} record(s), {ch}: log-spectral distance "
              f"{j['log_spectral_distance_db_before']:.2f} -> {j['log_spectral_distance_db_after']:.2f} dB "
              f"(better on {j['log_spectral_distance_db_improved_on']}), NRMSE {j['nrmse_before']:.3f} -> "
              f"{j['nrmse_after']:.3f} (better on {j['nrmse_improved_on']}) -> {args.output}")
    return 0


def cmd_correlate(args) -> int:
    import time

    from cosim.correlation import BearingGeometry, Settings, correlate

    _check_output(args.output)
    geometry = BearingGeometry()
    if args.bearing:
        try:
            parts = [float(x) for x in args.bearing.split(",")]
            geometry = BearingGeometry(balls=int(parts[0]), ball_to_pitch=parts[1],
                                       contact_angle=math.radians(parts[2]) if len(parts) > 2 else 0.0)
            if len(parts) not in (2, 3) or geometry.balls < 3 or not 0 < geometry.ball_to_pitch < 1:
                raise ValueError
        except (ValueError, IndexError):
            raise InputError(f"--bearing {args.bearing!r}: give BALLS,D_BALL/D_PITCH[,CONTACT_ANGLE_DEG], "
                             "e.g. 11,0.2,0") from None
    settings = Settings(alpha=args.false_alarm, fit_window=args.fit_window, workers=args.workers,
                        scheduler=args.scheduler, bic_threshold=args.bic_threshold, f_max=args.f_max,
                        bearing=geometry)
    t0 = time.perf_counter()
    rep = correlate(args.record, args.output, scenario=args.scenario, fmu_dir=args.fmu_dir, settings=settings,
                    figures=not args.no_figures,
                    echo=None if args.no_progress else (lambda line: print(line, file=sys.stderr, flush=True)),
                    progress=None if args.no_progress else (lambda p: print(p.line(), file=sys.stderr, flush=True)))
    per = rep.get("per_record", [rep])  # a campaign: one report per record beside the shared parameters
    unexplained = sum(len(r["unexplained"]) for r in per)
    print(f"{rep['record']}: {len(rep['effects_added'])} effect(s) added, {len(rep['parameter_updates'])} "
          f"parameter(s) corrected, {unexplained} line(s) unexplained; {rep['model_runs']} model runs, "
          f"{time.perf_counter() - t0:.0f} s")

    def unit(u) -> str:  # a value's unit as its FMU declares it (none for a ratio)
        return f" {u}" if u and u != "1" else ""

    for e in rep["effects_added"]:
        print(f"  + {e['label']} ({e['unit']}): " + ", ".join(
            f"{k} = {v:.4g}{unit(e.get('parameter_units', {}).get(k))}" for k, v in e["parameters"].items()))
    for u in rep["parameter_updates"]:
        print(f"  ~ {u['unit']}.{u['parameter']}: {u['before']:.4g} -> {u['after']:.4g}{unit(u.get('parameter_unit'))}")
    for r in per:
        ch = next(iter(r["error_before"]))
        eb, ea = r["error_before"][ch], r["error_after"][ch]
        print(f"  {r['record'] + ' ' if len(per) > 1 else ''}{ch}: log-spectral distance "
              f"{eb['log_spectral_distance_db']:.2f} -> {ea['log_spectral_distance_db']:.2f} dB,"
              f" NRMSE {eb['nrmse']:.3f} -> {ea['nrmse']:.3f}")
    print(f"  report: {args.output}/correlation_report.md")
    return 0


def cmd_predict(args) -> int:
    from cosim.prediction import PredictOptions, predict

    options = PredictOptions(samples=args.samples, workers=args.workers, scheduler=args.scheduler, stop=args.stop,
                             seed=args.seed, progress=not args.no_progress, figures=not args.no_figures,
                             fmu_dir=args.fmu_dir, friction_laws=not args.no_friction_laws)
    pred = predict(args.correlations, args.flight, args.output, options)
    runs, out = pred["runs"], Path(args.output)
    print(f"{Path(args.flight).name} with {', '.join(c['record'] for c in pred['correlations'])}: "
          f"{len(pred['carried'])} value(s) carried, {len(pred['not_carried'])} item(s) not carried; "
          f"{runs['ok']}/{runs['samples']} samples ok, {pred['wall_time_s']['total_s']:.0f} s wall -> {out}")
    for c in pred["carried"]:
        print(f"  + {c['unit']}.{c['parameter']} = {c['value']:.4g} {c['si_unit']} ({'/'.join(c['labels'])})")
    for ch, e in pred["channels"].items():
        if e["status"] is None:
            continue
        bands = "; ".join(f"[{b['f_lo_hz']:g}:{b['f_hi_hz']:g}] {b['status']}" for b in e["bands"])
        print(f"  {ch}: {e['status'].upper()} at 95 % (nominal {e['nominal_status']}): {bands}")
    print(f"  {out / 'prediction.md'}; correlated flight scenario {out / 'flight_scenario.toml'}")
    for f in runs["failed"]:
        print(f"error: sample run {f['run']} failed: {f['error']}", file=sys.stderr)
    return 1 if runs["failed"] else 0


def cmd_doe(args) -> int:
    from cosim.doe import DoeOptions, run_doe

    _check_output(args.output)
    overrides, _ = _overrides(args, ("stop",))
    options = DoeOptions(workers=args.workers, scheduler=args.scheduler, resume=args.resume,
                         retry_failed=args.retry_failed, progress=not args.no_progress, figures=not args.no_figures,
                         fmu_dir=args.fmu_dir, overrides=overrides, timeout=args.timeout)
    res = run_doe(args.doe, args.output, options)
    print(f"{Path(args.doe).name}: {res.n_runs} runs ({len(res.ran)} ran, {len(res.skipped)} done before), "
          f"{res.ok} ok, {res.failed} failed, {res.wall_time:.1f} s wall -> {res.out_dir}")
    sens = res.sensitivity
    if sens.get("status") == "not evaluated":
        print(f"  sensitivity not evaluated: {sens['reason']}")
    elif sens.get("channels"):
        from cosim.doe.sensitivity import LEVEL_MEANS

        how = ("level means of the complete full factorial" if sens["main_effects"] == LEVEL_MEANS
               else "linear regression on the standardised parameters, +- 95 % interval")
        print(f"  sensitivity from {sens['runs']} of {sens['runs_planned']} runs; main effects: {how}")
    for ch, bands in sens.get("channels", {}).items():
        for band, entry in bands.items():
            if entry["ranking"]:
                top = entry["ranking"][0]
                ci = top.get("main_effect_ci_db")
                fit = f", R^2 {entry['r2']:.2f}" if ci is not None and entry.get("r2") is not None else ""
                print(f"  {ch} {band}: levels span {entry['level_range_db']:.1f} dB; most sensitive to "
                      f"{top['parameter']} (SRC {top['src']:+.2f}, main effect {top['main_effect_db']:.1f}"
                      + (f" +- {ci:.1f}" if ci is not None else "") + f" dB{fit})")
    rings = res.ringing
    if rings.get("runs_with_warnings"):
        bands = ", ".join(f"{b} in {n}" for b, n in rings["bands"].items())
        print(f"  warning: the analysed window rings in {len(rings['runs_with_warnings'])} of {rings['runs_checked']} "
              f"runs ({bands}; runs/NNNN/report.json analysis.meta.warnings): start in equilibrium "
              f"(experiment.initial_state = \"steady\") or analyse later (analysis.settle_time)")
    if res.interrupted:
        print(f"error: interrupted; finished runs are in {res.out_dir}, continue with --resume", file=sys.stderr)
        return 130
    return 1 if res.failed else 0


def cmd_inspect(args) -> int:
    path = Path(args.target)
    if path.suffix.lower() == ".fmu":
        from cosim.fmi.inspection import fmu_info, format_fmu

        info = fmu_info(path)
        text, unreadable = format_fmu(info), []
    else:
        from cosim.interop.ssp import load_any
        from cosim.model.inspection import format_scenario, scenario_info

        sc = load_any(path, *_overrides(args, ()))
        if args.fmu_dir:
            use_fmu_dir(sc, Path(args.fmu_dir))
        info = scenario_info(sc)
        text = format_scenario(info)
        unreadable = [f"unit {n!r}: {u['error']}" for n, u in info["units"].items() if u.get("error")]
    print(json.dumps(info, indent=2, default=str) if args.json else text)
    if unreadable:  # the scenario cannot run as it is: bad input
        print(f"error: {'; '.join(unreadable)}", file=sys.stderr)
        return 2
    return 0


def _export_scenario(args):
    """The scenario (TOML or SSP) of an export command, with its overrides and --fmu-dir."""
    from cosim.interop.ssp import load_any

    _check_output(args.output, "file")
    sc = load_any(args.scenario, *_overrides(args))
    if args.fmu_dir:
        use_fmu_dir(sc, Path(args.fmu_dir))
    return sc


def cmd_export_ssp(args) -> int:
    from cosim.interop.ssp_export import export_ssp

    with _export_scenario(args) as sc:
        out = export_ssp(sc, args.output, shim=not args.no_shim)
    print(f"{Path(args.scenario).name}: {len(sc.units)} components, {len(sc.connections)} connections -> {out}")
    return 0


def cmd_export_fmu(args) -> int:
    from cosim.interop.composite import export_fmu

    with _export_scenario(args) as sc:
        out = export_fmu(sc, args.output, shim=not args.no_shim)
    print(f"{Path(args.scenario).name}: {len(sc.units)} units assembled, fmpy validate ok -> {out}")
    return 0


def _add_export_options(e) -> None:
    e.add_argument("scenario", help="scenario TOML file or SSP archive")
    e.add_argument("-o", "--output", required=True, help="file to write")
    e.add_argument("--stop", type=float, help="override experiment.stop (s)")
    e.add_argument("--step", type=float, help="override experiment.step (s)")
    e.add_argument("--algorithm", choices=ALGORITHMS, help="override experiment.algorithm")
    e.add_argument("--set", action="append", metavar="KEY=VALUE", help=SET_HELP)
    e.add_argument("--fmu-dir", help="take the FMUs from this folder (same file names)")
    e.add_argument("--no-shim", action="store_true",
                   help="keep pythonfmu binaries as built (non-Python hosts then need LD_PRELOAD of libpython)")


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("cosim")
    except PackageNotFoundError:  # run from a checkout that is not installed
        from cosim import __version__

        return __version__


def build_parser() -> argparse.ArgumentParser:
    prog = "sada-cosim" if Path(sys.argv[0]).name == "sada-cosim" else "cosim"
    p = _Parser(prog=prog, description="SADA micro-vibration co-simulation platform (exit status: 0 done, 1 a run "
                "that failed or stopped early, 2 bad input, 130 interrupted; README)")
    p.add_argument("--debug", action="store_true", help="show Python tracebacks")
    p.add_argument("--version", action="version", version=f"%(prog)s {_version()}")
    sub = p.add_subparsers(dest="command", required=True)

    r = sub.add_parser("run", help="run a scenario and write results.csv, report.json, figures")
    r.add_argument("scenario", help="scenario TOML file or SSP archive (.ssp)")
    r.add_argument("-o", "--output", required=True, help="output folder")
    r.add_argument("--stop", type=float, help="override experiment.stop (s)")
    r.add_argument("--step", type=float, help="override experiment.step (s)")
    r.add_argument("--algorithm", choices=ALGORITHMS, help="override experiment.algorithm")
    r.add_argument("--set", action="append", metavar="KEY=VALUE", help=SET_HELP)
    r.add_argument("--real-time", nargs="?", type=float, const=1.0, metavar="FACTOR",
                   help="pace the steps to the wall clock (FACTOR simulated s per wall s, default 1) and record "
                        "deadline statistics in results.meta.json")
    r.add_argument("--fmu-dir", help="take the FMUs from this folder (same file names)")
    r.add_argument("--no-progress", action="store_true", help="no progress bar")
    r.add_argument("--no-figures", action="store_true", help="no PNG figures")
    r.add_argument("--no-analysis", action="store_true", help="skip the micro-vibration analysis")
    r.set_defaults(func=cmd_run)

    a = sub.add_parser("analyze", help="micro-vibration analysis of a record CSV")
    a.add_argument("record", help="record CSV (measured format or results.csv)")
    a.add_argument("-o", "--output", required=True, help="output folder")
    a.add_argument("--requirement", help="requirement mask TOML")
    a.add_argument("--bands", help="JSON list of [f_lo, f_hi] pairs")
    a.add_argument("--settle", type=float, default=0.0, help="skip this many seconds at the start")
    a.add_argument("--no-figures", action="store_true")
    a.set_defaults(func=cmd_analyze)
    v = sub.add_parser("validate", help="errors of a model on records it was not fitted on (no refit)")
    v.add_argument("model", help="scenario to validate (e.g. a correlation's correlated_scenario.toml)")
    v.add_argument("records", nargs="+", help="record CSVs with their TOML sidecars")
    v.add_argument("-o", "--output", required=True, help="output folder (validation_report.json, .md)")
    v.add_argument("--baseline", help="scenario to compare with (default: the nominal model of each record)")
    v.add_argument("--fmu-dir", help="take the FMUs from this folder (same file names)")
    v.add_argument("--workers", type=int, default=2, help="parallel model runs")
    v.add_argument("--scheduler", help="tcp://HOST:PORT of a dask.distributed scheduler for the model runs")
    v.add_argument("--no-progress", action="store_true", help="no line per record on stderr")
    v.set_defaults(func=cmd_validate)

    c = sub.add_parser("correlate", help="correlate the model with a measured record")
    c.add_argument("record", nargs="+", help="record CSV with its TOML sidecar; several records of one hardware "
                   "(a test campaign) are correlated jointly: one model, shared parameters")
    c.add_argument("-o", "--output", required=True, help="output folder")
    c.add_argument("--scenario", help="model scenario (default: from the record's configuration)")
    c.add_argument("--fmu-dir", help="take the FMUs from this folder (same file names)")
    c.add_argument("--fit-window", type=float, default=8.0,
                   help="seconds of the record used while fitting (the report uses the whole record)")
    c.add_argument("--false-alarm", type=float, default=0.01, help="family-wise false-alarm probability")
    c.add_argument("--bic-threshold", type=float, default=6.0, help="BIC drop an effect must give")
    c.add_argument("--f-max", type=float, default=500.0, help="upper frequency of the comparison (Hz)")
    c.add_argument("--workers", type=int, default=2, help="parallel model runs (local worker processes)")
    c.add_argument("--scheduler", metavar="tcp://HOST:PORT",
                   help="run the model runs on this dask.distributed scheduler (--workers is then ignored)")
    c.add_argument("--bearing", help="wave-generator bearing geometry BALLS,D_BALL/D_PITCH[,CONTACT_DEG] that "
                   "bounds the orders a bearing ripple may take (default 11,0.2,0)")
    c.add_argument("--no-figures", action="store_true")
    c.add_argument("--no-progress", action="store_true", help="do not print the loop's steps as they happen")
    c.set_defaults(func=cmd_correlate)

    pr = sub.add_parser("predict", help="carry correlated breadboard hardware to a flight scenario, with "
                        "prediction bands")
    pr.add_argument("correlations", nargs="+", metavar="CORRELATION_DIR", help="folder(s) written by cosim correlate")
    pr.add_argument("--flight", required=True, help="flight scenario TOML (scenarios/septa24_flight_*.toml)")
    pr.add_argument("-o", "--output", required=True, help="output folder")
    pr.add_argument("--samples", type=int, default=16, help="sample runs of the uncertain factors (default 16: "
                    "about 3 min on one core)")
    pr.add_argument("--workers", type=int, default=2, help="local worker processes of the samples (default 2)")
    pr.add_argument("--scheduler", metavar="tcp://HOST:PORT", help="run the samples on this dask.distributed "
                    "scheduler (--workers is then ignored)")
    pr.add_argument("--stop", type=float, help="override experiment.stop (s) of every run")
    pr.add_argument("--seed", type=int, default=0, help="seed of the Latin hypercube (default 0)")
    pr.add_argument("--fmu-dir", help="take the flight scenario's FMUs from this folder (same file names)")
    pr.add_argument("--no-friction-laws", action="store_true",
                    help="keep the flight scenario's friction laws (do not sample the units' alternatives)")
    pr.add_argument("--no-progress", action="store_true", help="no progress bars")
    pr.add_argument("--no-figures", action="store_true", help="no PNG figures")
    pr.set_defaults(func=cmd_predict)

    d = sub.add_parser("doe", help="run a design of experiments (process pool or dask cluster)")
    d.add_argument("doe", help="DoE TOML file (docs/doe.md)")
    d.add_argument("-o", "--output", required=True, help="output folder (runs/NNNN/, summary.csv, figures/)")
    d.add_argument("--scheduler", metavar="tcp://HOST:PORT", help="run on this dask.distributed scheduler")
    d.add_argument("--workers", type=int, help="worker processes of the local pool (default: CPU count)")
    d.add_argument("--resume", action="store_true", help="continue the sweep in OUTPUT, skipping finished runs")
    d.add_argument("--retry-failed", action="store_true", help="with --resume: run the failed runs again")
    d.add_argument("--stop", type=float, help="override experiment.stop (s) of every run")
    d.add_argument("--set", action="append", metavar="KEY=VALUE", help=SET_HELP + " (of every run)")
    d.add_argument("--timeout", type=float, help="kill and fail a run longer than this (s, process pool)")
    d.add_argument("--fmu-dir", help="take the FMUs from this folder (same file names)")
    d.add_argument("--no-progress", action="store_true", help="no progress bar")
    d.add_argument("--no-figures", action="store_true", help="no PNG figures")
    d.set_defaults(func=cmd_doe)

    i = sub.add_parser("inspect", help="what an FMU declares, or what a scenario runs and what --set accepts")
    i.add_argument("target", help="an FMU (.fmu), or a scenario TOML file or SSP archive")
    i.add_argument("--json", action="store_true", help="print JSON instead of text")
    i.add_argument("--set", action="append", metavar="KEY=VALUE", help=SET_HELP + " (scenario)")
    i.add_argument("--fmu-dir", help="take the scenario's FMUs from this folder (same file names)")
    i.set_defaults(func=cmd_inspect)

    e = sub.add_parser("export-ssp", help="write the scenario as an SSP 1.0 archive (FMUs, .ssd, .ssv)")
    _add_export_options(e)
    e.set_defaults(func=cmd_export_ssp)
    f = sub.add_parser("export-fmu", help="assemble the scenario's SADA into one FMI 2.0 co-simulation FMU")
    _add_export_options(f)
    f.set_defaults(func=cmd_export_fmu)
    return p


class _Parser(argparse.ArgumentParser):
    """Usage errors as one ``error: ...`` line and exit status 2 (sub-commands inherit it)."""

    def error(self, message: str):
        print(f"error: {self.prog}: {' '.join(message.split())} (see `{self.prog} --help`)", file=sys.stderr)
        sys.exit(2)


def _fail(args, code: int, message: str) -> int:
    """One ``error: ...`` line (after the traceback with ``--debug``) and the exit status ``code``."""
    if getattr(args, "debug", False):
        traceback.print_exc()
    print(f"error: {message}", file=sys.stderr)
    return code


def _raise_terminated(signum, frame) -> None:
    raise Terminated()


def main(argv: list[str] | None = None) -> int:
    """Run the command line; the exit status (README "Exit status"), the same with ``--debug``:
    0 done; 1 a run that failed or stopped early (a unit failure, a DoE with a failed run), an
    environment or internal error; 2 bad input (arguments, files, overrides, ``-o``); 130 Ctrl-C;
    143 SIGTERM (handled like Ctrl-C: the run stops between two steps, what was recorded is kept)."""
    try:  # SIGTERM unwinds like Ctrl-C: finally blocks run (units freed, temporary folders removed)
        signal.signal(signal.SIGTERM, _raise_terminated)
    except ValueError:  # not in the main thread
        pass
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except KeyboardInterrupt:
        print("error: interrupted", file=sys.stderr)
        return 130
    try:
        return args.func(args)
    except InputError as exc:
        return _fail(args, 2, str(exc))
    except CosimError as exc:  # UnitFailure and the environment (Ecos not installed, ...)
        return _fail(args, 1, str(exc))
    except KeyboardInterrupt as exc:
        if isinstance(exc, Terminated):
            return _fail(args, 143, "terminated (SIGTERM)")
        return _fail(args, 130, "interrupted")
    except OSError as exc:  # output folder not writable, disk full, ...
        where = f": {exc.filename}" if getattr(exc, "filename", None) else ""
        return _fail(args, 1, f"{exc.strerror or exc}{where}")
    except Exception as exc:  # a bug: one line, the traceback with --debug
        return _fail(args, 1, f"internal error: {type(exc).__name__}: {' '.join(str(exc).split())} "
                              "(run with --debug for the traceback)")


def entry() -> None:
    """Console entry point: run :func:`main` and leave without interpreter teardown.

    pythonfmu binaries that were loaded and freed can corrupt the C heap at interpreter
    shutdown (an abort after all work is done, seen in about half of the DoE workers), which
    would turn a successful run into exit status 134.  Everything is written and flushed by
    then, so the process ends with ``os._exit``.
    """
    import os

    code = main()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code if isinstance(code, int) else 0)


if __name__ == "__main__":
    entry()
