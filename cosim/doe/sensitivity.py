"""Sensitivity of the band levels to the varied parameters (docs/doe.md section 5)."""

from __future__ import annotations

import numpy as np

from cosim.doe.outputs import band_label
from cosim.doe.plan import DoePlan


def numeric(values) -> np.ndarray | None:
    """The values as a finite float array, or None when one is not a number."""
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
        x = numeric([r.get(p) for r in ok])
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
            y = numeric([r.get(f"{ch}_{band}_{metric}") for r in ok])
            if y is None or len(y) < 2 or not xs:
                continue
            y = np.log10(np.maximum(y, 1e-300))
            out["channels"].setdefault(ch, {})[band] = rank(xs, y)
    return out


def rank(xs: dict[str, np.ndarray], y: np.ndarray) -> dict:
    """Regression (or correlation) coefficients and main effects of inputs ``xs`` on the response ``y``."""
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
