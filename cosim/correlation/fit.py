"""Least-squares fits of the correlation with their 95 % intervals.

Line effects are linear in their coordinates (offsets, gain error, the Cartesian pair
``(A cos p, A sin p)`` of an amplitude/phase): one sensitivity run per coordinate gives the complex
Jacobian ``J`` of the signature lines, and ``theta = argmin |J dtheta - (d - m0)|^2`` over the real
and imaginary parts.

Intervals (95 %) combine two parts, both stated in the report:

- statistical: ``cov = s^2 (A^T A)^-1`` with ``s^2`` the larger of the fit's residual variance
  ``RSS / (n - k)`` and the record's noise variance at the lines (Rayleigh scale of the floor),
  scaled by Student's t quantile for ``n - k`` degrees of freedom;
- transfer path: the model's gain from the parameter to the measured channel is only as right
  as the model form.  Its error is estimated on the record itself, from the model's error on the
  strong lines it already predicts (``transfer_error``: rms of ``ln(model / measured)``), and
  bounds the value within a factor ``exp(1.96 eps)`` (:func:`interval`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import stats


@dataclass
class LinearFit:
    """Result of a complex linear least-squares fit.

    Attributes
    ----------
    dtheta : update of the coordinates.
    cov : covariance of the coordinates (statistical part only).
    dof : degrees of freedom of the residual.
    """

    dtheta: np.ndarray
    cov: np.ndarray
    dof: int


def complex_lstsq(jac: np.ndarray, resid: np.ndarray, noise: np.ndarray | None = None) -> LinearFit:
    """Solve ``jac dtheta ~ resid`` (complex, shape (m, k) and (m,)) over real and imaginary parts.

    ``noise``: per-line noise amplitude (same unit as ``resid``); the residual variance used for
    the covariance is never taken below its mean square (the record's own noise).
    """
    a = np.vstack([jac.real, jac.imag])
    b = np.concatenate([resid.real, resid.imag])
    dtheta, *_ = np.linalg.lstsq(a, b, rcond=None)
    n, k = a.shape
    dof = max(n - k, 1)
    rss = float(np.sum((a @ dtheta - b) ** 2))
    s2 = rss / dof
    if noise is not None and len(noise):
        s2 = max(s2, float(np.mean(np.asarray(noise) ** 2)))
    try:
        cov = s2 * np.linalg.inv(a.T @ a)
    except np.linalg.LinAlgError:
        cov = np.full((k, k), np.inf)
    return LinearFit(dtheta, cov, dof)


def interval(value: float, std: float, dof: int, rel_model: float = 0.0, log: bool = False) -> list[float]:
    """95 % interval of a fitted value: a statistical part and a transfer-path part.

    Parameters
    ----------
    value : fitted value (its SI unit).
    std : standard deviation of the statistical part: of ``value`` (``log=False``) or of
        ``ln(value)`` (``log=True``, a value fitted on a log scale).
    dof : degrees of freedom of the fit's residual (Student's t quantile of the statistical part).
    rel_model : rms of ``ln(model / measured)`` of the transfer path (:func:`transfer_error`).
    log : the statistical part is of the logarithm.

    Returns
    -------
    list
        ``[lo, hi]`` in the unit of ``value``.

    Notes
    -----
    The size of an effect is read through the model's gain from it to the measured channel: a gain
    wrong by the factor ``G_model / G_true`` scales the fitted size by ``G_true / G_model``.  With
    ``ln(G_model / G_true)`` of rms ``rel_model``, the true size lies within a factor
    ``exp(1.96 rel_model)`` of the fitted one at 95 %: multiplicative, so on a linear scale the side
    away from zero is the wider (to first order both are ``1.96 rel_model |value|``; at a 50 % gain
    error the factor is 2.7, which an additive half-width would truncate at zero).  The statistical
    half-width ``t_{0.975, dof} std`` adds in quadrature on each side.
    """
    t = float(stats.t.ppf(0.975, max(dof, 1)))
    g = 1.96 * rel_model
    if log:
        half = math.hypot(t * std, g)
        return [float(value * math.exp(-half)), float(value * math.exp(half))]
    a = abs(value)
    away = math.hypot(t * std, a * math.expm1(g))      # side away from zero: |value| e^g - |value|
    toward = math.hypot(t * std, -a * math.expm1(-g))  # side toward zero: |value| - |value| e^-g
    if value >= 0:
        return [float(value - toward), float(value + away)]
    return [float(value - away), float(value + toward)]


def serial_inflation(*residuals: np.ndarray, rho_max: float = 0.9) -> float:
    """Variance inflation of a fit whose residuals are correlated from one frequency to the next.

    A smooth model fitted over frequency to a record whose model-form error is itself smooth (an
    uncorrected resonance elsewhere, a transfer error that drifts with frequency) leaves residuals
    that run in long same-signed stretches: they are not the independent scatter that
    ``s^2 (J^T J)^-1`` assumes, and that covariance is too small.  With a lag-one autocorrelation
    ``rho`` of the residuals (ordered by frequency), an AR(1) error and a regressor smooth over the
    same points inflate the variance of the estimate by ``(1 + rho) / (1 - rho)``, the ratio of the
    number of points to their effective number (Bretherton et al. 1999, J. Climate 12, eq. 31;
    the conservative limit of a regressor whose own autocorrelation is 1).  The sample ``rho`` of
    ``n`` mean-removed residuals is biased low by about ``(1 + 3 rho) / n`` (Kendall 1954,
    Biometrika 41), which leaves 46 points at ``rho = 0.7`` covering at 88-90 % rather than 95 %
    (tests/test_correlation_units.py).  It is not added back: on the 23 lines of a mount fit it
    would raise ``rho`` from 0.74 to 0.88 and leave fewer effective points than parameters, so
    that the Student quantile, not the data, would set the interval.

    Parameters
    ----------
    *residuals : one or more residual vectors, each ordered by frequency (for example the
        log-amplitude and the phase parts of one complex fit); their autocorrelations are averaged.
    rho_max : upper clip of ``rho`` (a factor of 19 at 0.9): beyond it a residual is a missing
        model term, not an error to average over.

    Returns
    -------
    float
        The factor (>= 1) on the covariance; divide the number of points by it for the effective
        degrees of freedom.
    """
    rhos = []
    for r in residuals:
        e = np.asarray(r, dtype=float)
        if len(e) < 3:
            continue
        e = e - e.mean()
        ss = float(np.sum(e * e))
        if ss > 0.0:
            rhos.append(float(np.sum(e[1:] * e[:-1])) / ss)
    if not rhos:
        return 1.0
    rho = min(max(float(np.mean(rhos)), 0.0), rho_max)
    return (1.0 + rho) / (1.0 - rho)


def polar_std(c: float, s: float, cov2: np.ndarray) -> tuple[float, float]:
    """Standard deviations of amplitude ``hypot(c, s)`` and phase ``atan2(s, c)`` from the 2x2
    covariance of the Cartesian pair (first-order propagation)."""
    a = math.hypot(c, s)
    if a == 0.0:
        return math.sqrt(max(cov2[0, 0], 0.0)), math.pi
    ga = np.array([c / a, s / a])
    gp = np.array([-s / a ** 2, c / a ** 2])
    return math.sqrt(max(float(ga @ cov2 @ ga), 0.0)), math.sqrt(max(float(gp @ cov2 @ gp), 0.0))


def transfer_error_measured(measured: np.ndarray, model: np.ndarray, floor: np.ndarray) -> tuple[float | None, int]:
    """RMS of ``ln(model / measured)`` over the lines where both stand 10 times above the floor, unclipped,
    and the count of those lines; ``(None, 0)`` when no line qualifies (a line the model lacks tells
    nothing about its transfer)."""
    ok = (measured > 10 * floor) & (model > 10 * floor)
    if ok.sum() == 0:
        return None, 0
    return float(np.sqrt(np.mean(np.log(model[ok] / measured[ok]) ** 2))), int(ok.sum())


def clip_transfer(e: float | None, lo: float = 0.03, hi: float = 1.0) -> float:
    """The transfer-path error as the fits use it: a measured rms (:func:`transfer_error_measured`) clipped to
    ``[lo, hi]`` (``hi = 1``: the model's lines off by a factor e rms, beyond which a model does not describe
    the hardware); ``lo`` when no line measured it (None).  The report gives the measured value beside it."""
    return lo if e is None else float(min(max(e, lo), hi))


def transfer_error(measured: np.ndarray, model: np.ndarray, floor: np.ndarray, lo: float = 0.03,
                   hi: float = 1.0) -> float:
    """Relative error of the model's transfer path, from the lines it already predicts, as the fits use it:
    :func:`transfer_error_measured` through :func:`clip_transfer`."""
    return clip_transfer(transfer_error_measured(measured, model, floor)[0], lo, hi)
