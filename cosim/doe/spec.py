"""The DoE file: ``Factor``, ``DoeSpec``, :func:`load_doe` and the parameter spreads (docs/doe.md section 1).

A DoE file names a base scenario, overrides applied to every run (``[base]``), factors
(``unit.parameter`` with levels, a range, or a distribution), a design, Monte Carlo, analysis,
motorization and execution settings.  :func:`load_doe` checks the structure only and names the line
of every problem; :func:`cosim.doe.plan.plan_doe` checks the factors against the base scenario.
"""

from __future__ import annotations

import re
import tomllib
from dataclasses import dataclass
from pathlib import Path

from cosim.errors import InputError
from cosim.model.files import read_text_bounded
from cosim.model.scenario import Scenario, find_line

DESIGNS = ("full_factorial", "latin_hypercube", "monte_carlo")
TOP_KEYS = frozenset({"title", "description", "scenario", "design", "seed", "n", "base", "factor", "monte_carlo",
                      "analysis", "motorization", "execution"})
FACTOR_KEYS = frozenset({"parameter", "levels", "range", "count", "scale", "distribution", "mean", "std", "spread",
                         "integer", "description"})
MC_KEYS = frozenset({"datasheet_spreads", "spreads", "exclude", "distribution", "truncate"})
ANALYSIS_KEYS = frozenset({"channels", "bands", "requirement", "settle_time", "metric"})
EXECUTION_KEYS = frozenset({"workers", "timeout"})
DISTRIBUTIONS = ("uniform", "normal", "loguniform")
METRICS = ("peak", "rms")
SPREAD_RE = re.compile(r"#.*?\bspread\s+([0-9]*\.?[0-9]+(?:[eE][-+]?[0-9]+)?)")


# --------------------------------------------------------------------------------------------
# DoE file
# --------------------------------------------------------------------------------------------
@dataclass
class Factor:
    """One ``[[factor]]`` of a DoE file: a parameter with levels, a range or a distribution.

    ``low``/``high``, ``mean``/``std`` are in the parameter's own unit; ``spread`` is a relative
    1-sigma; ``line`` is the line of ``parameter = ...`` in the file (error messages).
    """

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
    """A checked DoE file (structure only): what :func:`load_doe` returns."""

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


def flatten(d: dict, prefix: str = "") -> dict:
    """``{"a": {"b": 1}}`` -> ``{"a.b": 1}`` (TOML dotted keys of overrides and spreads)."""
    out = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(flatten(v, key + "."))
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


def is_number(v) -> bool:
    """A real number (int or float, not a bool)."""
    return isinstance(v, int | float) and not isinstance(v, bool)


def load_doe(path: str | Path) -> DoeSpec:
    """Read and validate a DoE TOML file (structure only).

    Parameters
    ----------
    path : the DoE file; its ``scenario`` and ``[analysis] requirement`` are relative to it.

    Returns
    -------
    DoeSpec
        The checked file; :func:`cosim.doe.plan.plan_doe` checks the factors against the scenario.

    Raises
    ------
    InputError
        Naming the file and line of the first problem.
    """
    path = Path(path)
    text = read_text_bounded(path, "DoE file")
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
    base = flatten(base)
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
            if not isinstance(r, list) or len(r) != 2 or not all(is_number(x) for x in r) or not r[1] > r[0]:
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
                if not is_number(f[k]):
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
    if not isinstance(mc["spreads"], dict) or not all(is_number(v) and v >= 0 for v in flatten(mc["spreads"]).values()):
        raise err("[monte_carlo] spreads must be a table \"unit.parameter\" = relative 1-sigma >= 0",
                  "monte_carlo", "spreads")
    mc["spreads"] = flatten(mc["spreads"])
    if not isinstance(mc["exclude"], list) or not all(isinstance(x, str) for x in mc["exclude"]):
        raise err("[monte_carlo] exclude must be a list of \"unit.parameter\"", "monte_carlo", "exclude")
    if mc["distribution"] not in ("normal", "uniform"):
        raise err("[monte_carlo] distribution must be normal or uniform", "monte_carlo", "distribution")
    if not is_number(mc["truncate"]) or mc["truncate"] <= 0:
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
    if "timeout" in ex and (not is_number(ex["timeout"]) or ex["timeout"] <= 0):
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
                text = read_text_bounded(base / ps, "parameter set")
            except InputError:  # the scenario's loader has refused or will refuse it with its reason
                text = ""
            for k, v in _spread_comments(text, u.get("parameter_section")).items():
                out[f"{name}.{k}"] = v
        for k, v in _spread_comments(sc.text, f"units.{name}.parameters").items():
            out[f"{name}.{k}"] = v
    return out


