#!/usr/bin/env python3
"""DoE throughput on 1 and 2 worker processes, and our pool next to a dask LocalCluster (on demand).

    python benchmarks/doe_throughput.py [--runs 16] [--stop 1.5] [--reps 3] [--short] [--dask]

The sweep is the LHS example (scenarios/doe/lhs_example.toml: breadboard, four factors) with
``n = RUNS`` runs of ``STOP`` simulated seconds each: engineers sweep hundreds of runs of seconds
each, so the default (16 runs of 1.5 s, about 1.4 s of wall time per run on this machine) is long
enough that the per-sweep start-up is not the whole story, and short enough to repeat.  ``--short``
adds the figure for the historical 8 runs of 0.5 s, where the start-up weighs most.

Each repetition runs the full ``cosim.doe.run_doe`` (plan, pool start-up, runs, writing every run,
summary, sensitivity; no figures) on 1 and on 2 workers, alternating which goes first; the table
gives medians.  ``run`` is the median wall time of one run inside its worker (status.json), and
``overhead`` the sweep's wall time minus the sum of its runs' times divided by the number of
workers: the start-up (pool, imports, planning), the parent's writing and an unbalanced tail.
``speedup_2_over_1`` is the ratio of the median throughputs.  ``cpu_ceiling_2_over_1`` is what two
processes of a pure CPU loop get over one, measured before each repetition: on a shared 2-core
machine that is the best any sweep can do at that moment (2.0 when the machine is idle).

``--dask`` puts the executors side by side instead, in the same run and on the same sweeps: our
process pool (2 workers) and a ``distributed.LocalCluster(n_workers=2, processes=True,
threads_per_worker=1)`` whose workers get the same one-thread BLAS limits, alternating which goes
first.  ``dask`` is the sweep's wall time on a cluster already running, ``dask+start`` adds the
cluster's own start-up (what using a LocalCluster as the local pool would cost each ``cosim doe``).
``--dask-noprof`` adds a cluster whose workers run without dask's statistical profiler.  With
``--short`` it does so for the short runs too.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DOE = ROOT / "scenarios" / "doe" / "lhs_example.toml"
UNITS = ("Sade", "StepperMotor", "HarmonicDrive", "SlipRing", "SolarArray", "InterfaceLoads")
if str(ROOT) not in sys.path:  # this tree's cosim (workers inherit sys.path)
    sys.path.insert(0, str(ROOT))


def ensure_fmus() -> None:
    if not all((ROOT / "build" / "fmus" / f"{n}.fmu").is_file() for n in UNITS):
        subprocess.run([sys.executable, str(ROOT / "build_fmus.py")], check=True)


def _doe_file(folder: Path, runs: int) -> Path:
    """The LHS example with ``n = runs`` and an absolute scenario path."""
    text = DOE.read_text()
    text = re.sub(r"(?m)^n\s*=\s*\d+", f"n = {int(runs)}", text, count=1)
    text = re.sub(r'(?m)^scenario\s*=\s*"([^"]+)"', lambda m: f'scenario = "{(DOE.parent / m.group(1)).resolve()}"',
                  text, count=1)
    path = folder / "lhs_throughput.toml"
    path.write_text(text)
    return path


def _sweep(doe: Path, folder: Path, workers: int, stop: float) -> dict:
    from cosim.doe import run_doe

    out = folder / f"w{workers}"
    t0 = time.perf_counter()
    res = run_doe(doe, out, workers=workers, progress=False, figures=False, overrides={"experiment.stop": stop})
    wall = time.perf_counter() - t0
    if res.failed:
        raise RuntimeError(f"{res.failed} run(s) failed in the benchmark sweep ({out})")
    per_run = [json.loads((out / "runs" / f"{i:04d}" / "status.json").read_text())["wall_time_s"]
               for i in range(res.n_runs)]
    # what is not running a simulation: start-up, the parent's planning and writing, an unbalanced tail
    overhead = wall - sum(per_run) / workers
    return {"wall_s": wall, "runs": res.n_runs, "run_s": statistics.median(per_run), "overhead_s": overhead}


def _burn(seconds: float) -> float:
    """A pure-Python CPU loop of about ``seconds`` on an idle core; returns its wall time."""
    t0 = time.perf_counter()
    n = int(seconds * 6e6)
    s = 0
    for i in range(n):
        s += i & 7
    return time.perf_counter() - t0


def cpu_ceiling(seconds: float = 0.3) -> float:
    """Throughput of two concurrent CPU loops over one, right now (2.0 on an idle 2-core machine)."""
    import multiprocessing

    ctx = multiprocessing.get_context("spawn")
    with ctx.Pool(2) as pool:
        pool.map(_burn, [0.01, 0.01], chunksize=1)  # both started
        one = pool.apply(_burn, (seconds,))
        two = max(pool.map(_burn, [seconds, seconds], chunksize=1))
    return 2.0 * one / two


def doe_throughput(stop: float, runs: int, reps: int = 1, ceiling: bool = True) -> dict:
    """The LHS example with ``runs`` runs of ``stop`` simulated seconds on 1 and 2 worker processes.

    Returns ``{"workers_1": {"wall_s", "runs", "runs_per_s", ...}, "workers_2": {...},
    "speedup_2_over_1", "parallel_efficiency", ...}`` (medians over ``reps`` alternating repetitions).
    """
    ensure_fmus()
    walls: dict[int, list[float]] = {1: [], 2: []}
    run_s: dict[int, list[float]] = {1: [], 2: []}
    overhead: dict[int, list[float]] = {1: [], 2: []}
    ceilings = []
    load = [os.getloadavg()[0]]
    with tempfile.TemporaryDirectory(prefix="cosim_doe_bench_") as tmp:
        folder = Path(tmp)
        doe = _doe_file(folder, runs)
        for rep in range(max(1, reps)):
            if ceiling:
                ceilings.append(cpu_ceiling())
            for w in ((1, 2) if rep % 2 == 0 else (2, 1)):  # alternate which goes first
                r = _sweep(doe, folder / f"rep{rep}", w, stop)
                walls[w].append(r["wall_s"])
                run_s[w].append(r["run_s"])
                overhead[w].append(r["overhead_s"])
            load.append(os.getloadavg()[0])
    out: dict = {"doe": str(DOE.relative_to(ROOT)), "simulated_s": stop, "runs": runs, "reps": max(1, reps)}
    for w in (1, 2):
        wall = statistics.median(walls[w])
        out[f"workers_{w}"] = {"wall_s": wall, "runs": runs, "runs_per_s": runs / wall, "walls_s": walls[w],
                               "median_run_s": statistics.median(run_s[w]),
                               "overhead_s": statistics.median(overhead[w])}
    out["speedup_2_over_1"] = out["workers_2"]["runs_per_s"] / out["workers_1"]["runs_per_s"]
    out["parallel_efficiency"] = out["speedup_2_over_1"] / 2
    out["speedup_per_rep"] = [a / b for a, b in zip(walls[1], walls[2], strict=True)]
    if ceilings:
        out["cpu_ceiling_2_over_1"] = statistics.median(ceilings)
        out["cpu_ceiling_per_rep"] = ceilings
    out["load_average_1min"] = load
    return out


def _dask_sweep(doe: Path, folder: Path, stop: float, workers: int = 2, config: dict | None = None) -> dict:
    """The sweep on a fresh LocalCluster of ``workers`` processes: start-up and sweep wall times.

    ``config``: dask settings for the cluster (its nannies pass them to the workers)."""
    import dask
    from distributed import LocalCluster

    from cosim.doe import run_doe
    from cosim.doe.executors import WORKER_THREAD_ENV

    env = {k: os.environ.get(k, "1") for k in WORKER_THREAD_ENV}  # as our pool's workers get them
    t0 = time.perf_counter()
    with dask.config.set(config or {}), LocalCluster(n_workers=workers, processes=True, threads_per_worker=1,
                                                     dashboard_address=None, silence_logs=40, env=env) as cluster:
        start = time.perf_counter() - t0
        out = folder / "dask"
        t1 = time.perf_counter()
        res = run_doe(doe, out, scheduler=cluster.scheduler_address, progress=False, figures=False,
                      overrides={"experiment.stop": stop})
        wall = time.perf_counter() - t1
    if res.failed:
        raise RuntimeError(f"{res.failed} run(s) failed in the dask sweep ({out})")
    per_run = [json.loads((out / "runs" / f"{i:04d}" / "status.json").read_text())["wall_time_s"]
               for i in range(res.n_runs)]
    return {"wall_s": wall, "start_s": start, "run_s": statistics.median(per_run),
            "summary": (out / "summary.csv").read_text()}


# dask variants measured: its defaults, and without the worker's statistical profiler (a thread that
# samples every thread's stack every 10 ms: it takes the GIL from a run that needs it all the time)
DASK_VARIANTS = {"dask": None, "dask_noprof": {"distributed.worker.profile.enabled": False}}


def pool_vs_dask(stop: float, runs: int, reps: int = 1, workers: int = 2, variants: tuple = ("dask",)) -> dict:
    """Our process pool and a dask LocalCluster, ``workers`` processes each, on the same sweep.

    ``variants``: keys of :data:`DASK_VARIANTS`.  Returns medians over ``reps`` repetitions, rotating
    which executor goes first: ``pool`` and each variant (``wall_s``, ``runs_per_s``,
    ``median_run_s``; dask also ``start_s``, its cluster start-up), the ratios
    ``VARIANT_over_pool`` (sweep wall times, cluster running) and ``VARIANT_with_start_over_pool``,
    and whether every ``summary.csv`` was identical to the pool's.
    """
    ensure_fmus()
    names = ("pool", *variants)
    walls: dict = {n: [] for n in names}
    starts: dict = {n: [] for n in names}
    run_s: dict = {n: [] for n in names}
    identical = True
    load = [os.getloadavg()[0]]
    with tempfile.TemporaryDirectory(prefix="cosim_doe_bench_") as tmp:
        folder = Path(tmp)
        doe = _doe_file(folder, runs)
        for rep in range(max(1, reps)):
            k = rep % len(names)
            summaries = {}
            for which in names[k:] + names[:k]:  # rotate which goes first
                f = folder / f"rep{rep}_{which}"
                if which == "pool":
                    r = _sweep(doe, f, workers, stop)
                    summaries[which] = (f / f"w{workers}" / "summary.csv").read_text()
                else:
                    r = _dask_sweep(doe, f, stop, workers, DASK_VARIANTS[which])
                    starts[which].append(r["start_s"])
                    summaries[which] = r["summary"]
                walls[which].append(r["wall_s"])
                run_s[which].append(r["run_s"])
            identical = identical and all(summaries[n] == summaries["pool"] for n in names)
            load.append(os.getloadavg()[0])
    med = statistics.median
    out = {"doe": str(DOE.relative_to(ROOT)), "simulated_s": stop, "runs": runs, "reps": max(1, reps),
           "workers": workers, "variants": list(variants), "summary_identical": identical, "load_average_1min": load}
    for n in names:
        out[n] = {"wall_s": med(walls[n]), "runs_per_s": runs / med(walls[n]), "median_run_s": med(run_s[n]),
                  "walls_s": walls[n]}
        if n != "pool":
            out[n].update(start_s=med(starts[n]), starts_s=starts[n])
            out[f"{n}_over_pool"] = out[n]["wall_s"] / out["pool"]["wall_s"]
            out[f"{n}_with_start_over_pool"] = med([(w + s) / p for w, s, p in zip(
                walls[n], starts[n], walls["pool"], strict=True)])
    return out


def _dask_table(results: list[dict]) -> str:
    head = (f"{'sweep':<18}{'executor':>12}{'wall [s]':>10}{'start [s]':>11}{'runs/s':>9}{'run [s]':>9}"
            f"{'/ pool':>8}{'identical':>11}")
    lines = [head, "-" * len(head)]
    for r in results:
        name = f"{r['runs']} x {r['simulated_s']:g} s"
        p = r["pool"]
        lines.append(f"{name:<18}{'own pool':>12}{p['wall_s']:>10.2f}{'':>11}{p['runs_per_s']:>9.3f}"
                     f"{p['median_run_s']:>9.3f}{1.0:>8.2f}{str(r['summary_identical']):>11}")
        for v in r["variants"]:
            d = r[v]
            lines.append(f"{'':<18}{v:>12}{d['wall_s']:>10.2f}{d['start_s']:>11.2f}{d['runs_per_s']:>9.3f}"
                         f"{d['median_run_s']:>9.3f}{r[f'{v}_over_pool']:>8.2f}")
            lines.append(f"{'':<18}{v + '+start':>12}{d['wall_s'] + d['start_s']:>10.2f}{'':>11}{'':>9}{'':>9}"
                         f"{r[f'{v}_with_start_over_pool']:>8.2f}")
    return "\n".join(lines)


def _table(results: list[dict]) -> str:
    head = (f"{'sweep':<18}{'workers':>8}{'wall [s]':>10}{'runs/s':>9}{'run [s]':>9}{'overhead [s]':>14}"
            f"{'speed-up':>10}{'CPU ceiling':>13}")
    lines = [head, "-" * len(head)]
    for r in results:
        name = f"{r['runs']} x {r['simulated_s']:g} s"
        for w in (1, 2):
            d = r[f"workers_{w}"]
            extra = (f"{r['speedup_2_over_1']:>10.2f}" + (f"{r['cpu_ceiling_2_over_1']:>13.2f}"
                                                          if "cpu_ceiling_2_over_1" in r else "")) if w == 2 else ""
            lines.append(f"{name if w == 1 else '':<18}{w:>8}{d['wall_s']:>10.2f}{d['runs_per_s']:>9.3f}"
                         f"{d['median_run_s']:>9.3f}{d['overhead_s']:>14.2f}{extra}")
    return "\n".join(lines)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=16, help="runs per sweep (default 16)")
    ap.add_argument("--stop", type=float, default=1.5, help="simulated seconds per run (default 1.5)")
    ap.add_argument("--reps", type=int, default=3, help="alternating repetitions, median reported (default 3)")
    ap.add_argument("--short", action="store_true", help="also the 8 runs of 0.5 s of the quick benchmark")
    ap.add_argument("--dask", action="store_true",
                    help="our process pool next to a dask LocalCluster (2 workers each) instead of 1 vs 2 workers")
    ap.add_argument("--dask-noprof", action="store_true",
                    help="with --dask: also a LocalCluster without the workers' statistical profiler")
    ap.add_argument("--json", type=Path, help="write the results there")
    args = ap.parse_args()
    print(f"load average before: {' '.join(f'{x:.2f}' for x in os.getloadavg())}", flush=True)
    if args.dask:
        variants = ("dask", "dask_noprof") if args.dask_noprof else ("dask",)
        results = [pool_vs_dask(args.stop, args.runs, args.reps, variants=variants)]
        if args.short:
            results.append(pool_vs_dask(0.5, 8, args.reps, variants=variants))
        print(_dask_table(results))
    else:
        results = [doe_throughput(args.stop, args.runs, args.reps)]
        if args.short:
            results.append(doe_throughput(0.5, 8, args.reps))
        print(_table(results))
    print(f"load average after: {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    for r in results:
        print(json.dumps(r))
    if args.json:
        args.json.write_text(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
