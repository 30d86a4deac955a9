"""Designs of experiments: ``cosim doe DOE.toml -o DIR`` (docs/architecture.md sections 1.3 and 6; docs/doe.md).

A DoE file names a base scenario, overrides applied to every run, factors (``unit.parameter``
with levels, a range, or a distribution) and a design:

- ``full_factorial``: every combination of the factor levels (first factor slowest);
- ``latin_hypercube``: ``n`` samples, each factor's range cut into ``n`` equiprobable strata with
  exactly one sample per stratum (random permutation per factor, random point in the stratum);
- ``monte_carlo``: ``n`` random samples of the factors and of every parameter with an uncertainty
  (the "spread X" comments of the parameter sets the base scenario uses = relative 1-sigma, or
  explicit spreads in the DoE file), normal truncated at ``truncate`` sigma or uniform.

Execution: one task per run on a pool of long-lived worker processes started with the ``spawn``
method (pythonfmu FMUs embed interpreter state: never fork a process that has loaded one), or
on a dask.distributed cluster (``scheduler = "tcp://HOST:PORT"``).  The pool is started before
the sweep is planned, and each worker imports what a run needs while the parent plans, so the
start-up of the workers overlaps the planning.  Each worker instantiates its own FMUs; it checks
and extracts every FMU archive once and gives each run a fresh copy of that extraction.  A worker
that returns a result gets its next run before the parent writes the result.  A worker that dies
(segfault in a unit's native code, ``os._exit``) is detected by its process sentinel: its run is
recorded as failed with the signal, the worker is replaced and the sweep goes on.  Every finished
run is written at once (``DIR/runs/NNNN/`` with ``params.json``, ``report.json``, ``spectra.npz``,
then ``status.json`` last) and ``summary.csv`` is rewritten, so an interrupted sweep loses nothing
and ``resume`` skips every run that has a ``status.json``.  Runs are deterministic, so the pool
and dask give identical tables.

At the end: ``summary.csv`` (one row per run), ``sensitivity.json`` (standardized regression
coefficients and main effects of every factor on every band level), ``summary.json`` and
figures (spectra overlaid per band as the paper's Figs. 15-18, a waterfall of the spectra, band
levels against each factor).
"""

from __future__ import annotations

import copy
import csv
import hashlib
import io
import itertools
import json
import math
import multiprocessing
import os
import re
import signal
import socket
import time
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from cosim.errors import InputError
from cosim.model.scenario import Scenario, apply_overrides, find_line, load_scenario

DESIGNS = ("full_factorial", "latin_hypercube", "monte_carlo")
TOP_KEYS = {"title", "description", "scenario", "design", "seed", "n", "base", "factor", "monte_carlo",
            "analysis", "motorization", "execution"}
FACTOR_KEYS = {"parameter", "levels", "range", "count", "scale", "distribution", "mean", "std", "spread",
               "integer", "description"}
MC_KEYS = {"datasheet_spreads", "spreads", "exclude", "distribution", "truncate"}
ANALYSIS_KEYS = {"channels", "bands", "requirement", "settle_time", "metric"}
EXECUTION_KEYS = {"workers", "timeout"}
DISTRIBUTIONS = ("uniform", "normal", "loguniform")
METRICS = ("peak", "rms")
SPREAD_RE = re.compile(r"#.*?\bspread\s+([0-9]*\.?[0-9]+(?:[eE][-+]?[0-9]+)?)")
CRASH_ENV = "COSIM_DOE_TEST_CRASH"  # test hook: "RUN[:segv|exit|raise|hang],..." makes those runs die


# --------------------------------------------------------------------------------------------
# DoE file
# --------------------------------------------------------------------------------------------
@dataclass
class Factor:
    parameter: str
    levels: list | None = None
    low: float | None = None
    high: float | None = None
    count: int | None = None
    scale: str = "auto"  # auto | linear | log
    distribution: str | None = None
    mean: float | None = None
    std: float | None = None
    spread: float | None = None
    integer: bool = False
    line: int | None = None

    @property
    def log_scale(self) -> bool:
        """Whether the factor acts on a log scale (sensitivity, ranges): levels spanning a decade."""
        if self.scale != "auto":
            return self.scale == "log" or self.distribution == "loguniform"
        if self.distribution == "loguniform":
            return True
        vals = self.levels if self.levels is not None else (
            [self.low, self.high] if self.low is not None and self.distribution is None else None)
        if not vals or not all(isinstance(v, int | float) and not isinstance(v, bool) for v in vals):
            return False
        return min(vals) > 0 and max(vals) / min(vals) >= 10.0


@dataclass
class DoeSpec:
    path: Path
    title: str
    scenario_path: Path
    design: str
    seed: int
    n: int | None
    base: dict
    factors: list[Factor]
    mc: dict
    analysis: dict
    motorization: dict | None
    execution: dict
    text: str


