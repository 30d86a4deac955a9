"""Bounded robust linear least squares of the hardware identification (:mod:`cosim.correlation.identify`).

Weighted residuals of the lines (``ln|m/d|`` and ``arg(m/d)``, unit variance by their weights) are
linear in the parameters' logarithms, an effect's coordinates and the facility delay of each record:
the fits of every subset of parameters, the subset with the lowest BIC, the jackknife over lines,
the covariance of an effect with the hardware marginalised, and the delay grid.  Small functions
with no model run, tested one by one (tests/test_correlation_units.py).
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import numpy as np
from scipy import optimize

import cosim.correlation.criteria as criteria
import cosim.correlation.falsify as falsify

SOLE_LINE_SHARE = 0.99  # a line holding this share of a coordinate's information is its only evidence
ROBUST_SCALE = 3.0   # soft_l1 scale of the weighted residuals: 3 expected errors (beyond it a line is an outlier)
SUBSET_MARGIN = 2.0  # BIC a parameter must add to enter the subset


@dataclass
class SubsetFit:
    """A bounded robust fit of some parameters (indices ``subset``), the always-fitted coordinates of an
    effect (``extra``, unbounded) and the delay nuisance."""

    subset: tuple[int, ...]
    x: np.ndarray            # ln(value / current value) of the subset's parameters
    extra: np.ndarray        # steps of the effect's coordinates
    tau: float | np.ndarray  # s, residual delay (one per record when ``dcol`` has a column per record)
    resid: np.ndarray        # weighted residuals after the fit (linearised)
    bic: float
    cov: np.ndarray          # covariance of (x, extra) (statistical, from the weighted Jacobian)
    dof: int
    on_bound: bool = False


def delay_column(freqs: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """Jacobian column of the delay nuisance: ``arg`` of the model line moves by ``-2 pi f tau`` (tau in ms)."""
    n = len(freqs)
    return np.concatenate([np.zeros(n), -2e-3 * np.pi * np.asarray(freqs)]) * np.concatenate([weights, weights])


def fit_subset(jac: np.ndarray, r0: np.ndarray, dcol: np.ndarray, subset: tuple[int, ...], lo: np.ndarray,
               hi: np.ndarray, extra: np.ndarray | None = None, loss: str = "soft_l1") -> SubsetFit:
    """Bounded robust linear least squares ``r0 + J[:, subset] x + E e + dcol tau`` (weighted residuals).

    Parameters
    ----------
    jac : (m, p) weighted Jacobian per unit ln(parameter).
    r0 : (m,) weighted residuals of the current model.
    dcol : (m,) weighted Jacobian column of the delay (per ms), or (m, R): one column per record of a
        campaign (each record has its own facility delay).
    subset : indices of the parameters fitted (others stay).
    lo, hi : (p,) bounds of ln(value / current value).
    extra : (m, q) weighted Jacobian of coordinates always fitted, unbounded (an effect's), or None.
    loss : ``soft_l1`` (robust: lines an undeclared effect moves) or ``linear`` (every line is modelled).
    """
    sub = list(subset)
    ex = np.zeros((len(r0), 0)) if extra is None else extra
    a = np.column_stack([jac[:, sub], ex, dcol])
    k = a.shape[1]
    q = ex.shape[1]
    nd = 1 if np.ndim(dcol) == 1 else dcol.shape[1]  # delay nuisances: one per record
    lb = np.concatenate([lo[sub], np.full(q, -np.inf), [-5.0] * nd])
    ub = np.concatenate([hi[sub], np.full(q, np.inf), [5.0] * nd])
    x0 = np.clip(np.zeros(k), lb + 1e-9, ub - 1e-9)
    sol = optimize.least_squares(lambda x: r0 + a @ x, x0, jac=lambda x: a, bounds=(lb, ub), loss=loss,
                                 f_scale=ROBUST_SCALE, method="trf")
    res = r0 + a @ sol.x
    dof = max(len(res) - k, 1)
    s2 = max(float(np.sum(res ** 2)) / dof, 1.0)  # weights are 1/noise: unit variance is the noise's
    try:
        cov = s2 * np.linalg.inv(a.T @ a)
    except np.linalg.LinAlgError:
        cov = np.full((k, k), np.inf)
    ns = len(sub)
    span = hi[sub] - lo[sub]
    xs = sol.x[:ns]
    on = bool(np.any((xs - lo[sub] < falsify.ON_BOUND * span) | (hi[sub] - xs < falsify.ON_BOUND * span)))
    tau = float(sol.x[-1]) * 1e-3 if nd == 1 and np.ndim(dcol) == 1 else sol.x[-nd:] * 1e-3
    return SubsetFit(tuple(sub), xs, sol.x[ns:ns + q], tau, res, criteria.bic(res, k), cov[:-nd, :-nd], dof, on)


def best_subset(jac: np.ndarray, r0: np.ndarray, dcol: np.ndarray, lo: np.ndarray, hi: np.ndarray,
                extra: np.ndarray | None = None, loss: str = "soft_l1") -> tuple[SubsetFit, SubsetFit]:
    """The fit without parameters (delay and ``extra`` only) and the subset of parameters with the lowest
    BIC whose values are not on a bound (a bounded fit that hits its bound is not identified), a larger
    subset entering only by :data:`SUBSET_MARGIN`.  Exhaustive, smallest subsets first: at most 2^4 - 1."""
    p = jac.shape[1]
    base = fit_subset(jac, r0, dcol, (), lo, hi, extra, loss)
    best = base
    for size in range(1, p + 1):
        for sub in itertools.combinations(range(p), size):
            if not np.all(np.isfinite(jac[:, list(sub)])) or np.any(np.abs(jac[:, list(sub)]).sum(axis=0) == 0):
                continue
            f = fit_subset(jac, r0, dcol, sub, lo, hi, extra, loss)
            # a larger subset must beat the best smaller one by positive evidence (BIC 2, Kass & Raftery):
            # with a dozen residuals, ln n alone lets a third parameter in one time in ten
            if not f.on_bound and f.bic < best.bic - (SUBSET_MARGIN if len(sub) > len(best.subset) else 0.0):
                best = f
    return base, best


def jackknife_var(jac: np.ndarray, r0: np.ndarray, dcol: np.ndarray, subset: tuple[int, ...], lo: np.ndarray,
                  hi: np.ndarray, extra: np.ndarray | None, loss: str, groups: np.ndarray | None = None) -> np.ndarray:
    """Leave-one-line-out (jackknife) variance of the fitted ``(x, extra)``: ``(n-1)/n sum (t_i - t_mean)^2``.

    The statistical covariance treats the lines' errors as independent noise; a model-form error is
    not noise (the emulated hardware's friction law or damping law moves some lines and not others),
    and a parameter is only as certain as the lines agree on it.  Rows ``i`` and ``i + n`` of the
    residual vector are line ``i``'s log-amplitude and phase; ``groups`` (a line index per row) says
    which rows are one line where the residuals of several records are stacked.

    A replicate that leaves out the line carrying (nearly) all of a coordinate's information
    (:data:`SOLE_LINE_SHARE` of its column's squared norm: an effect seen on one line of the
    evidence) cannot estimate that coordinate: it is left out of that coordinate's sum, over the
    ``m`` replicates that can, ``(m-1)/m sum``.  A coordinate fewer than two replicates estimate has
    no disagreement to measure: 0 (its statistical variance stands).
    """
    if groups is None:
        groups = np.tile(np.arange(len(r0) // 2), 2)
    n = int(groups.max()) + 1 if len(groups) else 0
    cols = np.column_stack([jac[:, list(subset)]] + ([] if extra is None else [extra]))
    if n < 3:
        return np.full(cols.shape[1], np.inf)
    total = np.maximum(np.sum(cols ** 2, axis=0), 1e-300)
    fits, usable = [], []
    for i in range(n):
        keep = groups != i
        f = fit_subset(jac[keep], r0[keep], dcol[keep], subset, lo, hi, None if extra is None else extra[keep], loss)
        fits.append(np.concatenate([f.x, f.extra]))
        usable.append(np.sum(cols[keep] ** 2, axis=0) / total > 1.0 - SOLE_LINE_SHARE)
    t, ok = np.asarray(fits), np.asarray(usable)
    out = (n - 1) / n * np.sum((t - t.mean(axis=0)) ** 2, axis=0)
    for j in np.flatnonzero(~ok.all(axis=0)):
        tj = t[ok[:, j], j]
        m = len(tj)
        out[j] = (m - 1) / m * float(np.sum((tj - tj.mean()) ** 2)) if m >= 2 else 0.0
    return out


def marginal_cov(jac: np.ndarray, extra: np.ndarray, dcol: np.ndarray, r0: np.ndarray, prior: np.ndarray
                 ) -> np.ndarray:
    """Covariance of an effect's coordinates with the hardware's parameters marginalised over their prior.

    Linearised Gaussian posterior of ``(x, e, tau)`` for the weighted residuals
    ``r0 + J x + E e + dcol tau`` (unit variance, scaled by ``s^2 = max(RSS / dof, 1)`` of the
    unconstrained fit) with the prior ``x ~ N(0, diag(prior^2))``:
    ``cov = (A^T A / s^2 + diag(prior^-2, 0, 0))^-1``; the block of ``e`` is returned.  A parameter the
    record does not determine keeps its prior, and its correlation with the effect (a line on the
    output-body resonance moves with the stiffness) widens the effect's interval by what that prior
    allows; a parameter the record determines is held by the data.

    Parameters
    ----------
    jac : (m, p) weighted Jacobian per unit ln(parameter).
    extra : (m, q) weighted Jacobian per unit of the effect's coordinates.
    dcol : (m,) weighted Jacobian of the delay (per ms).
    r0 : (m,) weighted residuals at the current model.
    prior : (p,) 1-sigma of each parameter's ln(value) (its physical range, see :func:`prior_sigma`).
    """
    a = np.column_stack([jac, extra, dcol])
    n, k = a.shape
    p, q = jac.shape[1], extra.shape[1]
    sol, *_ = np.linalg.lstsq(a, -r0, rcond=None)
    s2 = max(float(np.sum((r0 + a @ sol) ** 2)) / max(n - k, 1), 1.0)
    info = a.T @ a / s2
    info[:p, :p] += np.diag(1.0 / np.asarray(prior) ** 2)
    try:
        return np.linalg.inv(info)[p:p + q, p:p + q]
    except np.linalg.LinAlgError:
        return np.full((q, q), np.inf)


def best_delay(q: np.ndarray, lines, w: np.ndarray, span: float = 5e-3, step: float = 1e-5) -> float:
    """Delay (s) that best aligns the phases of the ratios ``q`` (model / record): the grid point of
    ``[-span, span]`` maximising ``sum w^2 cos(arg q - 2 pi f tau)``.  A grid, not a linear fit: a
    delay of 2 ms wraps the phase of a 400 Hz line past pi."""
    taus = np.arange(-span, span + step / 2, step)
    ph = np.angle(q)[None, :] - 2 * np.pi * np.asarray(lines)[None, :] * taus[:, None]
    return float(taus[int(np.argmax((np.asarray(w) ** 2 * np.cos(ph)).sum(axis=1)))])


def subset_search(p: int, size: int) -> float:
    """Look-elsewhere term of a subset of ``size`` parameters chosen among the ``C(p, size)`` of that size
    (:func:`cosim.correlation.criteria.look_elsewhere`): the search is a choice among alternatives."""
    return criteria.look_elsewhere(math.comb(p, size)) if size else 0.0


def block_columns(cols: list[np.ndarray]) -> np.ndarray:
    """Stacked rows of several records with one column each: block-diagonal (one delay per record)."""
    out = np.zeros((sum(len(c) for c in cols), len(cols)))
    r = 0
    for j, c in enumerate(cols):
        out[r:r + len(c), j] = c
        r += len(c)
    return out


def line_groups(counts: list[int]) -> np.ndarray:
    """A line index per stacked row (each record's rows: its lines' log-amplitudes, then their phases)."""
    out, base = [], 0
    for n in counts:
        out.append(np.tile(np.arange(base, base + n), 2))
        base += n
    return np.concatenate(out)
