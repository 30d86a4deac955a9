"""Close the loop with measured data (``cosim correlate RECORD.csv -o DIR``).

One module per concern (docs/correlation.md, docs/architecture.md):

- :mod:`.operating` -- the record's operating point, the scenario's unit roles;
- :mod:`.runner` -- model runs at that point (cached; local processes or a dask scheduler);
- :mod:`.spectral`, :mod:`.residual` -- exact-frequency lines, detection, windows, evaluations;
- :mod:`.identify` -- the hardware's nominal parameters that shape the transfer, fitted first;
- :mod:`.subset_fit` -- its bounded robust least squares (subsets, jackknife, marginal covariance);
- :mod:`.effects`, :mod:`.broadband` -- the catalogue of candidate effects, one class each;
- :mod:`.fit`, :mod:`.criteria` -- least squares with intervals, information criteria;
- :mod:`.falsify` -- the tests a candidate must pass before it is kept;
- :mod:`.loop` -- the loop (:class:`Correlator`); :mod:`.campaign` -- several records of one hardware jointly;
- :mod:`.report`, :mod:`.outputs`, :mod:`.campaign_report` -- the report, markdown, correlated scenario and
  figures (of one record, of a campaign).
"""

from __future__ import annotations

import copy
from pathlib import Path

from cosim.analysis import json_out
from cosim.analysis.drive_orders import DriveFrequencies
from cosim.analysis.records import read_record
from cosim.correlation.effects import BearingGeometry
from cosim.correlation.loop import Correlator
from cosim.correlation.operating import CONFIGURATIONS, SCENARIO_DIR, OperatingPoint, operating_overrides, unit_roles
from cosim.correlation.outputs import plot_correlation, write_markdown, write_scenario
from cosim.correlation.report import build, errors
from cosim.correlation.settings import Progress, Settings
from cosim.correlation.spectral import complex_lines, detection_threshold
from cosim.model.scenario import on_step_grid


def correlate(record_path: str | Path | list[str | Path], out_dir: str | Path, scenario: str | Path | None = None,
              fmu_dir: str | Path | None = None, settings: Settings | None = None, figures: bool = True,
              echo=None, progress=None) -> dict:
    """Run the whole procedure and write the report, scenario and figures into ``out_dir``.

    ``record_path``: one record, or a list of records of one hardware (a test campaign, correlated
    jointly: :func:`correlate_campaign`; a list of one is one record).
    ``echo``: a callable that receives each step of the loop as it happens (a line of text);
    ``progress``: a callable given a :class:`cosim.correlation.loop.Progress` when each phase and
    round is done (run count, elapsed time, best dBIC so far).
    Returns the report (the content of ``correlation_report.json``).
    """
    from cosim.analysis.output_dir import OutputFolder

    if isinstance(record_path, list | tuple):
        if len(record_path) > 1:
            return correlate_campaign(record_path, out_dir, scenario, fmu_dir, settings, figures, echo, progress)
        record_path = record_path[0]
    rec = read_record(record_path, require_sidecar=True)
    folder = OutputFolder(out_dir)  # checked before the record's model runs: path, writable, not the user's files
    cor = Correlator(rec, Path(scenario) if scenario else None, Path(fmu_dir) if fmu_dir else None, settings)
    cor.echo = echo
    cor.progress = progress
    if echo is not None:  # what the record's set-up noted (a misspelt sidecar key, a band cut short)
        for n in cor.notes:
            echo(f"note: {n}")
    # staged and locked as a run's results: a second correlation into the same folder is refused, an
    # interrupted one leaves its staging marked INCOMPLETE, a finished one replaces the folder whole
    with folder as staged:
        try:
            cor.run()
            rep = build(cor)
        finally:
            cor.runner.close()
        out = staged.path
        write_correlated_scenario(cor, out / "correlated_scenario.toml",
                                  f"{cor.scenario_path.stem} correlated with {rec.path.name}")
        (out / "correlation_report.json").write_text(json_out.dumps(rep, indent=2, default=float))
        write_markdown(rep, out / "correlation_report.md")
        if figures:
            plot_correlation(cor, rep, out)
        staged.commit(True)
    return rep