def _flatten(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(_flatten(v, key + "."))
        else:
            out[key] = v
    return out


def _key_line(text: str, header: int | None, key: str) -> int | None:
    """Line of ``key = ...`` inside the table that starts at line ``header`` (1-based)."""
    if header is None:
        return None
    lines = text.splitlines()
    for i in range(header, len(lines)):
        if re.match(r"^\s*\[", lines[i]):
            break
        if re.match(r"^\s*" + re.escape(key) + r"\s*=", lines[i]):
            return i + 1
    return header


def _num(v) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


def load_doe(path: str | Path) -> DoeSpec:
    """Read and validate a DoE TOML file (structure only; see :func:`plan_doe` for the design)."""
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise InputError("DoE file not found", file=str(path)) from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"cannot read: {exc}", file=str(path)) from None
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        m = re.search(r"line (\d+)", str(exc))
        raise InputError(f"TOML syntax error: {exc}", file=str(path), line=int(m.group(1)) if m else None) from None

    def err(msg, *keys):
        return InputError(msg, file=str(path), line=find_line(text, *keys) if keys else None)

    for k in raw:
        if k not in TOP_KEYS:
            raise err(f"unknown key {k!r} (allowed: {', '.join(sorted(TOP_KEYS))})", k)
    if not isinstance(raw.get("scenario"), str):
        raise err("the DoE needs scenario = \"path/to/base_scenario.toml\" (relative to the DoE file)")
    design = raw.get("design", "full_factorial")
    if design not in DESIGNS:
        raise err(f"design {design!r} unknown; choose from {', '.join(DESIGNS)}", "design")
    seed = raw.get("seed", 0)
    if not isinstance(seed, int) or isinstance(seed, bool) or seed < 0:
        raise err("seed must be a non-negative integer", "seed")
    n = raw.get("n")
    if n is not None and (not isinstance(n, int) or isinstance(n, bool) or n < 1):
        raise err("n must be a positive integer", "n")
    if design != "full_factorial" and n is None:
        raise err(f"design {design!r} needs n = number of runs")
    base = raw.get("base", {})
    if not isinstance(base, dict):
        raise err("[base] must be a table of overrides (unit.parameter = value)", "base")
    base = _flatten(base)
    for k, v in base.items():
        if "." not in k:
            raise err(f"[base] {k!r} must be unit.parameter or experiment.key", "base", k)
        if isinstance(v, list):
            raise err(f"[base] {k}: a value, not a list", "base", k.rsplit(".", 1)[-1])

    factor_lines = [i + 1 for i, ln in enumerate(text.splitlines()) if re.match(r"^\s*\[\[\s*factor\s*\]\]", ln)]
    factors_raw = raw.get("factor", [])
    if not isinstance(factors_raw, list):
        raise err("factors are an array of tables [[factor]]", "factor")
    factors: list[Factor] = []
    for i, f in enumerate(factors_raw):
        line = factor_lines[i] if i < len(factor_lines) else None

        def ferr(msg, line=line, i=i):
            return InputError(f"factor {i + 1}: {msg}", file=str(path), line=line)

        for k in f:
            if k not in FACTOR_KEYS:
                raise ferr(f"unknown key {k!r} (allowed: {', '.join(sorted(FACTOR_KEYS))})")
        p = f.get("parameter")
        if not isinstance(p, str) or "." not in p:
            raise ferr("needs parameter = \"unit.parameter\"")
        if any(x.parameter == p for x in factors):
            raise ferr(f"parameter {p!r} is already a factor")
        fac = Factor(p, line=_key_line(text, line, "parameter"), integer=bool(f.get("integer", False)))
        scale = f.get("scale", "auto")
        if scale not in ("auto", "linear", "log"):
            raise ferr("scale must be auto, linear or log")
        fac.scale = scale
        if "levels" in f:
            lv = f["levels"]
            if not isinstance(lv, list) or not lv or any(isinstance(x, list | dict) for x in lv):
                raise ferr("levels must be a non-empty list of values")
            if len(set(map(repr, lv))) != len(lv):
                raise ferr("levels must be distinct")
            fac.levels = list(lv)
        if "range" in f:
            r = f["range"]
            if not isinstance(r, list) or len(r) != 2 or not all(_num(x) for x in r) or not r[1] > r[0]:
                raise ferr("range must be [low, high] with low < high")
            fac.low, fac.high = float(r[0]), float(r[1])
            if scale == "log" and fac.low <= 0:
                raise ferr("a log scale needs a positive range")
        if "count" in f:
            c = f["count"]
            if not isinstance(c, int) or isinstance(c, bool) or c < 1:
                raise ferr("count must be a positive integer")
            fac.count = c
        if "distribution" in f:
            d = f["distribution"]
            if d not in DISTRIBUTIONS:
                raise ferr(f"distribution must be one of {', '.join(DISTRIBUTIONS)}")
            fac.distribution = d
        for k in ("mean", "std", "spread"):
            if k in f:
                if not _num(f[k]):
                    raise ferr(f"{k} must be a number")
                setattr(fac, k, float(f[k]))
        if fac.levels is not None and (fac.low is not None or fac.distribution is not None):
            raise ferr("give either levels, or a range / distribution, not both")
        if fac.distribution in ("uniform", "loguniform") and fac.low is None:
            raise ferr(f"a {fac.distribution} distribution needs range = [low, high]")
        if fac.distribution == "loguniform" and fac.low <= 0:
            raise ferr("a loguniform distribution needs a positive range")
        if fac.distribution == "normal" and fac.std is None and fac.spread is None:
            raise ferr("a normal distribution needs std (absolute) or spread (relative 1-sigma)")
        if fac.levels is None and fac.low is None and fac.distribution is None:
            raise ferr("needs levels = [...], range = [low, high] or a distribution")
        if design == "full_factorial":
            if fac.distribution is not None:
                raise ferr("a full factorial design takes levels or range + count, not a distribution")
            if fac.levels is None and fac.count is None:
                raise ferr("a range in a full factorial design needs count = number of levels")
        factors.append(fac)
    if design == "full_factorial" and not factors:
        raise err("a full factorial design needs at least one [[factor]]")
    if design == "latin_hypercube" and not factors:
        raise err("a latin hypercube design needs at least one [[factor]]")

    mc = raw.get("monte_carlo", {})
    if not isinstance(mc, dict):
        raise err("[monte_carlo] must be a table", "monte_carlo")
    for k in mc:
        if k not in MC_KEYS:
            raise err(f"[monte_carlo]: unknown key {k!r} (allowed: {', '.join(sorted(MC_KEYS))})", "monte_carlo", k)
    mc = {"datasheet_spreads": bool(mc.get("datasheet_spreads", True)), "spreads": mc.get("spreads", {}),
          "exclude": mc.get("exclude", []), "distribution": mc.get("distribution", "normal"),
          "truncate": mc.get("truncate", 3.0)}
    if not isinstance(mc["spreads"], dict) or not all(_num(v) and v >= 0 for v in _flatten(mc["spreads"]).values()):
        raise err("[monte_carlo] spreads must be a table \"unit.parameter\" = relative 1-sigma >= 0",
                  "monte_carlo", "spreads")
    mc["spreads"] = _flatten(mc["spreads"])
    if not isinstance(mc["exclude"], list) or not all(isinstance(x, str) for x in mc["exclude"]):
        raise err("[monte_carlo] exclude must be a list of \"unit.parameter\"", "monte_carlo", "exclude")
    if mc["distribution"] not in ("normal", "uniform"):
        raise err("[monte_carlo] distribution must be normal or uniform", "monte_carlo", "distribution")
    if not _num(mc["truncate"]) or mc["truncate"] <= 0:
        raise err("[monte_carlo] truncate must be a positive number of sigmas", "monte_carlo", "truncate")

    analysis = raw.get("analysis", {})
    if not isinstance(analysis, dict):
        raise err("[analysis] must be a table", "analysis")
    for k in analysis:
        if k not in ANALYSIS_KEYS:
            raise err(f"[analysis]: unknown key {k!r} (allowed: {', '.join(sorted(ANALYSIS_KEYS))})", "analysis", k)
    if analysis.get("metric", "peak") not in METRICS:
        raise err("[analysis] metric must be peak (FFT line amplitude) or rms", "analysis", "metric")
    if "channels" in analysis and (not isinstance(analysis["channels"], list)
                                   or not all(isinstance(c, str) for c in analysis["channels"])):
        raise err("[analysis] channels must be a list of names (Tz or loads.Tz)", "analysis", "channels")
    if "requirement" in analysis:
        if not isinstance(analysis["requirement"], str):
            raise err("[analysis] requirement must be a path", "analysis", "requirement")
        analysis = {**analysis, "requirement": str((path.parent / analysis["requirement"]).resolve())}

    mot = raw.get("motorization", {"enabled": True})
    if not isinstance(mot, dict):
        raise err("[motorization] must be a table", "motorization")
    from cosim.analysis.motorization import MotorizationSettings

    try:
        MotorizationSettings.from_dict(mot)
    except InputError as exc:
        raise err(str(exc), "motorization") from None
    motorization = mot if mot.get("enabled", True) else None

    ex = raw.get("execution", {})
    if not isinstance(ex, dict):
        raise err("[execution] must be a table", "execution")
    for k in ex:
        if k not in EXECUTION_KEYS:
            raise err(f"[execution]: unknown key {k!r} (allowed: {', '.join(sorted(EXECUTION_KEYS))})",
                      "execution", k)
    if "workers" in ex and (not isinstance(ex["workers"], int) or ex["workers"] < 0):
        raise err("[execution] workers must be a non-negative integer", "execution", "workers")
    if "timeout" in ex and (not _num(ex["timeout"]) or ex["timeout"] <= 0):
        raise err("[execution] timeout must be a positive number of seconds", "execution", "timeout")
    return DoeSpec(path, str(raw.get("title", path.stem)), (path.parent / raw["scenario"]).resolve(), design,
                   seed, n, base, factors, mc, analysis, motorization, ex, text)


# --------------------------------------------------------------------------------------------
# Parameter spreads (uncertainty of every parameter, docs/architecture.md section 4)
# --------------------------------------------------------------------------------------------
def _spread_comments(text: str, section: str | None) -> dict[str, float]:
    """``{key: spread}`` of the ``key = value  # ... spread X`` lines of one TOML section."""
    out = {}
    current = None
    for ln in text.splitlines():
        m = re.match(r"^\s*\[\s*([^\]]+?)\s*\]", ln)
        if m:
            current = m.group(1).strip()
            continue
        if current != section:
            continue
        m = re.match(r"^\s*\"?([A-Za-z_][\w-]*)\"?\s*=", ln)
        s = SPREAD_RE.search(ln)
        if m and s:
            out[m.group(1)] = float(s.group(1))
    return out


