"""Sensitivity of the band levels to the varied parameters (docs/doe.md section 5).

Response ``y = log10(band level)`` of the successful runs (20 y in dB), inputs the varied
parameters (log10 for log-scaled factors).  Two estimators of a parameter's main effect, chosen by
the design and by what finished:

- a **complete full factorial** (every run of the design succeeded): the level means, the
  balanced contrast of the design (every level of a factor meets every combination of the others);
- **anything else** (Latin hypercube, Monte Carlo, a full factorial with runs missing after an
  interrupt or a failure): the least-squares regression of the dB level on the standardised
  parameters (``numpy.linalg.lstsq``); the main effect is the fitted change of the level across the
  sampled range of the parameter, the others at their mean, with its 95 % interval (Student t,
  ``scipy.stats.t``) and the fit's R^2.  Level means of scattered points would be single runs, whose
  spread is the whole level range for every parameter.

A regression of P parameters needs P + 2 runs (intercept, P slopes and one residual degree of
freedom for R^2 and the intervals): with fewer successful runs the ranking is "not evaluated" with
the reason, and the output says how many runs of how many it had.
"""

from __future__ import annotations

import numpy as np

from cosim.doe.outputs import band_label
from cosim.doe.plan import DoePlan

LEVEL_MEANS = "level means of the complete full factorial"
REGRESSION = ("linear regression of the dB level on the standardised parameters (numpy.linalg.lstsq): "
              "fitted change across the sampled range, 95 % t interval")


def numeric(values) -> np.ndarray | None:
    """The values as a finite float array, or None when one is not a number."""
    try:
        x = np.array([float(v) for v in values], dtype=float)
    except (TypeError, ValueError):
        return None
    return x if np.all(np.isfinite(x)) else None


def needed_runs(n_parameters: int) -> int:
    """Successful runs a regression of ``n_parameters`` parameters needs: P + 2."""
    return n_parameters + 2


def sensitivity(plan: DoePlan, rows: list[dict], channels: list[str], bands) -> dict:
    """Ranking of the parameters per channel and band, with how many runs of how many it used.

    - ``src``: standardized regression coefficient ``b_j std(x_j) / std(y)`` of the least-squares
      fit ``y = b0 + sum b_j x_j`` (Pearson correlation when a complete full factorial has fewer runs
      than parameters + 2); ``r2`` the fit's coefficient of determination;
    - ``main_effect_db``: by :data:`LEVEL_MEANS` (``20 (max - min)`` of the mean of ``y`` over the
      runs sharing one level, quintile bins above 10 distinct values) for a complete full factorial,
      else by :data:`REGRESSION` (``|20 b_j| (max x_j - min x_j)``, with ``main_effect_ci_db``).

    ``status`` is ``"evaluated"`` or ``"not evaluated"`` (with ``reason``): too few successful
    runs for the regression.  The ranking sorts by ``|src|``.
    """
    metric = plan.analysis.get("metric", "peak")
    ok = [r for r in rows if r.get("status") == "ok"]
    planned = len(plan.runs)
    grid = plan.spec.design == "full_factorial" and len(ok) == planned
    factors = {f.parameter: f for f in plan.spec.factors}
    xs = {}
    for p in plan.varying:
        x = numeric([r.get(p) for r in ok])
        if x is None or len(x) < 2 or np.ptp(x) == 0:
            continue
        f = factors.get(p)
        if f is not None and f.log_scale and np.all(x > 0):
            x = np.log10(x)
        xs[p] = x
    out: dict = {"method": "standardized regression coefficients of log10(level); main effects in dB",
                 "metric": metric, "runs": len(ok), "runs_planned": planned, "runs_finished": len(rows),
                 "design": plan.spec.design, "main_effects": LEVEL_MEANS if grid else REGRESSION,
                 "status": "evaluated", "reason": None, "channels": {}}
    # the design's numeric parameters (not only those that varied in the runs that finished)
    n_params = sum(1 for p in plan.varying if numeric([r.get(p) for r in plan.runs]) is not None)
    if not grid and len(ok) < needed_runs(n_params):
        out["status"] = "not evaluated"
        out["reason"] = (f"{len(ok)} of {planned} runs succeeded ({len(rows)} finished); a regression of the "
                         f"{n_params} varied parameters needs at least {needed_runs(n_params)}")
    elif not xs:
        out["status"] = "not evaluated"
        out["reason"] = (f"no varied parameter took two numeric values in the {len(ok)} successful runs of "
                         f"{planned}")
    for ch in channels:
        for lo, hi in bands:
            band = band_label(lo, hi)
            y = numeric([r.get(f"{ch}_{band}_{metric}") for r in ok])
            if y is None or len(y) == 0:
                continue
            y = np.log10(np.maximum(y, 1e-300))
            if out["status"] == "not evaluated":
                entry = {"status": "not evaluated", "reason": out["reason"], "method": None, "r2": None,
                         "level_range_db": float(20.0 * (y.max() - y.min())), "ranking": []}
            else:
                entry = {"status": "evaluated", **rank(xs, y, "levels" if grid else "regression")}
            out["channels"].setdefault(ch, {})[band] = entry
    return out


