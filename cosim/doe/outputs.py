"""A sweep's files: run folders (:func:`write_run`, :func:`read_run`), ``summary.csv`` and JSON files
(docs/doe.md section 4).

Every file is written through a temporary name and an atomic rename; a run folder's
``status.json`` is written last, so a folder without it is not done and a resume runs it again.
"""

from __future__ import annotations

import csv
import io
import json
import os
import time
from pathlib import Path

import numpy as np

from cosim.analysis import json_out
from cosim.doe.plan import DoePlan


def run_dir(out: Path, run_id: int) -> Path:
    """``OUT/runs/NNNN``."""
    return out / "runs" / f"{run_id:04d}"


def json_default(o):
    """JSON of numpy scalars and arrays and of paths."""
    if isinstance(o, np.floating | np.integer):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(type(o))


def write_json(path: Path, data) -> None:
    """``data`` as indented JSON at ``path`` (atomic)."""
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json_out.dumps(data, indent=2, default=json_default))
    os.replace(tmp, path)


def write_run(out: Path, res: dict) -> None:
    """One run's folder; ``status.json`` is written last (a folder without it is not done)."""
    d = run_dir(out, res["run_id"])
    d.mkdir(parents=True, exist_ok=True)
    st = d / "status.json"
    if st.exists():
        st.unlink()
    rep = res.get("report") or {}
    write_json(d / "params.json", {"run": res["run_id"], "parameters": rep.get("parameters", {})})
    write_json(d / "report.json", rep)
    if res.get("spectra"):
        arrays = {}
        for ch, (f, a) in res["spectra"].items():
            arrays[f"{ch}_freq_hz"] = f
            arrays[f"{ch}_amplitude"] = a
        tmp = d / "spectra.tmp.npz"
        np.savez_compressed(tmp, **arrays)
        os.replace(tmp, d / "spectra.npz")
    write_json(st, {"run": res["run_id"], "status": res["status"], "error": res.get("error"),
                     "wall_time_s": res.get("wall_time_s"), "worker": res.get("worker"),
                     "finished_at": time.strftime("%Y-%m-%dT%H:%M:%S%z")})


def read_run(out: Path, run_id: int) -> dict | None:
    """A finished run's status and report (None when it is not done)."""
    d = run_dir(out, run_id)
    try:
        status = json.loads((d / "status.json").read_text())
        report = json.loads((d / "report.json").read_text())
    except (OSError, ValueError):
        return None
    return {"run_id": run_id, "status": status.get("status"), "error": status.get("error"), "report": report,
            "wall_time_s": status.get("wall_time_s")}


def ringing_runs(results: dict[int, dict]) -> dict:
    """The runs whose analysed window is not stationary (``summary.json`` ``ringing``).

    Reads each finished run's ``report.json`` ``analysis.meta.warnings`` (the ringing check,
    :mod:`cosim.analysis.ringing`).  Returns ``runs_checked`` (runs whose report carries the check:
    a run written before it existed does not), ``runs_with_warnings`` (run ids), ``warnings`` (how
    many band warnings in all) and ``bands`` (``"CH LO-HIHz"`` -> how many runs flag that band).
    """
    checked, flagged, total, bands = 0, [], 0, {}
    for i in sorted(results):
        meta = (((results[i].get("report") or {}).get("analysis") or {}).get("meta") or {})
        if "ringing" not in meta:
            continue
        checked += 1
        if meta["ringing"]:
            flagged.append(i)
            total += len(meta["ringing"])
        for r in meta["ringing"]:
            key = f"{r['channel']} {band_label(r['f_lo'], r['f_hi'])}"
            bands[key] = bands.get(key, 0) + 1
    return {"runs_checked": checked, "runs_with_warnings": flagged, "warnings": total, "bands": bands}


def band_label(lo: float, hi: float) -> str:
    """``"10-100Hz"`` (column and figure names; Hz)."""
    return f"{lo:g}-{hi:g}Hz"


def _channels_of(results: list[dict], wanted) -> list[str]:
    from cosim.analysis.records import LOAD_CHANNELS

    seen = []
    for r in results:
        for ch in ((r.get("report") or {}).get("analysis") or {}):
            if ch != "meta" and ch not in seen:
                seen.append(ch)
    if wanted:
        order = [w if w in seen else w.rsplit(".", 1)[-1] for w in wanted]
        return [c for c in order if c in seen]
    return sorted(seen, key=lambda c: (LOAD_CHANNELS.index(c) if c in LOAD_CHANNELS else 99, c))