def datasheet_spreads(sc: Scenario) -> dict[str, float]:
    """``{"unit.param": relative 1-sigma}`` from the "spread X" comments of the parameter-set files
    the scenario's units use (their section) and of the scenario's own ``[units.NAME.parameters]``."""
    out: dict[str, float] = {}
    base = sc.path.parent
    for name, u in (sc.raw.get("units") or {}).items():
        if not isinstance(u, dict):
            continue
        ps = u.get("parameter_set")
        if isinstance(ps, str):
            try:
                text = (base / ps).read_text()
            except OSError:
                text = ""
            for k, v in _spread_comments(text, u.get("parameter_section")).items():
                out[f"{name}.{k}"] = v
        for k, v in _spread_comments(sc.text, f"units.{name}.parameters").items():
            out[f"{name}.{k}"] = v
    return out


# --------------------------------------------------------------------------------------------
# Designs
# --------------------------------------------------------------------------------------------
def factor_levels(f: Factor) -> list:
    """Levels of a factor in a full factorial design."""
    if f.levels is not None:
        return list(f.levels)
    if f.count == 1:
        vals = [0.5 * (f.low + f.high)] if f.scale != "log" else [math.sqrt(f.low * f.high)]
    elif f.scale == "log":
        vals = list(np.geomspace(f.low, f.high, f.count))
    else:
        vals = list(np.linspace(f.low, f.high, f.count))
    vals = [float(v) for v in vals]
    return [int(round(v)) for v in vals] if f.integer else vals


def full_factorial(factors: list[Factor]) -> list[dict]:
    names = [f.parameter for f in factors]
    return [dict(zip(names, combo, strict=True)) for combo in itertools.product(*(factor_levels(f) for f in factors))]


def lhs_unit(n: int, k: int, rng: np.random.Generator) -> np.ndarray:
    """(n, k) Latin hypercube in [0, 1): column j has exactly one point in each [i/n, (i+1)/n)."""
    u = np.empty((n, k))
    for j in range(k):
        u[:, j] = (rng.permutation(n) + rng.random(n)) / n
    return u


def _from_unit(f: Factor, u: np.ndarray, nominal) -> list:
    """Map uniform [0, 1) samples to the factor's values (inverse CDF)."""
    from scipy.stats import norm

    if f.levels is not None:
        idx = np.minimum((u * len(f.levels)).astype(int), len(f.levels) - 1)
        return [f.levels[i] for i in idx]
    dist = f.distribution or ("loguniform" if f.scale == "log" else "uniform")
    if dist == "uniform":
        x = f.low + u * (f.high - f.low)
    elif dist == "loguniform":
        x = np.exp(math.log(f.low) + u * (math.log(f.high) - math.log(f.low)))
    else:
        mean = f.mean if f.mean is not None else float(nominal)
        std = f.std if f.std is not None else abs(mean) * f.spread
        x = mean + std * norm.ppf(np.clip(u, 1e-12, 1 - 1e-12))
    x = [float(v) for v in x]
    return [int(round(v)) for v in x] if f.integer else x


def _truncated_normal(rng: np.random.Generator, shape, truncate: float) -> np.ndarray:
    z = rng.standard_normal(shape)
    bad = np.abs(z) > truncate
    while bad.any():
        z[bad] = rng.standard_normal(int(bad.sum()))
        bad = np.abs(z) > truncate
    return z


def monte_carlo_draws(nominals: dict[str, float], spreads: dict[str, float], n: int, rng: np.random.Generator,
                      distribution: str = "normal", truncate: float = 3.0) -> list[dict]:
    """``n`` draws of ``nominal * (1 + spread * z)``; z standard normal truncated at ``truncate``
    sigma, or uniform with the same standard deviation (``+-sqrt(3)`` sigma)."""
    names = list(nominals)
    if distribution == "uniform":
        z = (rng.random((n, len(names))) * 2.0 - 1.0) * math.sqrt(3.0)
    else:
        z = _truncated_normal(rng, (n, len(names)), truncate)
    return [{p: float(nominals[p]) * (1.0 + spreads[p] * float(z[i, j])) for j, p in enumerate(names)}
            for i in range(n)]


def build_design(spec: DoeSpec, nominal_of, spreads: dict[str, float] | None = None) -> list[dict]:
    """Runs of the design: a list of ``{"unit.param": value}``.  ``nominal_of(param)`` gives the
    base scenario's value of a parameter (for normal factors and Monte Carlo)."""
    rng = np.random.default_rng(spec.seed)
    if spec.design == "full_factorial":
        runs = full_factorial(spec.factors)
        return runs
    n = int(spec.n)
    runs = [{} for _ in range(n)]
    if spec.design == "latin_hypercube":
        u = lhs_unit(n, len(spec.factors), rng)
        for j, f in enumerate(spec.factors):
            vals = _from_unit(f, u[:, j], nominal_of(f.parameter) if f.distribution == "normal" else None)
            for i in range(n):
                runs[i][f.parameter] = vals[i]
        return runs
    # monte carlo: the factors first, then every parameter with a spread
    for f in spec.factors:
        vals = _from_unit(f, rng.random(n), nominal_of(f.parameter) if f.distribution == "normal" else None)
        for i in range(n):
            runs[i][f.parameter] = vals[i]
    spreads = {p: s for p, s in (spreads or {}).items()
               if s > 0 and p not in spec.mc["exclude"] and all(f.parameter != p for f in spec.factors)}
    nominals = {}
    for p in spreads:
        v = nominal_of(p)
        if _num(v) and not isinstance(v, int):
            nominals[p] = float(v)
    draws = monte_carlo_draws(nominals, spreads, n, rng, spec.mc["distribution"], float(spec.mc["truncate"]))
    for i in range(n):
        runs[i].update(draws[i])
    return runs


# --------------------------------------------------------------------------------------------
# Plan: base scenario + design
# --------------------------------------------------------------------------------------------
@dataclass
class DoePlan:
    spec: DoeSpec
    scenario: Scenario  # base scenario with the [base] overrides applied
    runs: list[dict]
    spreads: dict[str, float]
    analysis: dict  # merged settings: bands, requirement (absolute path), settle_time, channels, metric
    digest: str
    varying: list[str] = field(default_factory=list)  # parameters that change between runs

    @property
    def factor_names(self) -> list[str]:
        return self.varying


def _fmu_variables(path: Path) -> dict | None:
    from fmpy import read_model_description

    try:
        md = read_model_description(str(path), validate=False)
    except Exception:
        return None
    from cosim.analysis.motorization import _typed

    return {v.name: (_typed(v.start, v.type) if v.start is not None else None, v.causality, v.type)
            for v in md.modelVariables}


