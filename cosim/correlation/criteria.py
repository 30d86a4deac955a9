"""Information criteria of the correlation objective (small functions, as SysIdentPy keeps them).

The objective is a vector ``r`` of log-amplitude residuals in dB (lines and floor points).  With
Gaussian errors the deviance is ``n ln(RSS / n)``; a model with ``k`` free parameters pays
``k ln n`` (Bayesian information criterion, Schwarz 1978).  A parameter that was *searched* over
``M`` distinguishable alternatives (a free frequency or order) pays a look-elsewhere term
``2 ln M`` on top: the largest of M independent chi-square(2) statistics exceeds ``c`` with
probability ``~ M exp(-c/2) = exp(-(c - 2 ln M)/2)``, so the same false-alarm rate needs the
threshold raised by ``2 ln M`` (Bonferroni on the deviance scale).
"""

from __future__ import annotations

import math

import numpy as np


def bic(r: np.ndarray, k: int) -> float:
    """Bayesian information criterion ``n ln(RSS/n) + k ln n`` of residuals ``r``."""
    n = len(r)
    rss = float(np.sum(np.asarray(r) ** 2)) + 1e-12
    return n * math.log(rss / n) + k * math.log(n)


def look_elsewhere(searched: int) -> float:
    """Deviance penalty ``2 ln M`` of a parameter chosen among ``M`` alternatives (M >= 1)."""
    return 2.0 * math.log(max(int(searched), 1))


def delta_bic(r_new: np.ndarray, r_old: np.ndarray, k_new: int, k_old: int, searched: int = 1) -> float:
    """BIC change of a candidate (negative: the data favour it), look-elsewhere term included."""
    return bic(r_new, k_new) - bic(r_old, k_old) + look_elsewhere(searched)


def joint_delta_bic(r_new: list[np.ndarray], r_old: list[np.ndarray], k_new: int, k_old: int,
                    searched: int = 1) -> float:
    """BIC change over several records (a test campaign), each with its own residual variance.

    ``sum_j n_j ln(RSS_new_j / RSS_old_j) + (k_new - k_old) ln(sum_j n_j) + 2 ln M``: the parameters are
    shared, so they are paid once on all the residuals; every record keeps its own noise level (a
    quiet record is not drowned by a noisy one).  With one record it is :func:`delta_bic`.
    """
    n = sum(len(r) for r in r_new)
    dev = sum(len(a) * math.log((float(np.sum(np.asarray(a) ** 2)) + 1e-12) / (float(np.sum(np.asarray(b) ** 2))
                                                                              + 1e-12))
              for a, b in zip(r_new, r_old, strict=True))
    return dev + (k_new - k_old) * math.log(max(n, 1)) + look_elsewhere(searched)