def layout(plan: DoePlan, results: dict[int, dict]) -> tuple[list, object, list[str]]:
    """Bands, requirement and channels of the summary (channels: those the finished runs analysed)."""
    bands, requirement, _, wanted = plan.settings()
    return bands, requirement, _channels_of([results[i] for i in sorted(results)], wanted)


def summary_rows(plan: DoePlan, results: dict[int, dict]) -> tuple[list[str], list[dict]]:
    """Columns and rows (sorted by run id) of ``summary.csv``."""
    bands, requirement, channels = layout(plan, results)
    done = [results[i] for i in sorted(results)]
    cols = ["run", "status"] + list(plan.varying)
    for ch in channels:
        cols.append(f"{ch}_rms")
        for lo, hi in bands:
            cols += [f"{ch}_{band_label(lo, hi)}_peak", f"{ch}_{band_label(lo, hi)}_rms"]
        if requirement is not None:
            cols += [f"{ch}_status", f"{ch}_pass", f"{ch}_worst_margin_db"]
    mot = plan.spec.motorization is not None
    if mot:
        cols += ["available_torque_Nm", "required_torque_Nm", "motorization_factor", "torque_margin",
                 "motorization_pass"]
    cols.append("error")
    rows = []
    for r in done:
        rep = r.get("report") or {}
        row = {"run": f"{r['run_id']:04d}", "status": r["status"]}
        params = rep.get("parameters") or plan.runs[r["run_id"]]
        for p in plan.varying:
            row[p] = params.get(p, "")
        ana = rep.get("analysis") or {}
        for ch in channels:
            c = ana.get(ch)
            if not c:
                continue
            row[f"{ch}_rms"] = c.get("rms")
            for b in c.get("bands", []):
                lab = band_label(b["f_lo"], b["f_hi"])
                row[f"{ch}_{lab}_peak"] = b.get("peak")
                row[f"{ch}_{lab}_rms"] = b.get("rms")
            if requirement is not None:
                row[f"{ch}_status"] = c.get("status")  # pass | fail | not evaluated (docs/analysis.md)
                row[f"{ch}_pass"] = c.get("pass")
                row[f"{ch}_worst_margin_db"] = c.get("worst_margin_db")
        m = rep.get("motorization")
        if mot and m and "error" not in m:
            row.update({"available_torque_Nm": m["available_torque_Nm"], "required_torque_Nm": m["required_torque_Nm"],
                        "motorization_factor": m["motorization_factor"], "torque_margin": m["torque_margin"],
                        "motorization_pass": m["pass"]})
        row["error"] = (r.get("error") or "").replace("\n", " ")[:500]
        rows.append(row)
    return cols, rows


MOTORIZATION_UNITS = {"available_torque_Nm": "N.m", "required_torque_Nm": "N.m", "motorization_factor": "1",
                      "torque_margin": "1"}


def summary_units(plan: DoePlan, results: dict[int, dict], cols: list[str]) -> dict[str, str]:
    """The unit of each ``summary.csv`` column that has one: a factor's as its FMU declares it, a
    channel's levels in the unit its run's analysis gives (from the FMU), margins in dB."""
    bands, _, channels = layout(plan, results)
    units: dict[str, str] = dict(plan.units)
    units.update(MOTORIZATION_UNITS)
    for ch in channels:
        unit = next((u for r in results.values()
                     if (u := (((r.get("report") or {}).get("analysis") or {}).get(ch) or {}).get("unit"))), None)
        units[f"{ch}_worst_margin_db"] = "dB"
        if unit:
            units[f"{ch}_rms"] = unit
            for lo, hi in bands:
                units[f"{ch}_{band_label(lo, hi)}_peak"] = units[f"{ch}_{band_label(lo, hi)}_rms"] = unit
    return {c: units[c] for c in cols if c in units}


def _cell(v) -> str:
    if v is None:
        return ""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return repr(v)
    return str(v)


def write_summary(out: Path, cols: list[str], rows: list[dict], units: dict[str, str] | None = None) -> Path:
    """``OUT/summary.csv`` (floats as their shortest round-trip repr; atomic); the header names each
    column with its unit, ``Tz_rms [N.m]`` (:func:`summary_units`), a column without one alone."""
    from cosim.analysis.records import column_label

    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow([column_label(c, (units or {}).get(c)) for c in cols])
    for row in rows:
        w.writerow([_cell(row.get(c)) for c in cols])
    path = out / "summary.csv"
    tmp = out / "summary.csv.tmp"
    tmp.write_text(buf.getvalue())
    os.replace(tmp, path)
    return path