def plan_doe(path: str | Path, fmu_dir: str | Path | None = None, overrides: dict | None = None) -> DoePlan:
    """Load the DoE file and its base scenario, check every factor, and generate the runs."""
    spec = load_doe(path)
    base_over = dict(spec.base)
    base_over.update(overrides or {})
    sc = load_scenario(spec.scenario_path)
    if fmu_dir:
        from cosim.model.scenario import use_fmu_dir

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
            import difflib

            close = difflib.get_close_matches(unit, sc.units, n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            raise InputError(f"{what}: {p!r}: the base scenario has no unit {unit!r}{hint}", file=str(spec.path),
                             line=line)
        var = variables(unit)
        if var is not None and name not in var:
            import difflib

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
            if not _num(v):
                raise InputError(f"factor {f.parameter}: nominal value {v!r} is not a number", file=str(spec.path),
                                 line=f.line)
    runs = build_design(spec, nominal_of, spreads if spec.design == "monte_carlo" else None)
    # analysis settings: the scenario's [analysis], then the DoE's
    settings = dict(sc.analysis)
    if isinstance(settings.get("requirement"), str):
        settings["requirement"] = str((sc.path.parent / settings["requirement"]).resolve())
    settings.update(spec.analysis)
    settings.setdefault("metric", "peak")
    from cosim.analysis.report import analysis_settings

    try:
        analysis_settings({k: v for k, v in settings.items() if k != "metric"}, Path("/"))
    except InputError as exc:
        raise InputError(f"[analysis]: {exc}", file=str(spec.path)) from None
    varying = []
    for r in runs:
        for p in r:
            if p not in varying:
                varying.append(p)
    digest = hashlib.sha256(json.dumps({
        "runs": runs, "base": {k: repr(v) for k, v in base_over.items()}, "scenario": sc.text,
        "scenario_path": str(sc.path), "analysis": settings, "motorization": spec.motorization,
        "spreads": spreads}, sort_keys=True, default=repr).encode()).hexdigest()
    return DoePlan(spec, sc, runs, spreads, settings, digest, varying)


# --------------------------------------------------------------------------------------------
# One run (executes in a worker)
# --------------------------------------------------------------------------------------------
def make_tasks(plan: DoePlan, ids: list[int]) -> list[dict]:
    """One task per run: everything a worker needs, files included (the requirement is loaded here,
    the parameter sets are in the scenario), so a remote dask worker needs only the FMUs."""
    from cosim.analysis.report import analysis_settings

    resolved = analysis_settings({k: v for k, v in plan.analysis.items() if k != "metric"}, Path("/"))
    return [{"run_id": i, "values": plan.runs[i], "scenario": plan.scenario, "analysis": resolved,
             "motorization": plan.spec.motorization, "spreads": plan.spreads} for i in ids]


def _test_hook(run_id: int) -> None:
    spec = os.environ.get(CRASH_ENV)
    if not spec:
        return
    for item in spec.split(","):
        rid, _, mode = item.strip().partition(":")
        if rid.strip().isdigit() and int(rid) == run_id:
            mode = mode or "segv"
            if mode == "segv":
                os.kill(os.getpid(), signal.SIGSEGV)
                time.sleep(5)
            elif mode == "exit":
                os._exit(3)
            elif mode == "hang":
                time.sleep(3600)
            else:
                raise RuntimeError(f"test hook: run {run_id} fails on purpose")


def _pick_channels(columns, data, wanted):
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


def execute_run(task: dict) -> dict:
    """Run one point of the design and analyse it; never raises (errors become a failed status)."""
    t0 = time.perf_counter()
    run_id = task["run_id"]
    out = {"run_id": run_id, "status": "failed", "error": None, "report": None, "spectra": None,
           "worker": f"{socket.gethostname()}:{os.getpid()}"}
    report: dict = {"run": run_id, "parameters": task["values"]}
    try:
        _test_hook(run_id)
        sc = copy.deepcopy(task["scenario"])
        apply_overrides(sc, task["values"])
        if task.get("motorization") is not None:
            from cosim.analysis.motorization import analyze_scenario

            try:
                mres = analyze_scenario(sc, task.get("spreads"), task["motorization"])
                report["motorization"] = mres.to_dict() if mres is not None else None
            except InputError:
                raise
            except Exception as exc:  # the analysis of a strange unit set must not lose the run
                report["motorization"] = {"error": f"{type(exc).__name__}: {exc}"}
        from cosim.engine.master import run_scenario

        res = run_scenario(sc, progress=False)
        report["result"] = {"completed": res.completed, "stop_reason": res.stop_reason, "steps": res.steps,
                            "error": res.error}
        if res.stop_reason == "interrupted":
            out["status"] = "interrupted"
            out["error"] = res.error
        elif not res.completed:
            out["error"] = res.error
        else:
            report["analysis"], out["spectra"] = _analyse(res, task["analysis"])
            out["status"] = "ok"
    except Exception as exc:
        out["error"] = f"{type(exc).__name__}: {exc}"
    out["report"] = report
    out["wall_time_s"] = time.perf_counter() - t0
    return out


def _analyse(res, settings: tuple):
    from cosim.analysis.spectra import analyze, channel_results, strip_spectra, uniform_channels

    bands, requirement, settle, wanted = settings
    channels = _pick_channels(res.columns, res.data, wanted)
    if not channels:
        raise InputError("the run recorded no load channel (Fx, Fy, Fz, Tx, Ty, Tz) to analyse")
    time_, channels = uniform_channels(res.time, channels)  # variable step (ECCO): resample
    full = analyze(time_, channels, bands, requirement, settle)
    f_max = max(hi for _, hi in bands) if bands else None
    spectra = {}
    for ch, r in channel_results(full).items():
        f_a, a = r["_spectra"][0], r["_spectra"][1]
        sel = f_a <= f_max if f_max else slice(None)
        spectra[ch] = (np.asarray(f_a[sel], dtype=np.float64), np.asarray(a[sel], dtype=np.float32))
    return strip_spectra(full), spectra


def _crashed(task: dict, exitcode) -> dict:
    if exitcode is not None and exitcode < 0:
        try:
            what = f"killed by signal {signal.Signals(-exitcode).name}"
        except ValueError:
            what = f"killed by signal {-exitcode}"
    else:
        what = f"exited with status {exitcode}"
    return {"run_id": task["run_id"], "status": "failed", "report": {"run": task["run_id"],
                                                                      "parameters": task["values"]},
            "error": f"worker process died ({what}) during the run", "spectra": None, "wall_time_s": None,
            "worker": None}


# --------------------------------------------------------------------------------------------
# Executors
# --------------------------------------------------------------------------------------------
# Modules a run imports lazily: a worker imports them while the parent plans the sweep, so its
# first run does not pay for them (scipy.signal alone is about half a second).  Not pythonfmu:
# the FMUs import their own bundled copy from their resources folder.
WARM_MODULES = ("cosim.engine.master", "cosim.analysis.motorization", "cosim.analysis.spectra", "cosim.analysis.report",
                "cosim.analysis.records",
                "fmpy.fmi2", "fmpy.fmi3", "fmpy.validation", "lxml.etree", "scipy.integrate", "xml.dom.minidom")


def _warm_up() -> None:
    import importlib

    for name in WARM_MODULES:
        try:
            importlib.import_module(name)
        except Exception:  # an optional module missing here fails the run that needs it, as before
            pass


class _ExtractionCache:
    """Per worker process: every FMU archive is checked and extracted once (keyed by the SHA-256 of
    its bytes); each run gets a fresh private copy of that extraction.

    Installed in place of :func:`cosim.fmi.archive.safe_extract` as :mod:`cosim.fmi.unit` uses it, in the
    pool's worker processes only.  A run still gets its own folder (new path: the FMU's shared library
    is loaded afresh, and what an FMU writes into its folder is gone after the run, as before); only
    the zip checks and the decompression are done once.  The pristine extraction is made from the
    very bytes that were hashed.  Everything lives under ``root`` (one folder per sweep, removed by
    the parent at the end, also what a crashed worker leaves behind).
    """

    def __init__(self, root: Path, extract):
        self.root = Path(root) / f"w{os.getpid()}"
        self.root.mkdir(parents=True, exist_ok=True)
        self._extract = extract  # the real safe_extract
        self._pristine: dict[str, Path] = {}

    def __call__(self, fmu) -> Path:
        import shutil
        import tempfile

        fmu = Path(fmu)
        try:
            data = fmu.read_bytes()
        except OSError:
            return self._extract(fmu)  # names the problem as safe_extract does
        sha = hashlib.sha256(data).hexdigest()
        src = self._pristine.get(sha)
        if src is None or not src.is_dir():
            copy_path = self.root / f"{sha[:32]}.fmu"
            copy_path.write_bytes(data)
            try:
                tmp = self._extract(copy_path)
            except InputError:  # report it against the scenario's file, not the private copy
                return self._extract(fmu)
            finally:
                copy_path.unlink(missing_ok=True)
            src = self.root / sha[:32]
            shutil.rmtree(src, ignore_errors=True)
            shutil.move(tmp, src)
            self._pristine[sha] = src
        target = Path(tempfile.mkdtemp(prefix="cosim_fmu_", dir=self.root))
        try:
            shutil.copytree(src, target, symlinks=False, dirs_exist_ok=True)
        except BaseException:
            shutil.rmtree(target, ignore_errors=True)
            raise
        return target


def _worker_main(conn, cache_root: str | None = None) -> None:
    """Worker process: warm up, then receive a task, run it, send the result; None ends the loop."""
    try:
        os.setsid()  # own session: a Ctrl-C at the terminal stops the sweep, not the run in flight
    except OSError:
        pass
    _warm_up()
    if cache_root:
        from cosim.fmi import unit as units

        units.safe_extract = _ExtractionCache(Path(cache_root), units.safe_extract)
    while True:
        try:
            task = conn.recv()
        except (EOFError, OSError):
            task = None
        if task is None:
            break
        conn.send(execute_run(task))
    # Leave without interpreter finalization: a process that has loaded and freed pythonfmu FMUs
    # sometimes aborts in the C-level teardown after Py_Finalize ("corrupted double-linked list",
    # SIGABRT); every result has been sent, so nothing is lost by skipping it.
    import sys

    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(0)


# One BLAS/OpenMP thread per worker: the pool already fills the cores with processes, and
# OpenBLAS's own threads (one per core each, spinning after every call) made two workers on two
# cores 9 % slower per run than one alone; with one thread each, 3.6 % (benchmarks/doe_throughput.py:
# speed-up 1.57 -> 1.78 on 16 runs of 1.5 s).  A value the user has set is kept.
WORKER_THREAD_ENV = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")


class _Worker:
    def __init__(self, ctx, cache_root: str | None = None):
        self.conn, child = ctx.Pipe(duplex=True)
        self.proc = ctx.Process(target=_worker_main, args=(child, cache_root), daemon=True,
                                name="cosim-doe-worker")
        # a spawned child takes os.environ as it is at start(): set the limits for it only
        added = [k for k in WORKER_THREAD_ENV if k not in os.environ]
        for k in added:
            os.environ[k] = "1"
        try:
            self.proc.start()
        finally:
            for k in added:
                os.environ.pop(k, None)
        child.close()
        self.task = None
        self.started = 0.0
        self.used = False  # has received a task (an unused worker may still be importing: killed at once)

    def send(self, task: dict) -> None:
        self.conn.send(task)
        self.task, self.started, self.used = task, time.monotonic(), True

    def stop(self, kill: bool = False) -> None:
        self.request_stop(kill)
        self.join()

    def request_stop(self, kill: bool = False) -> None:
        if kill or not self.used:
            if self.proc.is_alive():
                self.proc.kill()
        else:
            try:
                self.conn.send(None)
            except (OSError, BrokenPipeError):
                pass

    def join(self) -> None:
        self.proc.join(timeout=5)
        if self.proc.is_alive():
            self.proc.kill()
            self.proc.join(timeout=5)
        self.conn.close()


class _Pool:
    """``n`` spawned worker processes; started as soon as the pool is made (the parent plans the
    sweep meanwhile), run with :meth:`run`, ended with :meth:`close`."""

    def __init__(self, n: int, cache: bool = True):
        import tempfile

        self.ctx = multiprocessing.get_context("spawn")
        self.cache_root = tempfile.mkdtemp(prefix="cosim_doe_fmus_") if cache else None
        self.workers: list[_Worker] = []
        try:
            for _ in range(max(0, n)):
                self.workers.append(_Worker(self.ctx, self.cache_root))
        except BaseException:
            self.close()
            raise

    def _replace(self, i: int) -> _Worker:
        self.workers[i].stop(kill=True)
        self.workers[i] = _Worker(self.ctx, self.cache_root)
        return self.workers[i]

    def _dispatch(self, i: int, pending) -> None:
        if not pending:
            return
        t = pending.popleft()
        try:
            self.workers[i].send(t)
        except (OSError, BrokenPipeError):  # died while idle: replace, retry the task
            self._replace(i).send(t)

    def run(self, tasks: list[dict], on_result, timeout: float | None = None) -> None:
        """Run ``tasks`` (in order; one run per task) and call ``on_result(result)`` as each ends.

        A worker that dies mid-run yields a failed result for that run and is replaced; a run longer
        than ``timeout`` seconds is killed and failed.  A worker that returns a result gets its next
        task before the parent writes the result, so it never waits for the parent.
        """
        from collections import deque
        from multiprocessing.connection import wait

        pending = deque(tasks)
        while len(self.workers) > len(pending):  # more workers than runs: drop the spares
            self.workers.pop().stop()
        if not pending:
            return
        if not self.workers:
            self.workers.append(_Worker(self.ctx, self.cache_root))
        for i in range(len(self.workers)):
            self._dispatch(i, pending)
        while any(w.task is not None for w in self.workers):
            busy = [w for w in self.workers if w.task is not None]
            wait_s = 1.0
            if timeout:
                now = time.monotonic()
                wait_s = min(wait_s, max(0.0, min(w.started + timeout - now for w in busy)) + 0.01)
            wait([w.conn for w in busy] + [w.proc.sentinel for w in busy], timeout=wait_s)
            done = []
            for i, w in enumerate(self.workers):
                if w.task is None:
                    continue
                result = None
                if w.conn.poll():
                    try:
                        result = w.conn.recv()
                    except (EOFError, OSError):
                        result = None
                if result is not None:
                    w.task = None
                    self._dispatch(i, pending)
                    done.append(result)
                    continue
                if not w.proc.is_alive():
                    w.proc.join()
                    task, code = w.task, w.proc.exitcode
                    w.task = None
                    self._replace(i)
                    self._dispatch(i, pending)
                    done.append(_crashed(task, code))
                elif timeout and time.monotonic() - w.started > timeout:
                    task = w.task
                    w.task = None
                    self._replace(i)
                    self._dispatch(i, pending)
                    res = _crashed(task, None)
                    res["error"] = f"timed out after {timeout:g} s (worker killed)"
                    done.append(res)
            for res in done:
                on_result(res)

    def close(self) -> None:
        """Stop every worker (a busy one is killed) and remove the extraction cache."""
        import shutil

        workers, self.workers = self.workers, []
        for w in workers:
            w.request_stop(kill=w.task is not None)
        for w in workers:
            w.join()
        if self.cache_root:
            shutil.rmtree(self.cache_root, ignore_errors=True)
            self.cache_root = None


def run_local(tasks: list[dict], workers: int, on_result, timeout: float | None = None,
              pool: _Pool | None = None) -> None:
    """Run ``tasks`` on ``workers`` spawned processes, one run per task; ``on_result(result)`` as each ends.

    A worker that dies mid-run yields a failed result for that run and is replaced; a run longer
    than ``timeout`` seconds is killed and failed.  ``pool``: workers started earlier (left open).
    """
    if workers <= 0:  # in this process: no isolation (debugging)
        for t in tasks:
            on_result(execute_run(t))
        return
    own = pool is None
    if own:
        pool = _Pool(min(workers, len(tasks)))
    try:
        pool.run(tasks, on_result, timeout)
    finally:
        if own:
            pool.close()


@dataclass
class _FmuBundle:
    """The FMU files of a sweep, shipped once to every dask worker: ``{unit: (name, sha256, bytes)}``."""

    files: dict


_BUNDLE_DIRS: dict[str, Path] = {}


def _localize(task: dict, bundle: _FmuBundle | None) -> dict:
    """On a dask worker: use the scenario's FMU files if they are the same bytes here, else the bundle's."""
    if bundle is None:
        return task
    import tempfile

    sc = copy.deepcopy(task["scenario"])
    for unit, (name, sha, data) in bundle.files.items():
        spec = sc.units[unit]
        try:
            if hashlib.sha256(spec.fmu.read_bytes()).hexdigest() == sha:
                continue
        except OSError:
            pass
        d = _BUNDLE_DIRS.get(sha)
        if d is None or not (d / name).is_file():
            d = Path(tempfile.mkdtemp(prefix="cosim_doe_fmus_"))
            (d / name).write_bytes(data)
            _BUNDLE_DIRS[sha] = d
        spec.fmu = d / name
    return {**task, "scenario": sc}


def _dask_run(task: dict, bundle: _FmuBundle | None) -> dict:
    return execute_run(_localize(task, bundle))


def run_dask(tasks: list[dict], address: str, on_result, tag: str = "") -> None:
    """Run ``tasks`` on the dask.distributed cluster at ``address`` (``tcp://HOST:PORT``).

    A worker that dies mid-run is restarted by its nanny and the scheduler retries the task
    (``distributed.scheduler.allowed-failures``); a task that keeps killing workers ends as
    ``KilledWorker``, recorded as a failed run.
    """
    try:
        from distributed import Client, as_completed
    except ImportError:
        raise InputError("--scheduler needs dask.distributed: pip install 'dask[distributed]'") from None
    try:
        client = Client(address, timeout=30)
    except Exception as exc:
        raise InputError(f"--scheduler {address}: cannot connect: {exc}") from None
    try:
        files = {}
        if tasks:
            for unit, spec in tasks[0]["scenario"].units.items():
                data = spec.fmu.read_bytes()
                files[unit] = (spec.fmu.name, hashlib.sha256(data).hexdigest(), data)
        bundle = client.scatter(_FmuBundle(files), broadcast=True, hash=False)
        futures = {}
        for t in tasks:
            fut = client.submit(_dask_run, t, bundle, key=f"cosim-doe-{tag}-{t['run_id']:04d}", pure=False)
            futures[fut.key] = (fut, t)
        for fut in as_completed([f for f, _ in futures.values()]):
            task = futures[fut.key][1]
            try:
                res = fut.result()
            except Exception as exc:
                res = _crashed(task, None)
                res["error"] = f"dask task failed: {type(exc).__name__}: {exc}"
            fut.release()
            on_result(res)
    finally:
        client.close()


# --------------------------------------------------------------------------------------------
# Outputs
# --------------------------------------------------------------------------------------------
def run_dir(out: Path, run_id: int) -> Path:
    return out / "runs" / f"{run_id:04d}"


def _json_default(o):
    if isinstance(o, np.floating | np.integer):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(type(o))


def _write_json(path: Path, data) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data, indent=2, default=_json_default))
    os.replace(tmp, path)


