"""The plan of a sweep: base scenario + design (:func:`plan_doe`), its tasks, and one run (:func:`execute_run`).

:func:`make_tasks` gives one self-contained task per run (scenario object with its parameter sets,
resolved analysis settings, the requirement loaded), so a remote dask worker needs only the FMUs,
which the executor ships.  :func:`execute_run` runs in a worker: overrides, the static motorization
analysis, then the run and its analysis through :mod:`cosim.pipeline`.
"""

from __future__ import annotations

import copy
import difflib
import hashlib
import json
import os
import socket
import time
from dataclasses import dataclass, field
from pathlib import Path

from cosim.doe.design import build_design
from cosim.doe.executors import TaskFailure
from cosim.doe.spec import DoeSpec, datasheet_spreads, is_number, load_doe
from cosim.doe.worker_env import WorkerEnv
from cosim.errors import InputError
from cosim.model.scenario import Scenario, apply_overrides, find_line, load_scenario, use_fmu_dir


@dataclass
class DoePlan:
    """A planned sweep: what :func:`plan_doe` gives (``digest``: of everything the results depend on)."""

    spec: DoeSpec
    scenario: Scenario  # base scenario with the [base] overrides applied
    runs: list[dict]
    spreads: dict[str, float]
    analysis: dict  # merged settings: bands, requirement (absolute path), settle_time, channels, metric
    digest: str
    varying: list[str] = field(default_factory=list)  # parameters that change between runs
    units: dict[str, str] = field(default_factory=dict)  # varying parameter -> unit its FMU declares

    @property
    def factor_names(self) -> list[str]:
        return self.varying

    def settings(self) -> tuple:
        """``(bands, requirement, settle_time, channels)`` of the analysis (requirement loaded)."""
        return resolved_settings(self.analysis)


def resolved_settings(analysis: dict) -> tuple:
    """``(bands, requirement, settle_time, channels)`` of a plan's merged analysis settings."""
    from cosim.analysis.report import analysis_settings

    return analysis_settings({k: v for k, v in analysis.items() if k != "metric"}, Path("/"))


def _fmu_variables(path: Path) -> dict | None:
    """name -> (typed start value or None, causality, type, unit or None, min or None, max or None) of an
    FMU; None if it cannot be read (the hardened reader's error is raised again, with its reason, when a
    run loads the unit)."""
    from cosim.fmi.description import read_description, variable_unit
    from cosim.fmi.unit import declared_bound

    try:
        desc = read_description(path)
    except InputError:
        return None
    return {v.name: (desc.starts.get(v.name), v.causality, v.type, variable_unit(v),
                     declared_bound(getattr(v, "min", None)), declared_bound(getattr(v, "max", None)))
            for v in desc.md.modelVariables}


def check_ranges(spec, runs: list[dict], variables) -> None:
    """Every run's value of a parameter within the FMU's declared min/max, before any run (a level of
    -3 A peak current would otherwise run "ok" and enter the sensitivity ranking)."""
    lines = {f.parameter: f.line for f in spec.factors}
    for i, r in enumerate(runs):
        for p, value in r.items():
            unit, name = p.split(".", 1)
            var = variables(unit) if unit != "experiment" else None
            if not var or name not in var or isinstance(value, bool) or not isinstance(value, int | float):
                continue
            lo, hi = var[name][4], var[name][5]
            if (lo is not None and value < lo) or (hi is not None and value > hi):
                rng = f"[{'-inf' if lo is None else f'{lo:g}'}, {'inf' if hi is None else f'{hi:g}'}]"
                raise InputError(f"factor {p}: run {i} sets {value!r}, outside the declared range {rng} of "
                                 f"{name} in the unit's FMU", file=str(spec.path), line=lines.get(p))


