"""Model runs of a correlation: one scenario at a record's operating point, many parameter variants.

Each run starts at drive start (t = 0) and lasts the drive time before the record plus the
length asked for, so the model has settled exactly as long as the hardware had.  Its high-rate
interface loads are low-passed (zero-phase FIR at 0.45 fs_record) and kept; :meth:`ModelRunner.sample`
evaluates them at the record's instants shifted by the alignment delay.  Runs are cached by
their parameters and length, and run in parallel worker processes.
"""

from __future__ import annotations

import json
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from pathlib import Path

import numpy as np
from scipy import signal

from cosim.correlation.operating import OperatingPoint
from cosim.errors import InputError
from cosim.model.scenario import load_scenario, use_fmu_dir


def run_job(job: dict) -> dict:
    """Worker: run one model variant and return the recorded load channels (high rate)."""
    from cosim.engine.master import run_scenario

    sc = load_scenario(job["scenario"], job["overrides"])
    if job.get("fmu_dir"):
        use_fmu_dir(sc, Path(job["fmu_dir"]))
    res = run_scenario(sc, record=job["record"], decimation=1, progress=False)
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
    workers : parallel model runs (worker processes).
    """

    def __init__(self, scenario_path: Path, base_overrides: dict, channels: dict[str, str], op: OperatingPoint,
                 fmu_dir: Path | None = None, workers: int = 2):
        self.scenario_path = Path(scenario_path)
        self.base = dict(base_overrides)
        self.channels = channels
        self.op = op
        self.fmu_dir = fmu_dir
        self.workers = max(1, workers)
        self.cache: dict[str, dict] = {}
        self.runs = 0
        self.simulated_s = 0.0
        self._pool: ProcessPoolExecutor | None = None

    @staticmethod
    def _key(params: dict, duration: float) -> str:
        return json.dumps(sorted(params.items()), default=str) + f"@{duration:.6f}"

    def _job(self, params: dict, duration: float) -> dict:
        over = {**self.base, **params, "experiment.stop": self.op.drive_time + duration + 0.1,
                "experiment.start": 0.0}
        return {"scenario": str(self.scenario_path), "overrides": over, "record": list(self.channels.values()),
                "fmu_dir": str(self.fmu_dir) if self.fmu_dir else None}

    def run_many(self, variants: list[dict], duration: float) -> list[dict]:
        """Run (or take from the cache) every variant for ``duration`` s of record."""
        keys = [self._key(v, duration) for v in variants]
        uniq = {k: v for k, v in zip(keys, variants, strict=True) if k not in self.cache}
        if uniq:
            jobs = [self._job(v, duration) for v in uniq.values()]
            if self.workers > 1 and len(jobs) > 1:
                if self._pool is None:
                    self._pool = ProcessPoolExecutor(max_workers=self.workers, mp_context=get_context("spawn"))
                results = list(self._pool.map(run_job, jobs))
            else:
                results = [run_job(j) for j in jobs]
            for k, r in zip(uniq, results, strict=True):
                if "error" in r:
                    raise InputError(f"model run failed: {r['error']}")
                self.cache[k] = self._condition(r)
                self.runs += 1
                self.simulated_s += self.op.drive_time + duration
        return [self.cache[k] for k in keys]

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
        if self._pool is not None:
            self._pool.shutdown(cancel_futures=True)
            self._pool = None
