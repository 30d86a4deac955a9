"""One run of a scenario: run -> write results -> analyse -> report (docs/architecture.md section 2).

Used by ``cosim run`` (:func:`run_to_folder`: results files, ``report.json``, figures) and by each
run of a DoE (:func:`simulate` then :func:`analyse`, whose report and spectra the sweep writes into
its run folder).  Both pick the channels here (:func:`pick_channels`) and apply the scenario's
settle time the same way (:func:`cosim.analysis.spectra.analyze`), so a DoE run and ``cosim run`` of
the same scenario give the same analysis; ``cosim run`` hands them to
:func:`cosim.analysis.report.write_analysis`, which also writes the figures and ``report.json``.
``cosim run`` writes through an :class:`cosim.analysis.output_dir.OutputFolder`: staged beside the
output folder, locked, renamed into place when complete (never a folder that mixes two runs).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cosim.analysis import json_out
from cosim.errors import InputError

MIN_SAMPLES = 16  # fewer samples cannot give a spectrum (cosim.analysis.spectra.analyze)


def simulate(scenario, *, record: list[str] | None = None, decimation: int | None = None,
             progress: bool | None = False, extract: Callable[[Path], Path] | None = None, sink=None):
    """Run ``scenario`` and return its :class:`cosim.engine.master.RunResult` (units always freed).

    Parameters
    ----------
    scenario : a loaded :class:`cosim.model.scenario.Scenario` (overrides applied).
    record, decimation : columns to record and their decimation (None: the scenario's).
    progress : progress bar (None: the scenario's setting).
    extract : extraction of the FMU archives (``Path -> folder``) for every unit, e.g. a worker's
        cache; None: :func:`cosim.fmi.archive.safe_extract`.
    sink : a :class:`cosim.engine.observers.stream.RowSink` that receives the rows while the run goes.
    """
    from cosim.engine.master import Master
    from cosim.model.system import System

    system = System(scenario)
    if extract is not None:
        for unit in system.units.values():  # before the master instantiates them
            unit.extract = extract
    master = Master(system, record=record, decimation=decimation, progress=progress, sink=sink)
    try:
        return master.run()
    finally:
        master.free()


def channel_units(result, channels) -> dict[str, str | None]:
    """The unit of each analysed channel (``Tz`` or a column name) as the FMU of its column declares it."""
    out = {}
    for ch in channels:
        col = ch if ch in result.columns else next((c for c in result.columns if c.rsplit(".", 1)[-1] == ch), None)
        out[ch] = result.units.get(col) if col is not None else None
    return out


def pick_channels(columns: list[str], data: np.ndarray, wanted: list[str] | None) -> dict[str, np.ndarray]:
    """The load channels to analyse: the interface loads (``loads.Tz`` -> ``Tz``), or ``wanted``
    (short load names such as ``Tz`` or recorded column names)."""
    from cosim.analysis.report import load_channels_of

    auto = load_channels_of(columns, data, None)
    if not wanted:
        return auto
    out = {}
    for w in wanted:
        if w in auto:
            out[w] = auto[w]
        elif w in columns:
            out.update(load_channels_of(columns, data, [w]))
        else:
            raise InputError(f"analysis.channels: no recorded channel {w!r} (recorded: {', '.join(columns)})")
    return out


@dataclass
class Analysis:
    """What :func:`analyse` gives.

    Attributes
    ----------
    report : per channel rms, lines, bands, verdicts and ``meta`` (JSON-ready: no arrays).
    spectra : ``{channel: (frequency Hz float64, amplitude float32)}`` up to the highest band edge,
        when asked.
    """

    report: dict
    spectra: dict[str, tuple[np.ndarray, np.ndarray]] | None = None


def analyse(result, settings: tuple, *, spectra: bool = False) -> Analysis:
    """Micro-vibration analysis of a run's load channels, in memory (a DoE run).

    Parameters
    ----------
    result : the run (what was recorded, complete or not).
    settings : ``(bands, requirement, settle_time s, channels)`` of
        :func:`cosim.analysis.report.analysis_settings`.
    spectra : also return the amplitude spectra up to the highest band edge (the DoE's overlays).

    Raises
    ------
    InputError
        When the run recorded no load channel, or too few samples after the settle time.
    """
    from cosim.analysis.ringing import stationarity
    from cosim.analysis.spectra import analyze, channel_results, strip_spectra, uniform_channels

    bands, requirement, settle, wanted = settings
    channels = pick_channels(result.columns, result.data, wanted)
    if not channels:
        raise InputError("the run recorded no load channel (Fx, Fy, Fz, Tx, Ty, Tz) to analyse")
    time_, channels = uniform_channels(result.time, channels)  # variable step (ECCO): resample
    # a run not longer than twice its settle time is analysed over its second half and its verdicts
    # are "not evaluated" (cosim.analysis.spectra.analyze); so are those of a run that stopped early
    units = channel_units(result, channels)
    full = analyze(time_, channels, bands, requirement, settle, stopped_early(result), units=units)
    kept = None
    if spectra:
        f_max = max(hi for _, hi in bands) if bands else None
        kept = {}
        for ch, r in channel_results(full).items():
            f_a, a = r["_spectra"][0], r["_spectra"][1]
            sel = f_a <= f_max if f_max else slice(None)
            kept[ch] = (np.asarray(f_a[sel], dtype=np.float64), np.asarray(a[sel], dtype=np.float32))
    report = strip_spectra(full)
    # the ringing check of the analysed window, as cosim run's report.json has it (meta.warnings)
    report["meta"].update(stationarity(time_, channels, bands, full["meta"]["settle_time_s"], units=units))
    return Analysis(report, kept)


def stopped_early(result, stop: float | None = None) -> str | None:
    """Why a run's verdicts cannot be trusted: it stopped before its stop time (None if complete)."""
    if result.completed:
        return None
    of = f" of {stop:g} s" if stop is not None else ""
    return f"the run stopped early ({result.stop_reason}) at {result.time[-1]:.4g} s{of}"


def can_analyse(result) -> bool:
    """Whether a run has load channels and enough samples for :func:`analyse`."""
    from cosim.analysis.report import load_channels_of

    return bool(load_channels_of(result.columns, result.data, None)) and len(result.time) >= MIN_SAMPLES


@dataclass
class FolderRun:
    """What :func:`run_to_folder` gives: the run, its metadata and its report (``report.json``)."""

    result: object
    meta: dict
    report: dict
    folder: Path | None = None  # where the results are (``NAME.incomplete`` for an early stop beside a complete run)


def run_to_folder(scenario, out_dir: Path, *, analysis: bool = True, figures: bool = True,
                  progress: bool | None = None, extract: Callable[[Path], Path] | None = None,
                  on_figure: Callable[[Path], None] | None = None) -> FolderRun:
    """Run ``scenario`` and write ``results.csv``, ``.mat``, ``.meta.json``, ``report.json`` and figures.

    A run that stopped early (unit failure, Ctrl-C) is written and analysed up to where it stopped,
    so what was recorded can be looked at; a run without load channels or with fewer than 16
    samples gets a ``report.json`` with its metadata only.  Both files record what made the run
    (:func:`cosim.analysis.provenance.provenance`: overrides, settle time, versions, FMU SHA-256).
    The spectra's lines are labelled with the drive orders of the scenario's SADE
    (:func:`cosim.analysis.drive_orders.scenario_drive`); ``on_figure`` is called with each figure's
    path (in the staging folder) once it is written.

    Raises
    ------
    InputError
        Before the run: bad analysis settings, an override of a variable a unit's FMU does not
        have, an output path that cannot be used.
    """
    from cosim.analysis.drive_orders import scenario_drive
    from cosim.analysis.output_dir import OutputFolder
    from cosim.analysis.provenance import provenance
    from cosim.analysis.report import analysis_settings, write_analysis
    from cosim.analysis.results import CsvStream, write_results

    bands, requirement, settle, wanted = analysis_settings(scenario.analysis, scenario.path.parent)
    made_of = provenance(scenario)  # reads the overridden units' FMUs: a variable they lack is refused now
    with OutputFolder(out_dir) as staged:  # checked (path, writable, not locked) before the run
        # the rows go to the staged results.csv as they are recorded: a SIGKILL leaves them, marked INCOMPLETE
        stream = CsvStream(staged.path / "results.csv")
        result = simulate(scenario, progress=progress if progress is not None else scenario.experiment.progress,
                          extract=extract, sink=stream)
        meta = write_results(result, scenario, staged.path, made_of, streamed=stream)
        report: dict = {"run": meta}
        if analysis and can_analyse(result):
            channels = pick_channels(result.columns, result.data, wanted)
            # the analysis layer writes report.json and the figures (what analyse computes, plus files)
            report = write_analysis(result.time, channels, staged.path, bands, requirement, settle,
                                    figures=figures, title=scenario.path.stem, name="report.json",
                                    extra={"run": meta}, not_evaluated=stopped_early(result, scenario.experiment.stop),
                                    drive=scenario_drive(scenario) if figures else None, on_figure=on_figure,
                                    units=channel_units(result, channels))
        else:
            (staged.path / "report.json").write_text(json_out.dumps(report, indent=2))
        staged.commit(result.completed, stopped_early(result, scenario.experiment.stop))
    return FolderRun(result, meta, report, staged.final)
