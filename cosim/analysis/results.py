"""Results on disk: ``results.csv`` (time + recorded variables), ``results.mat`` for
MATLAB/Simulink users, and ``results.meta.json`` (scenario, FMU GUIDs and versions,
algorithm, step, completion status, bond energy summary)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from cosim.analysis import json_out
from cosim.engine.master import RunResult

CSV_FORMAT = "%.17g"  # full double precision: a row read back is the row computed


def csv_header(columns: list[str]) -> str:
    """The header line of ``results.csv`` (without its newline)."""
    return ",".join(["time"] + list(columns))


def write_csv(result: RunResult, path: Path) -> Path:
    """Write time and every recorded column; full double precision (%.17g)."""
    path = Path(path)
    table = np.column_stack([result.time, result.data]) if len(result.time) else np.zeros((0, 1 + len(result.columns)))
    np.savetxt(path, table, delimiter=",", header=csv_header(result.columns), comments="", fmt=CSV_FORMAT)
    return path


class CsvStream:
    """A :class:`cosim.engine.observers.stream.RowSink` that appends the rows to ``results.csv`` as the
    run records them (flushed to the operating system: a SIGKILL keeps them), in exactly the format
    of :func:`write_csv`, so a run that ends writes nothing again (:attr:`rows_written`)."""

    def __init__(self, path: Path):
        self.path = Path(path)
        self.rows_written = 0
        self._fh = None

    def begin(self, columns: list[str]) -> None:
        self._fh = open(self.path, "w")
        self._fh.write(csv_header(columns) + "\n")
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
    """MATLAB v5 file: ``time``, one variable per column (dots -> ``__``), ``metadata`` as a
    JSON string, ``columns`` as a cell array of the original names."""
    from scipy.io import savemat

    d = {"time": result.time}
    for i, c in enumerate(result.columns):
        d[_mat_name(c)] = result.data[:, i]
    d["columns"] = np.array(result.columns, dtype=object)
    d["metadata"] = json_out.dumps(metadata)
    savemat(path, d, long_field_names=True, do_compression=True)
    return path


def run_metadata(result: RunResult, scenario) -> dict:
    exp = scenario.experiment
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
        "units": result.metadata.get("units"),
        "real_time": result.metadata.get("real_time"),  # deadline statistics (cosim.engine.observers.real_time)
        "bonds": result.bond_summary,
    }


def write_results(result: RunResult, scenario, out_dir: Path, streamed: CsvStream | None = None) -> dict:
    """``results.csv`` (unless ``streamed`` already holds every row), ``results.mat``, ``results.meta.json``."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    meta = run_metadata(result, scenario)
    if streamed is None or streamed.path != out_dir / "results.csv" or streamed.rows_written != len(result.time):
        write_csv(result, out_dir / "results.csv")
    write_mat(result, out_dir / "results.mat", meta)
    (out_dir / "results.meta.json").write_text(json_out.dumps(meta, indent=2))
    return meta
