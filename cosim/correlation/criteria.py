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
