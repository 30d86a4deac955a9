"""The sweep: ``cosim doe DOE.toml -o DIR`` (docs/architecture.md sections 1.3 and 6; docs/doe.md).

:func:`run_doe` starts the local workers, plans the sweep meanwhile (so the workers' start-up
overlaps the planning), runs every run not done yet on the executor and writes each run as it
finishes (``DIR/runs/NNNN/``, then ``summary.csv`` rewritten), so an interrupted sweep loses only
the runs in flight and ``resume`` skips every run that has a ``status.json``.  At the end:
``sensitivity.json``, ``summary.json`` and the figures.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from cosim.doe.design import run_count
from cosim.doe.executors import Executor, TaskFailure, make_executor
from cosim.doe.figures import write_figures
from cosim.doe.outputs import (
    json_default,
    layout,
    read_run,
    ringing_runs,
    summary_rows,
    summary_units,
    write_json,
    write_run,
    write_summary,
)
from cosim.doe.plan import DoePlan, execute_run, failed_result, fmu_files, make_tasks, plan_doe
from cosim.doe.sensitivity import sensitivity
from cosim.doe.spec import load_doe
from cosim.doe.worker_env import WorkerEnv
from cosim.errors import InputError


@dataclass
class DoeOptions:
    """How a sweep runs (``cosim doe`` options).

    Attributes
    ----------
    workers : local worker processes (None: ``[execution] workers`` of the DoE file, else the CPU
        count; 0: in this process, no isolation).
    scheduler : ``tcp://HOST:PORT`` of a dask.distributed scheduler instead of local processes.
    resume : continue the sweep in the output folder, skipping finished runs.
    retry_failed : with ``resume``, run the failed runs again.
    progress : progress bar.
    figures : write the figures.
    fmu_dir : take the FMUs from this folder (same file names).
    overrides : ``{"unit.param" | "experiment.key": value}`` applied after the DoE's ``[base]``.
    timeout : s; a run longer than this (from when its worker starts it) is killed and failed (local
        processes; None: ``[execution] timeout``, else no limit).
    run : the task function ``(task, env) -> result`` run for each point, :func:`execute_run`; a
        module-level function (workers import it by name), e.g. one that wraps it to profile runs.
    """

    workers: int | None = None
    scheduler: str | None = None
    resume: bool = False
    retry_failed: bool = False
    progress: bool = True
    figures: bool = True
    fmu_dir: str | Path | None = None
    overrides: dict | None = None
    timeout: float | None = None
    run: Callable[[dict, WorkerEnv], dict] = execute_run


@dataclass
class DoeOutcome:
    """What :func:`run_doe` did: run counts, files written, the sensitivity ranking."""

    out_dir: Path
    n_runs: int
    ran: list[int]
    skipped: list[int]
    ok: int
    failed: int
    wall_time: float
    summary: Path
    sensitivity: dict
    figures: list[Path]
    interrupted: bool = False
    ringing: dict = dataclasses.field(default_factory=dict)  # outputs.ringing_runs: non-stationary windows


def run_doe(doe: str | Path, out_dir: str | Path, options: DoeOptions | None = None, **changes) -> DoeOutcome:
    """Run the DoE file ``doe`` into ``out_dir``.

    Parameters
    ----------
    doe : the DoE file (docs/doe.md section 1).
    out_dir : output folder (created; a folder that holds another sweep is refused).
    options : :class:`DoeOptions` (default: all defaults).
    **changes : fields of :class:`DoeOptions` to change, e.g. ``workers=2, figures=False``.

    Raises
    ------
    InputError
        A bad DoE file or scenario, a folder that holds another sweep, a scheduler that cannot be
        reached.  Failed runs do not raise: they are counted in the outcome.
    """
    opts = dataclasses.replace(options or DoeOptions(), **changes)
    t0 = time.perf_counter()
    executor = None if opts.scheduler else _start_local(doe, opts.workers)
    try:
        plan = plan_doe(doe, opts.fmu_dir, opts.overrides)
        if executor is None:
            workers = opts.workers if opts.workers is not None else _default_workers(plan.spec.execution)
            executor = make_executor(workers, opts.scheduler, max_tasks=len(plan.runs))
        return _run_planned(plan, Path(out_dir), t0, opts, executor)
    finally:
        if executor is not None:
            executor.close()


def _default_workers(execution: dict) -> int:
    return int(execution.get("workers", os.cpu_count() or 2))


def _start_local(doe, workers: int | None) -> Executor | None:
    """Start the local workers before the sweep is planned: their start-up (interpreter, imports)
    overlaps the parent's planning.  None for a DoE file that does not load (:func:`plan_doe` then
    names the problem)."""
    try:
        spec = load_doe(doe)
        n_runs = run_count(spec)
    except Exception:  # plan_doe names the problem
        return None
    return make_executor(workers if workers is not None else _default_workers(spec.execution), max_tasks=n_runs)


def _run_planned(plan: DoePlan, out: Path, t0: float, opts: DoeOptions, executor: Executor) -> DoeOutcome:
    if out.exists() and not out.is_dir():
        raise InputError(f"{out} is not a folder")
    out.mkdir(parents=True, exist_ok=True)
    lock = _lock(out)
    try:
        design_path = out / "design.json"
        if design_path.exists():
            try:
                old = json.loads(design_path.read_text())
            except ValueError:
                old = {}
            if not opts.resume:
                raise InputError(f"{out} already holds a sweep: use --resume to continue it or choose another "
                                 f"folder")
            if old.get("digest") != plan.digest:
                raise InputError(f"{out}: the sweep there was started from another design (DoE, scenario or "
                                 f"settings changed); resume needs the same inputs", file=str(plan.spec.path))
        elif (out / "runs").is_dir() and any((out / "runs").iterdir()):
            raise InputError(f"{out}/runs is not empty and has no design.json: choose another folder")
        return _sweep(plan, out, design_path, t0, opts, executor)
    finally:
        lock.close()


def _lock(out: Path):
    """Hold ``DIR/.lock`` for the sweep: two sweeps writing one folder would mix their runs."""
    fh = open(out / ".lock", "w")  # noqa: SIM115 (held until the sweep ends)
    try:
        import fcntl

        fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except ImportError:  # not POSIX: no lock
        pass
    except OSError:
        fh.close()
        raise InputError(f"{out}: another cosim doe is running in this folder") from None
    return fh


def _write_design(plan: DoePlan, path: Path) -> None:
    write_json(path, {
        "doe": str(plan.spec.path), "title": plan.spec.title, "scenario": str(plan.scenario.path),
        "design": plan.spec.design, "seed": plan.spec.seed, "n": len(plan.runs), "digest": plan.digest,
        "base": plan.spec.base, "factors": [f.parameter for f in plan.spec.factors],
        "spreads": plan.spreads if plan.spec.design == "monte_carlo" else {},
        "analysis": plan.analysis, "motorization": plan.spec.motorization,
        "runs": [{"run": i, "parameters": r} for i, r in enumerate(plan.runs)]})


def _progress_bar(title: str, total: int, enabled: bool):
    if not enabled or not total:
        return None
    try:
        from tqdm import tqdm

        return tqdm(total=total, unit="run", desc=title[:30], mininterval=0.2)
    except Exception:
        return None


def _sweep(plan: DoePlan, out: Path, design_path: Path, t0: float, opts: DoeOptions,
           executor: Executor) -> DoeOutcome:
    if not design_path.exists():
        _write_design(plan, design_path)
    results: dict[int, dict] = {}
    todo, skipped = [], []
    for i in range(len(plan.runs)):
        prev = read_run(out, i) if opts.resume else None
        if prev is not None and prev["status"] in ("ok", "failed") and not (
                opts.retry_failed and prev["status"] == "failed"):
            results[i] = prev
            skipped.append(i)
        else:
            todo.append(i)
    timeout = opts.timeout
    if timeout is None and "timeout" in plan.spec.execution:
        timeout = float(plan.spec.execution["timeout"])
    bar = _progress_bar(plan.spec.title, len(todo), opts.progress)
    ran: list[int] = []
    tasks = make_tasks(plan, todo)

    def on_done(index: int, res) -> None:
        if isinstance(res, TaskFailure):
            res = failed_result(tasks[index], res)
        if res["status"] == "interrupted":  # not done: a resume runs it again
            return
        write_run(out, res)
        # as a resumed sweep reads it back from report.json: identical rows either way
        results[res["run_id"]] = json.loads(json.dumps(
            {k: res.get(k) for k in ("run_id", "status", "error", "report", "wall_time_s")}, default=json_default))
        ran.append(res["run_id"])
        cols, rows = summary_rows(plan, results)
        write_summary(out, cols, rows, summary_units(plan, results, cols))
        if bar is not None:
            bar.update(1)
            bar.set_postfix(failed=sum(1 for r in results.values() if r["status"] != "ok"))

    interrupted = False
    try:
        executor.run(opts.run, tasks, on_done, timeout=timeout, files=fmu_files(tasks))
    except KeyboardInterrupt:
        interrupted = True
    finally:
        executor.close()  # before the summary and figures: no worker left running
        if bar is not None:
            bar.close()
    cols, rows = summary_rows(plan, results)
    summary = write_summary(out, cols, rows, summary_units(plan, results, cols))
    bands, _, channels = layout(plan, results)
    sens = sensitivity(plan, rows, channels, bands)
    write_json(out / "sensitivity.json", sens)
    figs = []
    if opts.figures and not interrupted and any(r["status"] == "ok" for r in rows):
        figs = write_figures(plan, out, rows, channels, sens)
    n_ok = sum(1 for r in rows if r["status"] == "ok")
    n_failed = sum(1 for r in rows if r["status"] != "ok")
    wall = time.perf_counter() - t0
    rings = ringing_runs(results)
    write_json(out / "summary.json", {
        "title": plan.spec.title, "doe": str(plan.spec.path), "design": plan.spec.design, "runs": len(plan.runs),
        "done": len(rows), "ok": n_ok, "failed": n_failed, "failed_runs": [
            {"run": r["run"], "error": r.get("error")} for r in rows if r["status"] != "ok"],
        "ran_now": len(ran), "skipped": len(skipped), "wall_time_s": wall,
        "executor": executor.description, "interrupted": interrupted,
        "sensitivity": {k: sens[k] for k in ("status", "reason", "runs", "runs_planned", "main_effects")},
        "ringing": rings, "figures": [str(p.relative_to(out)) for p in figs]})
    return DoeOutcome(out, len(plan.runs), sorted(ran), skipped, n_ok, n_failed, wall, summary, sens, figs,
                      interrupted, rings)
