"""``cosim predict``: carry correlations to the flight scenario, run the nominal and the samples, report.

:func:`predict` checks everything before any run (the correlation folders, the flight scenario,
every carried parameter against the flight unit's FMU, the friction laws, the sample count), writes
``DIR/flight_scenario.toml``, runs its nominal through :func:`cosim.pipeline.run_to_folder` into
``DIR/nominal`` (the normal flight report, as ``cosim run``), then the samples of the uncertain
factors through the DoE's executor (:func:`cosim.doe.executors.make_executor`: local processes or a
dask scheduler) and the DoE's run function (:func:`cosim.doe.plan.execute_run`, which goes through
:mod:`cosim.pipeline`), and writes ``prediction.json``, ``prediction.md``, ``samples.json`` and
the figures.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from cosim.errors import CosimError, InputError

DEFAULT_SAMPLES = 16  # a multiple of the two levels of each friction law; about 3 min on one core


@dataclass
class PredictOptions:
    """How a prediction runs (``cosim predict`` options).

    Attributes
    ----------
    samples : sample runs of the uncertain factors (at least 2).
    workers : local worker processes of the samples (None: the CPU count; 0: in this process).
    scheduler : ``tcp://HOST:PORT`` of a dask.distributed scheduler instead of local processes.
    stop : s, the stop time of every run (None: the flight scenario's).
    seed : seed of the Latin hypercube.
    progress : progress bars.
    figures : write the figures (the nominal run's and the prediction's).
    fmu_dir : take the flight scenario's FMUs from this folder (same file names).
    friction_laws : sample the units' friction-law alternatives (False: the flight scenario's laws).
    """

    samples: int = DEFAULT_SAMPLES
    workers: int | None = 2
    scheduler: str | None = None
    stop: float | None = None
    seed: int = 0
    progress: bool = True
    figures: bool = True
    fmu_dir: str | Path | None = None
    friction_laws: bool = True


@dataclass
class Prepared:
    """The checked inputs of a prediction: the carry, the factors and the samples; then (:func:`write_scenario`)
    the written flight scenario that every run loads and its analysis settings."""

    correlations: list
    flight_path: Path
    seed: int
    stop: float | None
    carry: object
    flight: object  # the flight scenario with the carried values (in memory)
    factors: list
    draws: list[dict]
    scenario: object = None  # loaded from DIR/flight_scenario.toml
    settings: tuple | None = None


def prepare(correlation_dirs: Sequence[str | Path], flight: str | Path, options: PredictOptions) -> Prepared:
    """Read and check every input and draw the samples; nothing is written, nothing runs.

    Raises
    ------
    InputError
        A missing or malformed correlation, a flight scenario that does not load, a parameter the
        flight unit does not have, a bad sample count, stop time or seed.
    """
    from cosim.doe.spec import datasheet_spreads
    from cosim.model.scenario import apply_overrides, load_scenario, use_fmu_dir
    from cosim.prediction.carry import carry_to_flight, read_correlation
    from cosim.prediction.uncertainty import draw, uncertain_factors

    if options.samples < 2:
        raise InputError(f"--samples {options.samples}: a 5-95 % range needs at least 2 sample runs")
    if options.stop is not None and not options.stop > 0:
        raise InputError(f"--stop {options.stop}: must be a positive time in s")
    if options.seed < 0:
        raise InputError(f"--seed {options.seed}: must be a non-negative integer")
    cors = [read_correlation(d) for d in correlation_dirs]
    fpath = Path(flight)
    sc = load_scenario(fpath, {"experiment.stop": options.stop} if options.stop is not None else None)
    if options.fmu_dir:
        use_fmu_dir(sc, Path(options.fmu_dir))
    carry = carry_to_flight(cors, sc)
    spreads = datasheet_spreads(sc)
    apply_overrides(sc, carry.overrides())
    factors = uncertain_factors(sc, carry, spreads, options.friction_laws)
    return Prepared(cors, fpath, options.seed, options.stop, carry, sc, factors,
                    draw(factors, options.samples, options.seed))


def write_scenario(prep: Prepared, out_dir: Path) -> Path:
    """Write ``out_dir/flight_scenario.toml`` and load it back as the scenario of every run."""
    from cosim.analysis.report import analysis_settings
    from cosim.model.scenario import load_scenario
    from cosim.prediction.flight_file import write_flight_scenario

    written = write_flight_scenario(prep.flight, prep.carry, out_dir / "flight_scenario.toml", prep.stop)
    prep.scenario = load_scenario(written)
    prep.settings = analysis_settings(prep.scenario.analysis, prep.scenario.path.parent)
    return written


def _lock(out: Path):
    """Hold ``DIR/.predict.lock``: two predictions writing one folder would mix their files."""
    import fcntl

    fh = open(out / ".predict.lock", "w")  # noqa: SIM115 (held until the prediction ends)
    try:
        fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        fh.close()
        raise InputError(f"{out}: another cosim predict is writing this folder") from None
    return fh


def _bar(total: int, enabled: bool):
    if not enabled:
        return None
    try:
        from tqdm import tqdm

        return tqdm(total=total, unit="run", desc="flight samples", mininterval=0.2)
    except Exception:
        return None


def run_samples(prep: Prepared, options: PredictOptions, executor) -> list[dict]:
    """Every sample through the executor (:func:`cosim.doe.plan.execute_run`), in sample order."""
    from cosim.doe.executors import TaskFailure
    from cosim.doe.plan import execute_run, fmu_files

    tasks = [{"run_id": i, "values": v, "scenario": prep.scenario, "analysis": prep.settings, "motorization": None,
              "spreads": None} for i, v in enumerate(prep.draws)]
    results: list[dict | None] = [None] * len(tasks)
    bar = _bar(len(tasks), options.progress)

    def done(i: int, res) -> None:
        if isinstance(res, TaskFailure):
            res = {"run_id": i, "status": "failed", "error": res.message, "report": None, "spectra": None,
                   "wall_time_s": None}
        results[i] = res
        if bar is not None:
            bar.update(1)

    try:
        executor.run(execute_run, tasks, done, files=fmu_files(tasks))
    finally:
        if bar is not None:
            bar.close()
    return [r for r in results if r is not None]


def predict(correlation_dirs: Sequence[str | Path], flight: str | Path, out_dir: str | Path,
            options: PredictOptions | None = None) -> dict:
    """Carry the correlations to ``flight``, run the nominal and the samples, write the prediction.

    Parameters
    ----------
    correlation_dirs : folders written by ``cosim correlate``.
    flight : the flight scenario TOML (e.g. ``scenarios/septa24_flight_microstep.toml``).
    out_dir : output folder: ``flight_scenario.toml``, ``nominal/``, ``prediction.json/.md``,
        ``samples.json``, ``prediction_CH.png``.
    options : :class:`PredictOptions`.

    Returns
    -------
    dict
        The prediction (``prediction.json``).

    Raises
    ------
    InputError
        Bad input, before any run (:func:`prepare`).
    CosimError
        The nominal run failed (its results up to the failure are in ``DIR/nominal``).
    KeyboardInterrupt
        Ctrl-C: the nominal's results are kept (``DIR/nominal``), no prediction is written.
    """
    from cosim.doe.executors import make_executor
    from cosim.pipeline import analyse, run_to_folder
    from cosim.prediction.report import build_prediction, write_outputs

    opts = options or PredictOptions()
    t0 = time.perf_counter()
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise InputError("the output is not a folder", file=str(out))
    prep = prepare(correlation_dirs, flight, opts)  # every check before anything is written or run
    out.mkdir(parents=True, exist_ok=True)
    lock = _lock(out)
    try:
        write_scenario(prep, out)
        executor = make_executor(opts.workers, opts.scheduler, max_tasks=len(prep.draws))
        try:
            t1 = time.perf_counter()
            done = run_to_folder(prep.scenario, out / "nominal", figures=opts.figures, progress=opts.progress)
            if done.result.stop_reason == "interrupted":
                raise KeyboardInterrupt
            if not done.result.completed:
                raise CosimError(f"the nominal flight run stopped: {done.result.error} (results in {done.folder})")
            t2 = time.perf_counter()
            nominal_spectra = analyse(done.result, prep.settings, spectra=True).spectra
            samples = run_samples(prep, opts, executor)
        finally:
            executor.close()
        t3 = time.perf_counter()
        pred = build_prediction(prep, done, nominal_spectra, samples, {
            "checks_s": t1 - t0, "nominal_s": t2 - t1, "samples_s": t3 - t2, "total_s": time.perf_counter() - t0,
            "executor": executor.description})
        write_outputs(pred, prep, samples, nominal_spectra, out, figures=opts.figures)
        return pred
    finally:
        lock.close()
