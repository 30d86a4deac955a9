"""Model runs of a correlation: one scenario at a record's operating point, many parameter variants.

Each run starts at drive start (t = 0) and lasts the drive time before the record plus the
length asked for, so the model has settled exactly as long as the hardware had.  Its high-rate
interface loads are low-passed (zero-phase FIR at 0.45 fs_record) and kept; :meth:`ModelRunner.sample`
evaluates them at the record's instants shifted by the alignment delay.  Runs are cached by
their parameters and length, and run on the platform's one executor (:mod:`cosim.doe.executors`):
local worker processes, or a dask scheduler (``Settings.scheduler``), with its crash handling (a
worker that dies fails the run with the signal instead of breaking every run in flight).  A dask
worker must see the scenario, its parameter sets and the FMUs at the same paths (same checkout or
a shared file system).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from scipy import signal

from cosim.correlation.operating import OperatingPoint
from cosim.doe.executors import Executor, TaskFailure, make_executor, run_all
from cosim.doe.worker_env import WorkerEnv
from cosim.errors import InputError
from cosim.model.scenario import apply_overrides, load_scenario, on_step_grid, use_fmu_dir


def run_job(job: dict, env: WorkerEnv | None = None) -> dict:
    """Worker: run one model variant and return the recorded load channels (high rate).

    ``env``: the worker's environment (its FMU extraction cache); None in the calling process."""
    from cosim.pipeline import simulate

    over = dict(job["overrides"])
    stop = over.pop("experiment.stop", None)  # the record's end: put on the step grid (the steps the engine runs)
    sc = load_scenario(job["scenario"], over)
    if stop is not None:
        apply_overrides(sc, {"experiment.stop": on_step_grid(sc.experiment.start, stop, sc.experiment.step)})
    if job.get("fmu_dir"):
        use_fmu_dir(sc, Path(job["fmu_dir"]))
    res = simulate(sc, record=job["record"], decimation=1, progress=False,
                   extract=env.extract if env is not None else None)
    if not res.completed:
        return {"error": res.error}
    return {"time": res.time, "data": {c: res.column(c) for c in job["record"]}}


class ModelRunner:
    """Runs the model at an operating point with parameter variants; caches results.

    Parameters
    ----------
    scenario_path : the model scenario (TOML).
    base_overrides : ``{"unit.param": value}`` of the operating point.
    channels : record channel -> recorded model column (``loads.Tz``).
    op : the record's operating point.
    fmu_dir : take the FMUs from this folder.
    workers : parallel model runs (local worker processes; 1: in this process).
    scheduler : ``tcp://HOST:PORT`` of a dask.distributed scheduler that runs every model run instead.
    """

    def __init__(self, scenario_path: Path, base_overrides: dict, channels: dict[str, str], op: OperatingPoint,
                 fmu_dir: Path | None = None, workers: int = 2, scheduler: str | None = None):
        self.scenario_path = Path(scenario_path)
        self.base = dict(base_overrides)
        self.channels = channels
        self.op = op
        self.fmu_dir = fmu_dir
        self.workers = max(1, workers)
        self.scheduler = scheduler
        self.cache: dict[str, dict] = {}
        self.runs = 0
        self.simulated_s = 0.0
        self._executor: Executor | None = None  # started at the first batch that needs it
        self._shared: ModelRunner | None = None  # the runner whose executor this one uses (a test campaign)

    @staticmethod
    def _key(params: dict, duration: float) -> str:
        return json.dumps(sorted(params.items()), default=str) + f"@{duration:.6f}"

    def _job(self, params: dict, duration: float) -> dict:
        over = {**self.base, **params, "experiment.stop": self.op.drive_time + duration + 0.1,
                "experiment.start": 0.0}
        return {"scenario": str(self.scenario_path), "overrides": over, "record": list(self.channels.values()),
                "fmu_dir": str(self.fmu_dir) if self.fmu_dir else None}

    def run_many(self, variants: list[dict], duration: float, beside: list[tuple[dict, float]] = ()) -> list[dict]:
        """Run (or take from the cache) every variant for ``duration`` s of record.

        ``beside``: ``(params, duration)`` runs to make in the same batch and cache, for a later call
        (a single run leaves the other workers idle: the runs the next phase will need fill them)."""
        run_batch([(self, v, duration) for v in variants] + [(self, v, d) for v, d in beside])
        return [self.cache[self._key(v, duration)] for v in variants]

    def share_executor(self, owner: ModelRunner) -> None:
        """Run this runner's batches on ``owner``'s executor (the records of a test campaign share the
        workers; :func:`run_batch` puts runs of several runners into one batch)."""
        self._shared = owner

    def executor(self, jobs: int) -> Executor | None:
        """The executor for a batch of ``jobs`` runs, started at the first batch that needs it; None: run
        in this process (one run, or one worker: no worker to start or to ship the arrays back from)."""
        if self._shared is not None:
            return self._shared.executor(jobs)
        if not (self.scheduler or (self.workers > 1 and jobs > 1)):
            return None
        if self._executor is None:
            self._executor = make_executor(self.workers, self.scheduler)
        return self._executor

    def _condition(self, r: dict) -> dict:
        t = r["time"]
        fs_model = 1.0 / float(np.median(np.diff(t)))
        cutoff = 0.45 * self.op.fs
        ntaps = int(min(801, max(101, 8 * fs_model / cutoff))) | 1
        b = signal.firwin(ntaps, cutoff, fs=fs_model)
        out = {}
        for ch, col in self.channels.items():
            x = r["data"][col]
            pad = min(len(x) - 1, 3 * ntaps)
            out[ch] = signal.filtfilt(b, [1.0], x, padlen=pad)
        return {"time": t, "data": out}

    def sample(self, result: dict, record_time: np.ndarray, delay: float = 0.0) -> dict[str, np.ndarray]:
        """Model channels at drive time ``drive_time + record_time - delay``."""
        tq = self.op.drive_time + record_time - delay
        return {ch: np.interp(tq, result["time"], x) for ch, x in result["data"].items()}

    def close(self) -> None:
        """Stop the executor's workers (a run in flight is killed); a shared executor is its owner's to stop."""
        if self._executor is not None:
            self._executor.close()
            self._executor = None


def run_batch(requests: list[tuple[ModelRunner, dict, float]]) -> None:
    """Run every ``(runner, params, duration)`` not yet in its runner's cache, in one batch on the first
    runner's executor (runners of one campaign share it, :meth:`ModelRunner.share_executor`), and cache
    the results.  A run asked twice is made once."""
    uniq: dict[tuple[int, str], tuple[ModelRunner, dict, float]] = {}
    for runner, params, duration in requests:
        key = (id(runner), runner._key(params, duration))
        if key[1] not in runner.cache and key not in uniq:
            uniq[key] = (runner, params, duration)
    if not uniq:
        return
    jobs = [r._job(v, d) for r, v, d in uniq.values()]
    executor = requests[0][0].executor(len(jobs))
    results = run_all(executor, run_job, jobs) if executor is not None else [run_job(j) for j in jobs]
    for (_, k), (runner, _, duration), r in zip(uniq, uniq.values(), results, strict=True):
        if isinstance(r, TaskFailure):
            raise InputError(f"model run failed: {r.message}")
        if "error" in r:
            raise InputError(f"model run failed: {r['error']}")
        runner.cache[k] = runner._condition(r)
        runner.runs += 1
        runner.simulated_s += runner.op.drive_time + duration