def write_run(out: Path, res: dict) -> None:
    """One run's folder; ``status.json`` is written last (a folder without it is not done)."""
    d = run_dir(out, res["run_id"])
    d.mkdir(parents=True, exist_ok=True)
    st = d / "status.json"
    if st.exists():
        st.unlink()
    rep = res.get("report") or {}
    _write_json(d / "params.json", {"run": res["run_id"], "parameters": rep.get("parameters", {})})
    _write_json(d / "report.json", rep)
    if res.get("spectra"):
        arrays = {}
        for ch, (f, a) in res["spectra"].items():
            arrays[f"{ch}_freq_hz"] = f
            arrays[f"{ch}_amplitude"] = a
        tmp = d / "spectra.tmp.npz"
        np.savez_compressed(tmp, **arrays)
        os.replace(tmp, d / "spectra.npz")
    _write_json(st, {"run": res["run_id"], "status": res["status"], "error": res.get("error"),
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


def band_label(lo: float, hi: float) -> str:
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
    from cosim.analysis.report import analysis_settings

    bands, requirement, _, wanted = analysis_settings({k: v for k, v in plan.analysis.items() if k != "metric"},
                                                      Path("/"))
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
            cols += [f"{ch}_pass", f"{ch}_worst_margin_db"]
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


def _cell(v) -> str:
    if v is None:
        return ""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return repr(v)
    return str(v)


def write_summary(out: Path, cols: list[str], rows: list[dict]) -> Path:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(cols)
    for row in rows:
        w.writerow([_cell(row.get(c)) for c in cols])
    path = out / "summary.csv"
    tmp = out / "summary.csv.tmp"
    tmp.write_text(buf.getvalue())
    os.replace(tmp, path)
    return path


# --------------------------------------------------------------------------------------------
# Sensitivity
# --------------------------------------------------------------------------------------------
def _numeric(values) -> np.ndarray | None:
    try:
        x = np.array([float(v) for v in values], dtype=float)
    except (TypeError, ValueError):
        return None
    return x if np.all(np.isfinite(x)) else None


def sensitivity(plan: DoePlan, rows: list[dict], channels: list[str], bands) -> dict:
    """Ranking of the parameters per channel and band.

    Response ``y = log10(band level)`` (``metric``: peak FFT line amplitude or band rms) of the
    successful runs; inputs ``x`` the varied parameters (log10 for log-scaled factors).

    - ``src``: standardized regression coefficient ``b_j std(x_j) / std(y)`` of the least-squares
      fit ``y = b0 + sum b_j x_j`` (Pearson correlation when there are fewer runs than
      parameters + 2); ``r2`` the fit's coefficient of determination;
    - ``main_effect_db``: ``20 (max - min)`` of the mean of ``y`` over the runs sharing one level
      of the parameter (quintile bins when it has more than 10 distinct values), in dB.

    The ranking sorts by ``|src|``.
    """
    metric = plan.analysis.get("metric", "peak")
    ok = [r for r in rows if r.get("status") == "ok"]
    factors = {f.parameter: f for f in plan.spec.factors}
    xs = {}
    for p in plan.varying:
        x = _numeric([r.get(p) for r in ok])
        if x is None or len(x) < 2 or np.ptp(x) == 0:
            continue
        f = factors.get(p)
        if f is not None and f.log_scale and np.all(x > 0):
            x = np.log10(x)
        xs[p] = x
    out: dict = {"method": "standardized regression coefficients of log10(level); main effects in dB",
                 "metric": metric, "runs": len(ok), "channels": {}}
    for ch in channels:
        for lo, hi in bands:
            band = band_label(lo, hi)
            y = _numeric([r.get(f"{ch}_{band}_{metric}") for r in ok])
            if y is None or len(y) < 2 or not xs:
                continue
            y = np.log10(np.maximum(y, 1e-300))
            out["channels"].setdefault(ch, {})[band] = _rank(xs, y)
    return out


def _rank(xs: dict[str, np.ndarray], y: np.ndarray) -> dict:
    names = list(xs)
    sy = float(np.std(y))
    n = len(y)
    src = {p: 0.0 for p in names}
    r2 = None
    method = "regression"
    if sy > 0:
        z = np.column_stack([(xs[p] - xs[p].mean()) / xs[p].std() for p in names])
        if n >= len(names) + 2:
            coef, *_ = np.linalg.lstsq(np.column_stack([np.ones(n), z]), y, rcond=None)
            src = {p: float(coef[j + 1] / sy) for j, p in enumerate(names)}
            fit = np.column_stack([np.ones(n), z]) @ coef
            r2 = float(1.0 - np.sum((y - fit) ** 2) / np.sum((y - y.mean()) ** 2))
        else:
            method = "correlation"
            src = {p: float(np.corrcoef(xs[p], y)[0, 1]) for p in names}
    effects = {}
    for p in names:
        x = xs[p]
        uniq = np.unique(x)
        if len(uniq) <= 10:
            groups = [y[x == u] for u in uniq]
        else:
            edges = np.quantile(x, np.linspace(0, 1, 6))
            idx = np.clip(np.searchsorted(edges, x, side="right") - 1, 0, 4)
            groups = [y[idx == k] for k in range(5) if np.any(idx == k)]
        means = [g.mean() for g in groups if len(g)]
        effects[p] = float(20.0 * (max(means) - min(means))) if means else 0.0
    ranking = sorted(names, key=lambda p: (-abs(src[p]), -effects[p], p))
    return {"method": method, "r2": r2, "level_range_db": float(20.0 * (y.max() - y.min())),
            "ranking": [{"parameter": p, "src": src[p], "main_effect_db": effects[p]} for p in ranking]}


# --------------------------------------------------------------------------------------------
# Figures
# --------------------------------------------------------------------------------------------
def _short(p: str) -> str:
    return p.split(".", 1)[-1]


def _run_label(plan: DoePlan, params: dict, run_id: int) -> str:
    parts = [f"{_short(p)}={params[p]:.4g}" if _num(params.get(p)) else f"{_short(p)}={params.get(p)}"
             for p in plan.varying[:3] if p in params]
    return f"{run_id:04d} " + ", ".join(parts)


def write_figures(plan: DoePlan, out: Path, rows: list[dict], channels: list[str], sens: dict) -> list[Path]:
    """Overlay of the runs' spectra per band (paper Figs. 15-18), waterfall, band levels per factor."""
    from cosim.analysis.plots import pyplot
    from cosim.analysis.records import CHANNEL_UNITS
    from cosim.analysis.report import analysis_settings

    plt = pyplot()
    bands, requirement, _, _ = analysis_settings({k: v for k, v in plan.analysis.items() if k != "metric"}, Path("/"))
    metric = plan.analysis.get("metric", "peak")
    fig_dir = out / "figures"
    fig_dir.mkdir(exist_ok=True)
    ok = [r for r in rows if r.get("status") == "ok"]
    spectra: dict[str, list] = {}
    for r in ok:
        rid = int(r["run"])
        try:
            with np.load(run_dir(out, rid) / "spectra.npz") as z:
                for key in z.files:
                    if key.endswith("_freq_hz"):
                        ch = key[: -len("_freq_hz")]
                        spectra.setdefault(ch, []).append((rid, z[key], z[f"{ch}_amplitude"]))
        except (OSError, KeyError, ValueError):
            continue
    files = []
    # colour by the top-ranked parameter of the first band of the first channel
    top = None
    for ch_sens in sens.get("channels", {}).values():
        for entry in ch_sens.values():
            if entry["ranking"]:
                top = entry["ranking"][0]["parameter"]
                break
        if top:
            break
    cmap = plt.get_cmap("viridis")
    for ch, items in spectra.items():
        unit = CHANNEL_UNITS.get(ch, "")
        params = {rid: (plan.runs[rid] if rid < len(plan.runs) else {}) for rid, _, _ in items}
        if top and all(_num(params[rid].get(top)) for rid, _, _ in items):
            vals = np.array([float(params[rid][top]) for rid, _, _ in items])
            lo_v, hi_v = vals.min(), vals.max()
            f_log = plan.spec.factors and any(f.parameter == top and f.log_scale for f in plan.spec.factors)
            use_log = bool(f_log and lo_v > 0)
            if use_log:
                vals, lo_v, hi_v = np.log10(vals), math.log10(lo_v), math.log10(hi_v)
            colours = [cmap(0.9 * (v - lo_v) / (hi_v - lo_v) if hi_v > lo_v else 0.5) for v in vals]
            colour_key = (f"log10 {top}" if use_log else top, lo_v, hi_v)
        else:
            colours = [cmap(0.9 * k / max(1, len(items) - 1)) for k in range(len(items))]
            colour_key = ("run", 0.0, float(max(1, len(items) - 1)))
        legend = len(items) <= 12
        for lo, hi in bands:
            fig, ax = plt.subplots(figsize=(8, 4))
            for (rid, f, a), col in zip(items, colours, strict=True):
                sel = (f >= lo) & (f <= hi) & (f > 0)
                if np.any(sel):
                    ax.semilogy(f[sel], np.maximum(a[sel], 1e-16), lw=0.8, color=col,
                                label=_run_label(plan, params[rid], rid) if legend else None)
            axis = None
            if requirement is not None:
                from cosim.analysis.requirements import MASK_AXES

                axis = MASK_AXES.get(ch)
                for b in requirement.bands:
                    if axis and axis in b and b["f_hi"] > lo and b["f_lo"] < hi:
                        ax.hlines(b[axis], max(lo, b["f_lo"]), min(hi, b["f_hi"]), colors="r", lw=1.5)
            ax.set_xlabel("frequency [Hz]")
            ax.set_ylabel(f"{ch} FFT amplitude [{unit}]")
            ax.set_title(f"{plan.spec.title}: {ch} [{lo:g}:{hi:g}] Hz")
            ax.grid(True, which="both", alpha=0.3)
            if legend:
                ax.legend(fontsize=7)
            else:  # many runs: a colour bar names the colouring parameter
                from matplotlib.cm import ScalarMappable
                from matplotlib.colors import LinearSegmentedColormap, Normalize

                key, k_lo, k_hi = colour_key
                sub = LinearSegmentedColormap.from_list("sub", [cmap(0.0), cmap(0.45), cmap(0.9)])
                fig.colorbar(ScalarMappable(Normalize(k_lo, k_hi if k_hi > k_lo else k_lo + 1), sub), ax=ax,
                             label=key)
            fig.tight_layout()
            path = fig_dir / f"overlay_{ch}_{band_label(lo, hi)}.png"
            fig.savefig(path, dpi=110)
            plt.close(fig)
            files.append(path)
        # waterfall: one row per run (run id order), colour = dB re 1 unit
        f_ref = items[0][1]
        if all(len(f) == len(f_ref) for _, f, _ in items) and len(f_ref) > 2:
            fig, ax = plt.subplots(figsize=(8, max(3.0, 0.25 * len(items) + 1.5)))
            img = np.array([20 * np.log10(np.maximum(a[1:], 1e-16)) for _, _, a in items])
            top_db = float(np.max(img))
            df = f_ref[2] - f_ref[1]
            f_edges = np.concatenate([f_ref[1:] - 0.5 * df, [f_ref[-1] + 0.5 * df]])
            im = ax.pcolormesh(f_edges, np.arange(len(items) + 1) - 0.5, img, cmap="magma", vmin=top_db - 120,
                               vmax=top_db, shading="flat")
            ax.set_yticks(range(len(items)))
            ax.set_yticklabels([_run_label(plan, params[rid], rid) for rid, _, _ in items], fontsize=6)
            ax.set_xscale("log")
            ax.set_xlabel("frequency [Hz]")
            ax.set_title(f"{plan.spec.title}: {ch} spectra (dB re 1 {unit})")
            fig.colorbar(im, ax=ax, label="dB")
            fig.tight_layout()
            path = fig_dir / f"waterfall_{ch}.png"
            fig.savefig(path, dpi=110)
            plt.close(fig)
            files.append(path)
    # band levels against each varied parameter
    chans = channels
    params_num = [p for p in plan.varying if _numeric([r.get(p) for r in ok]) is not None][:6]
    for ch in chans:
        if not params_num or not ok:
            break
        fig, axes = plt.subplots(1, len(params_num), figsize=(4 * len(params_num), 3.6), squeeze=False)
        for ax, p in zip(axes[0], params_num, strict=True):
            x = _numeric([r.get(p) for r in ok])
            uniq = np.unique(x)
            for k, (lo, hi) in enumerate(bands):
                col = f"{ch}_{band_label(lo, hi)}_{metric}"
                y = _numeric([r.get(col) for r in ok])
                if y is None:
                    continue
                y = np.maximum(y, 1e-16)
                colour = f"C{k}"
                if len(uniq) <= 10:  # main effect: geometric mean per level, runs as faint points
                    means = [float(np.exp(np.mean(np.log(y[x == u])))) for u in uniq]
                    ax.semilogy(uniq, means, "o-", color=colour, ms=4, lw=1.0, label=f"[{lo:g}:{hi:g}] Hz")
                    if len(uniq) < len(x):
                        ax.semilogy(x, y, ".", color=colour, alpha=0.3, ms=4)
                else:
                    ax.semilogy(x, y, "o", color=colour, ms=3, label=f"[{lo:g}:{hi:g}] Hz")
            f = next((f for f in plan.spec.factors if f.parameter == p), None)
            if f is not None and f.log_scale and np.all(x > 0):
                pow2 = all(float(np.log2(v)).is_integer() for v in uniq)
                ax.set_xscale("log", base=2 if pow2 else 10)
                from matplotlib.ticker import NullFormatter

                ax.xaxis.set_minor_formatter(NullFormatter())
            ax.set_xlabel(p)
            ax.set_ylabel(f"{ch} band {metric} [{CHANNEL_UNITS.get(ch, '')}]")
            ax.grid(True, which="both", alpha=0.3)
        axes[0][0].legend(fontsize=7)
        fig.suptitle(f"{plan.spec.title}: {ch} band levels")
        fig.tight_layout()
        path = fig_dir / f"effects_{ch}.png"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        files.append(path)
    return files


# --------------------------------------------------------------------------------------------
# The sweep
# --------------------------------------------------------------------------------------------
@dataclass
class DoeOutcome:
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


def run_doe(doe: str | Path, out_dir: str | Path, workers: int | None = None, scheduler: str | None = None,
            resume: bool = False, retry_failed: bool = False, progress: bool = True, figures: bool = True,
            fmu_dir: str | Path | None = None, overrides: dict | None = None,
            timeout: float | None = None) -> DoeOutcome:
    """Run the DoE file ``doe`` into ``out_dir`` (see the module docstring)."""
    t0 = time.perf_counter()
    pool = None
    if not scheduler:
        workers, pool = _start_pool(doe, workers)
    try:
        plan = plan_doe(doe, fmu_dir, overrides)
        return _run_planned(plan, out_dir, t0, workers, scheduler, resume, retry_failed, progress, figures,
                            timeout, pool)
    finally:
        if pool is not None:
            pool.close()


def _start_pool(doe, workers: int | None) -> tuple[int | None, _Pool | None]:
    """Start the local pool before the sweep is planned: the workers' start-up (interpreter, imports)
    overlaps the parent's planning.  Returns the worker count (``[execution] workers`` or the CPU
    count when not given) and the pool (None for ``workers = 0`` or a DoE file that does not load:
    :func:`plan_doe` then reports the problem)."""
    try:
        spec = load_doe(doe)
    except InputError:
        return workers, None
    if workers is None:
        workers = int(spec.execution.get("workers", os.cpu_count() or 2))
    if workers <= 0:
        return workers, None
    try:
        n_runs = math.prod(len(factor_levels(f)) for f in spec.factors) if spec.design == "full_factorial" \
            else int(spec.n)
    except Exception:  # plan_doe names the problem
        return workers, None
    return workers, _Pool(min(workers, n_runs))


def _run_planned(plan, out_dir, t0, workers, scheduler, resume, retry_failed, progress, figures, timeout, pool):
    out = Path(out_dir)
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
            if not resume:
                raise InputError(f"{out} already holds a sweep: use --resume to continue it or choose another "
                                 f"folder")
            if old.get("digest") != plan.digest:
                raise InputError(f"{out}: the sweep there was started from another design (DoE, scenario or "
                                 f"settings changed); resume needs the same inputs", file=str(plan.spec.path))
        elif (out / "runs").is_dir() and any((out / "runs").iterdir()):
            raise InputError(f"{out}/runs is not empty and has no design.json: choose another folder")
        return _sweep(plan, out, design_path, t0, workers, scheduler, resume, retry_failed, progress, figures,
                      timeout, pool)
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


def _sweep(plan, out, design_path, t0, workers, scheduler, resume, retry_failed, progress, figures, timeout,
           pool=None):
    if not design_path.exists():
        _write_json(design_path, {
            "doe": str(plan.spec.path), "title": plan.spec.title, "scenario": str(plan.scenario.path),
            "design": plan.spec.design, "seed": plan.spec.seed, "n": len(plan.runs), "digest": plan.digest,
            "base": plan.spec.base, "factors": [f.parameter for f in plan.spec.factors],
            "spreads": plan.spreads if plan.spec.design == "monte_carlo" else {},
            "analysis": plan.analysis, "motorization": plan.spec.motorization,
            "runs": [{"run": i, "parameters": r} for i, r in enumerate(plan.runs)]})
    results: dict[int, dict] = {}
    todo, skipped = [], []
    for i in range(len(plan.runs)):
        prev = read_run(out, i) if resume else None
        if prev is not None and prev["status"] in ("ok", "failed") and not (
                retry_failed and prev["status"] == "failed"):
            results[i] = prev
            skipped.append(i)
        else:
            todo.append(i)
    if workers is None:
        workers = int(plan.spec.execution.get("workers", os.cpu_count() or 2))
    if timeout is None and "timeout" in plan.spec.execution:
        timeout = float(plan.spec.execution["timeout"])
    bar = None
    if progress and todo:
        try:
            from tqdm import tqdm

            bar = tqdm(total=len(todo), unit="run", desc=plan.spec.title[:30], mininterval=0.2)
        except Exception:
            bar = None
    ran: list[int] = []

    def on_result(res: dict) -> None:
        if res["status"] == "interrupted":  # not done: a resume runs it again
            return
        write_run(out, res)
        # as a resumed sweep reads it back from report.json: identical rows either way
        results[res["run_id"]] = json.loads(json.dumps(
            {k: res.get(k) for k in ("run_id", "status", "error", "report", "wall_time_s")}, default=_json_default))
        ran.append(res["run_id"])
        cols, rows = summary_rows(plan, results)
        write_summary(out, cols, rows)
        if bar is not None:
            bar.update(1)
            bar.set_postfix(failed=sum(1 for r in results.values() if r["status"] != "ok"))

    interrupted = False
    tasks = make_tasks(plan, todo)
    try:
        if scheduler:
            run_dask(tasks, scheduler, on_result, tag=plan.digest[:12])
        else:
            run_local(tasks, workers, on_result, timeout, pool=pool)
    except KeyboardInterrupt:
        interrupted = True
    finally:
        if pool is not None:  # before the summary and figures: no worker left running
            pool.close()
        if bar is not None:
            bar.close()
    cols, rows = summary_rows(plan, results)
    summary = write_summary(out, cols, rows)
    bands, _, channels = layout(plan, results)
    sens = sensitivity(plan, rows, channels, bands)
    _write_json(out / "sensitivity.json", sens)
    figs = []
    if figures and not interrupted and any(r["status"] == "ok" for r in rows):
        figs = write_figures(plan, out, rows, channels, sens)
    n_ok = sum(1 for r in rows if r["status"] == "ok")
    n_failed = sum(1 for r in rows if r["status"] != "ok")
    wall = time.perf_counter() - t0
    _write_json(out / "summary.json", {
        "title": plan.spec.title, "doe": str(plan.spec.path), "design": plan.spec.design, "runs": len(plan.runs),
        "done": len(rows), "ok": n_ok, "failed": n_failed, "failed_runs": [
            {"run": r["run"], "error": r.get("error")} for r in rows if r["status"] != "ok"],
        "ran_now": len(ran), "skipped": len(skipped), "wall_time_s": wall,
        "executor": f"dask {scheduler}" if scheduler else f"process pool ({workers} workers)",
        "interrupted": interrupted, "figures": [str(p.relative_to(out)) for p in figs]})
    return DoeOutcome(out, len(plan.runs), sorted(ran), skipped, n_ok, n_failed, wall, summary, sens, figs,
                      interrupted)