def rank(xs: dict[str, np.ndarray], y: np.ndarray, main_effects: str = "levels") -> dict:
    """Regression (or correlation) coefficients and main effects of inputs ``xs`` on the response ``y``.

    ``main_effects``: ``"levels"`` (means per level: a complete full factorial) or ``"regression"``
    (from the least-squares fit; needs ``len(y) >= len(xs) + 2``).
    """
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
    ci: dict[str, float | None] = {p: None for p in names}
    if main_effects == "regression":
        effects, ci = _regression_effects(xs, y)
    else:
        effects = _level_effects(xs, y)
    ranking = sorted(names, key=lambda p: (-abs(src[p]), -effects[p], p))
    return {"method": method, "r2": r2, "level_range_db": float(20.0 * (y.max() - y.min())),
            "main_effect_method": "regression" if main_effects == "regression" else "level means",
            "ranking": [{"parameter": p, "src": src[p], "main_effect_db": effects[p], "main_effect_ci_db": ci[p]}
                        for p in ranking]}


def _level_effects(xs: dict[str, np.ndarray], y: np.ndarray) -> dict[str, float]:
    """``20 (max - min)`` of the mean of ``y`` per level (quintile bins above 10 levels), dB."""
    effects = {}
    for p, x in xs.items():
        uniq = np.unique(x)
        if len(uniq) <= 10:
            groups = [y[x == u] for u in uniq]
        else:
            edges = np.quantile(x, np.linspace(0, 1, 6))
            idx = np.clip(np.searchsorted(edges, x, side="right") - 1, 0, 4)
            groups = [y[idx == k] for k in range(5) if np.any(idx == k)]
        means = [g.mean() for g in groups if len(g)]
        effects[p] = float(20.0 * (max(means) - min(means))) if means else 0.0
    return effects


def _regression_effects(xs: dict[str, np.ndarray], y: np.ndarray) -> tuple[dict[str, float], dict[str, float]]:
    """Main effects (dB) from the least-squares fit of ``20 y`` on the standardised parameters
    ``z_j``: ``|c_j| (max z_j - min z_j)``, and the half-widths of their 95 % intervals
    ``t(0.975, n - P - 1) se(c_j) (max z_j - min z_j)``."""
    from scipy import stats

    names = list(xs)
    n, k = len(y), len(names)
    if n < needed_runs(k):
        raise ValueError(f"a regression of {k} parameters needs {needed_runs(k)} runs, not {n}")
    z = {p: (xs[p] - xs[p].mean()) / xs[p].std() for p in names}  # standardised: a well-conditioned fit
    a = np.column_stack([np.ones(n)] + [z[p] for p in names])
    y_db = 20.0 * y
    coef, *_ = np.linalg.lstsq(a, y_db, rcond=None)
    dof = n - k - 1
    s2 = float(np.sum((y_db - a @ coef) ** 2)) / dof
    se = np.sqrt(np.maximum(np.diag(s2 * np.linalg.pinv(a.T @ a)), 0.0))
    t = float(stats.t.ppf(0.975, dof))
    span = {p: float(np.ptp(z[p])) for p in names}
    effects = {p: float(abs(coef[j + 1]) * span[p]) for j, p in enumerate(names)}
    ci = {p: float(t * se[j + 1] * span[p]) for j, p in enumerate(names)}
    return effects, ci