def correlate_campaign(record_paths: list[str | Path], out_dir: str | Path, scenario: str | Path | None = None,
                       fmu_dir: str | Path | None = None, settings: Settings | None = None, figures: bool = True,
                       echo=None, progress=None) -> dict:
    """Correlate several records of one hardware jointly (:mod:`cosim.correlation.campaign`) and write
    ``correlation_report.json`` / ``.md``, ``correlated_scenario.toml`` (the shared hardware, at the first
    record's operating point) and each record's own report and figures under ``records/STEM/``."""
    from cosim.analysis.output_dir import OutputFolder
    from cosim.correlation.campaign import Campaign
    from cosim.correlation.campaign_report import build_campaign, campaign_markdown

    recs = [read_record(r, require_sidecar=True) for r in record_paths]  # every record readable first
    folder = OutputFolder(out_dir)
    camp = Campaign(recs, Path(scenario) if scenario else None, Path(fmu_dir) if fmu_dir else None, settings)
    camp.echo = echo
    camp.progress = progress
    with folder as staged:
        try:
            camp.run()
            rep = build_campaign(camp)
        finally:
            camp.close()
        out = staged.path
        first = camp.members[0]
        write_correlated_scenario(first, out / "correlated_scenario.toml",
                                  f"{first.scenario_path.stem} correlated jointly with {rep['record']} (at the "
                                  f"operating point of {first.name})")
        (out / "correlation_report.json").write_text(json_out.dumps(rep, indent=2, default=float))
        campaign_markdown(rep, out / "correlation_report.md")
        for m, own in zip(camp.members, rep["per_record"], strict=True):
            sub = out / "records" / Path(m.name).with_suffix("").as_posix().replace("/", "_")
            sub.mkdir(parents=True, exist_ok=True)
            write_markdown(own, sub / "correlation_report.md")
            if figures:
                plot_correlation(m, own, sub)
        staged.commit(True)
    return rep


def write_correlated_scenario(cor: Correlator, path: Path, title: str) -> Path:
    """The scenario of ``cor``'s final model at its record's operating point, runnable by ``cosim run`` for the
    record's drive time and length (the stop on the step grid)."""
    step = float(cor.runner.base.get("experiment.step", cor.scenario.experiment.step))
    stop = on_step_grid(0.0, cor.op.drive_time + cor.op.duration, step)
    params = {**cor.runner.base, **cor.final.params, "experiment.stop": stop}
    return write_scenario(copy.deepcopy(cor.scenario), params, path, title)


def evaluate_scenario(record_path: str | Path, scenario: str | Path, fmu_dir: str | Path | None = None,
                      baseline: str | Path | None = None, workers: int = 2, scheduler: str | None = None) -> dict:
    """Errors of ``scenario`` against a record at the record's operating point, next to the errors of
    the nominal model of the record's configuration (cross-validation: nothing is refitted)."""
    rec = read_record(record_path, require_sidecar=True)
    out: dict = {}
    delay = None
    for key, path in (("before", baseline), ("after", Path(scenario))):
        cor = Correlator(rec, Path(path) if path else None, Path(fmu_dir) if fmu_dir else None,
                         Settings(fit_window=0.0, workers=workers, scheduler=scheduler))
        try:
            if delay is not None:
                cor.delay = delay
            ev = cor.evaluate({}, align=delay is None)
            delay = ev.delay  # the nominal's alignment, kept for the model under test (evaluate leaves cor.delay)
            out[key] = errors(cor, ev, sorted(cor.strong_lines("full", count=20)))
            if key == "after":  # what the model still misses, for a campaign's fixed-tone / order test
                out["residual_lines"] = cor.residual_lines(ev, part="full")
                out["f_e_hz"] = cor.drive.f_e
                out["line_tolerance_hz"] = cor.s.line_tol_bins * cor.win["full"].bin_hz
        finally:
            cor.runner.close()
    out["record"] = rec.path.name
    out["scenario"] = str(scenario)
    return out


__all__ = ["BearingGeometry", "CONFIGURATIONS", "Correlator", "DriveFrequencies", "OperatingPoint", "Progress",
           "SCENARIO_DIR", "Settings", "complex_lines", "correlate", "correlate_campaign", "detection_threshold",
           "evaluate_scenario",
           "operating_overrides", "unit_roles", "write_scenario"]