def plan_doe(path: str | Path, fmu_dir: str | Path | None = None, overrides: dict | None = None) -> DoePlan:
    """Load the DoE file and its base scenario, check every factor, and generate the runs.

    Parameters
    ----------
    path : the DoE file.
    fmu_dir : take the FMUs from this folder (same file names).
    overrides : ``{"unit.param" | "experiment.key": value}`` applied after ``[base]``.

    Raises
    ------
    InputError
        Naming the file and line of a factor the base scenario does not have, and every other problem.
    """
    spec = load_doe(path)
    base_over = dict(spec.base)
    base_over.update(overrides or {})
    sc = load_scenario(spec.scenario_path)
    if fmu_dir:
        use_fmu_dir(sc, Path(fmu_dir))
    try:
        apply_overrides(sc, base_over)
    except InputError as exc:
        raise InputError(f"[base]: {exc}", file=str(spec.path)) from None
    md_cache: dict[str, dict | None] = {}

    def variables(unit: str):
        if unit not in md_cache:
            md_cache[unit] = _fmu_variables(sc.units[unit].fmu)
        return md_cache[unit]

    def check_param(p: str, line: int | None, what: str) -> None:
        unit, name = p.split(".", 1)
        if unit == "experiment":
            if what != "[base]":
                raise InputError(f"{what}: {p!r}: experiment settings cannot be varied", file=str(spec.path),
                                 line=line)
            return
        if unit not in sc.units:
            close = difflib.get_close_matches(unit, sc.units, n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            raise InputError(f"{what}: {p!r}: the base scenario has no unit {unit!r}{hint}", file=str(spec.path),
                             line=line)
        var = variables(unit)
        if var is not None and name not in var:
            close = difflib.get_close_matches(name, var, n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            raise InputError(f"{what}: unit {unit!r} ({sc.units[unit].fmu.name}) has no variable {name!r}{hint}",
                             file=str(spec.path), line=line)

    for k in spec.base:
        check_param(k, find_line(spec.text, "base", k.split(".", 1)[-1]), "[base]")
    for f in spec.factors:
        check_param(f.parameter, f.line, f"factor {f.parameter}")
    spreads = datasheet_spreads(sc) if spec.mc["datasheet_spreads"] else {}
    spreads.update(spec.mc["spreads"])
    for p in spec.mc["spreads"]:
        check_param(p, find_line(spec.text, "monte_carlo", "spreads", p), "[monte_carlo] spreads")

    def nominal_of(p: str):
        unit, name = p.split(".", 1)
        if name in sc.units[unit].parameters:
            return sc.units[unit].parameters[name]
        var = variables(unit)
        if var is None or name not in var:
            raise InputError(f"no nominal value for {p!r}", file=str(spec.path))
        return var[name][0]

    for f in spec.factors:
        if f.distribution == "normal" and f.mean is None:
            v = nominal_of(f.parameter)
            if not is_number(v):
                raise InputError(f"factor {f.parameter}: nominal value {v!r} is not a number", file=str(spec.path),
                                 line=f.line)
    runs = build_design(spec, nominal_of, spreads if spec.design == "monte_carlo" else None)
    check_ranges(spec, runs, variables)
    # analysis settings: the scenario's [analysis], then the DoE's
    settings = dict(sc.analysis)
    if isinstance(settings.get("requirement"), str):
        settings["requirement"] = str((sc.path.parent / settings["requirement"]).resolve())
    settings.update(spec.analysis)
    # a --set analysis.KEY of the command line overrides the DoE file's [analysis] too
    settings.update({k.split(".", 1)[1]: sc.analysis[k.split(".", 1)[1]] for k in (overrides or {})
                     if k.startswith("analysis.")})
    settings.setdefault("metric", "peak")
    try:
        resolved_settings(settings)
    except InputError as exc:
        raise InputError(f"[analysis]: {exc}", file=str(spec.path)) from None
    varying = []
    for r in runs:
        for p in r:
            if p not in varying:
                varying.append(p)
    units = {}
    for p in varying:
        unit, name = p.split(".", 1)
        declared = (variables(unit) or {}).get(name) if unit in sc.units else None
        if declared is not None and declared[3]:
            units[p] = declared[3]
    digest = hashlib.sha256(json.dumps({
        "runs": runs, "base": {k: repr(v) for k, v in base_over.items()}, "scenario": sc.text,
        "scenario_path": str(sc.path), "analysis": settings, "motorization": spec.motorization,
        "spreads": spreads}, sort_keys=True, default=repr).encode()).hexdigest()
    return DoePlan(spec, sc, runs, spreads, settings, digest, varying, units)


def make_tasks(plan: DoePlan, ids: list[int]) -> list[dict]:
    """One task per run: everything a worker needs, files included (the requirement is loaded here,
    the parameter sets are in the scenario), so a remote dask worker needs only the FMUs."""
    resolved = plan.settings()
    source = plan.scenario.settle_source
    if "settle_time" in plan.spec.analysis and source != "--set":
        source = "DoE file [analysis]"
    return [{"run_id": i, "values": plan.runs[i], "scenario": plan.scenario, "analysis": resolved,
             "settle_source": source, "motorization": plan.spec.motorization, "spreads": plan.spreads} for i in ids]


def fmu_files(tasks: list[dict]) -> list[Path]:
    """The FMU files the tasks' units use (shipped to dask workers)."""
    return list(dict.fromkeys(spec.fmu for t in tasks[:1] for spec in t["scenario"].units.values()))


def execute_run(task: dict, env: WorkerEnv | None = None) -> dict:
    """Run one point of the design and analyse it; never raises (errors become a failed status).

    Parameters
    ----------
    task : one of :func:`make_tasks`.
    env : the worker's environment: FMU extraction cache and shipped files (None: this process,
        plain extraction).

    Returns
    -------
    dict
        ``run_id``, ``status`` (ok, failed, interrupted), ``error``, ``report`` (parameters,
        motorization, run result, analysis), ``spectra``, ``worker`` (host:pid), ``wall_time_s``.
    """
    from cosim.pipeline import analyse, simulate

    t0 = time.perf_counter()
    run_id = task["run_id"]
    out = {"run_id": run_id, "status": "failed", "error": None, "report": None, "spectra": None,
           "worker": f"{socket.gethostname()}:{os.getpid()}"}
    report: dict = {"run": run_id, "parameters": task["values"]}
    try:
        sc = copy.deepcopy(task["scenario"])
        if env is not None:  # on a worker that does not see the scenario's FMU files: the shipped bytes
            for spec in sc.units.values():
                spec.fmu = env.local(spec.fmu)
        apply_overrides(sc, task["values"])
        from cosim.analysis.provenance import provenance

        report["provenance"] = provenance(sc)  # what made this run: overrides, settle time, versions, FMU SHA-256
        report["provenance"]["settle_time"] = {"value": task["analysis"][2], "unit": "s",
                                               "source": task.get("settle_source", "default")}
        if task.get("motorization") is not None:
            from cosim.analysis.motorization import analyze_scenario

            try:
                mres = analyze_scenario(sc, task.get("spreads"), task["motorization"])
                report["motorization"] = mres.to_dict() if mres is not None else None
            except InputError:
                raise
            except Exception as exc:  # the analysis of a strange unit set must not lose the run
                report["motorization"] = {"error": f"{type(exc).__name__}: {exc}"}
        res = simulate(sc, progress=False, extract=env.extract if env is not None else None)
        report["result"] = {"completed": res.completed, "stop_reason": res.stop_reason, "steps": res.steps,
                            "error": res.error}
        if res.stop_reason in ("interrupted", "terminated"):
            out["status"] = "interrupted"
            out["error"] = res.error
        elif not res.completed:
            out["error"] = res.error
        else:
            ana = analyse(res, task["analysis"], spectra=True)
            report["analysis"], out["spectra"] = ana.report, ana.spectra
            out["status"] = "ok"
    except Exception as exc:
        out["error"] = f"{type(exc).__name__}: {exc}"
    out["report"] = report
    out["wall_time_s"] = time.perf_counter() - t0
    return out


def failed_result(task: dict, failure: TaskFailure) -> dict:
    """The failed run of a task that gave no result (worker died, timed out, dask gave up)."""
    return {"run_id": task["run_id"], "status": "failed",
            "report": {"run": task["run_id"], "parameters": task["values"]}, "error": failure.message,
            "spectra": None, "wall_time_s": None, "worker": None}
