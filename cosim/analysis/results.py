"""Results on disk: ``results.csv`` (time + recorded variables), ``results.mat`` for
MATLAB/Simulink users, and ``results.meta.json`` (scenario, overrides, settle time, versions,
FMU GUIDs and SHA-256: :mod:`cosim.analysis.provenance`; algorithm, step, completion status,
bond energy summary).

The CSV header names each column with the unit its FMU declares, ``loads.Tz [N.m]`` (``time [s]``);
a column whose FMU declares no unit is named alone.  :func:`cosim.analysis.records.split_column`
reads both this header and the older one without units."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from cosim.analysis import json_out
from cosim.analysis.records import column_label
from cosim.engine.master import RunResult

CSV_FORMAT = "%.17g"  # full double precision: a row read back is the row computed


def csv_header(columns: list[str], units: dict[str, str]) -> str:
    """The header line of ``results.csv`` (without its newline): each column with its unit."""
    return ",".join([column_label("time", "s")] + [column_label(c, units.get(c)) for c in columns])


def write_csv(result: RunResult, path: Path) -> Path:
    """Write time and every recorded column; full double precision (%.17g); units in the header."""
    path = Path(path)
    table = np.column_stack([result.time, result.data]) if len(result.time) else np.zeros((0, 1 + len(result.columns)))
    np.savetxt(path, table, delimiter=",", header=csv_header(result.columns, result.units), comments="", fmt=CSV_FORMAT)
    return path


class CsvStream:
    """A :class:`cosim.engine.observers.stream.RowSink` that appends the rows to ``results.csv`` as the
    run records them (flushed to the operating system: a SIGKILL keeps them), in exactly the format
    of :func:`write_csv`, so a run that ends writes nothing again (:attr:`rows_written`)."""

    def __init__(self, path: Path):
        self.path = Path(path)
        self.rows_written = 0
        self._fh = None

    def begin(self, columns: list[str], units: dict[str, str]) -> None:
        self._fh = open(self.path, "w")
        self._fh.write(csv_header(columns, units) + "\n")
        self._fh.flush()

    def rows(self, times: np.ndarray, data: np.ndarray) -> None:
        np.savetxt(self._fh, np.column_stack([times, data]), delimiter=",", fmt=CSV_FORMAT)
        self._fh.flush()
        self.rows_written += len(times)

    def end(self) -> None:
        if self._fh is not None:
            self._fh.close()
            self._fh = None


def _mat_name(col: str) -> str:
    return col.replace(".", "__").replace("-", "_")


def write_mat(result: RunResult, path: Path, metadata: dict) -> Path:
    """MATLAB v5 file: ``time`` (s), one variable per column (dots -> ``__``), ``metadata`` as a
    JSON string, ``columns`` as a cell array of the original names and ``units`` as a cell array of
    their units (``""``: none declared)."""
    from scipy.io import savemat

    d = {"time": result.time}
    for i, c in enumerate(result.columns):
        d[_mat_name(c)] = result.data[:, i]
    d["columns"] = np.array(result.columns, dtype=object)
    d["units"] = np.array([result.units.get(c, "") for c in result.columns], dtype=object)
    d["metadata"] = json_out.dumps(metadata)
    savemat(path, d, long_field_names=True, do_compression=True)
    return path


def run_metadata(result: RunResult, scenario, provenance: dict | None = None) -> dict:
    """``results.meta.json``: the run's settings and outcome, and ``provenance`` (what made it:
    :func:`cosim.analysis.provenance.provenance`, computed here if not given)."""
    from cosim.analysis.provenance import provenance as made_of

    prov = made_of(scenario) if provenance is None else provenance
    exp = scenario.experiment
    units = {n: {**u, **{k: v for k, v in prov["fmus"].get(n, {}).items() if k == "sha256"}}
             for n, u in (result.metadata.get("units") or {}).items()}
    return {
        "scenario": str(scenario.path),
        "algorithm": exp.algorithm,
        "order": result.metadata.get("order"),
        "step": exp.step,
        "start": exp.start,
        "stop": exp.stop,
        "extrapolation": exp.extrapolation,
        "rates": exp.rates,
        "decimation": scenario.decimation,
        "completed": result.completed,
        "stop_reason": result.stop_reason,
        "error": result.error,
        "steps": result.steps,
        "rejected_steps": result.rejected_steps,
        "iterations": result.iterations,
        "wall_time_s": result.wall_time,
        "step_loop": result.metadata.get("step_loop"),  # "native" (cosim.engine.steploop) or "python"
        "units": units,  # per unit: FMU path, GUID, SHA-256, FMI version, model, generation tool
        "real_time": result.metadata.get("real_time"),  # deadline statistics (cosim.engine.observers.real_time)
        "bonds": result.bond_summary,
        "column_units": {c: result.units[c] for c in result.columns if c in result.units},
        "overrides": prov["overrides"],
        "derived_parameters": prov["derived_parameters"],
        "settle_time": prov["settle_time"],
        "record": prov["record"],
        "scenario_sha256": prov["scenario_sha256"],
        "versions": prov["versions"],
        "units_of_measure": {"step": "s", "start": "s", "stop": "s", "wall_time_s": "s", "time": "s"},
    }


def write_results(result: RunResult, scenario, out_dir: Path, provenance: dict | None = None,
                  streamed: CsvStream | None = None) -> dict:
    """Write ``results.csv`` (unless ``streamed`` already holds every row), ``results.mat`` and
    ``results.meta.json`` into ``out_dir``; return the metadata."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    meta = run_metadata(result, scenario, provenance)
    if streamed is None or streamed.path != out_dir / "results.csv" or streamed.rows_written != len(result.time):
        write_csv(result, out_dir / "results.csv")
    write_mat(result, out_dir / "results.mat", meta)
    (out_dir / "results.meta.json").write_text(json_out.dumps(meta, indent=2))
    return meta
