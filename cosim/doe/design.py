"""Designs: full factorial, Latin hypercube, Monte Carlo (docs/doe.md section 2).

- ``full_factorial``: every combination of the factor levels (first factor slowest);
- ``latin_hypercube``: ``n`` samples, each factor's range cut into ``n`` equiprobable strata with
  exactly one sample per stratum (random permutation per factor, random point in the stratum);
- ``monte_carlo``: ``n`` random samples of the factors and of every parameter with an uncertainty
  (relative 1-sigma spreads), normal truncated at ``truncate`` sigma or uniform.

The Latin hypercube keeps its own generator rather than ``scipy.stats.qmc.LatinHypercube``: that
draws the same kind of design but in another order from the random stream (all points first,
then the permutations), so every shipped seed would give other runs than before (checked with
scipy 1.17: the first design of seed 3 differs by up to 0.9 in unit space), and a resumed sweep
would no longer match its ``design.json``.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable

import numpy as np

from cosim.doe.spec import DoeSpec, Factor, is_number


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
    """Every combination of the factors' levels, first factor slowest: ``[{"unit.param": value}]``."""
    names = [f.parameter for f in factors]
    return [dict(zip(names, combo, strict=True)) for combo in itertools.product(*(factor_levels(f) for f in factors))]


def lhs_unit(n: int, k: int, rng: np.random.Generator) -> np.ndarray:
    """(n, k) Latin hypercube in [0, 1): column j has exactly one point in each [i/n, (i+1)/n)."""
    u = np.empty((n, k))
    for j in range(k):
        u[:, j] = (rng.permutation(n) + rng.random(n)) / n
    return u


def values_from_unit(f: Factor, u: np.ndarray, nominal) -> list:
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


def build_design(spec: DoeSpec, nominal_of: Callable[[str], object],
                 spreads: dict[str, float] | None = None) -> list[dict]:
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
            vals = values_from_unit(f, u[:, j], nominal_of(f.parameter) if f.distribution == "normal" else None)
            for i in range(n):
                runs[i][f.parameter] = vals[i]
        return runs
    # monte carlo: the factors first, then every parameter with a spread
    for f in spec.factors:
        vals = values_from_unit(f, rng.random(n), nominal_of(f.parameter) if f.distribution == "normal" else None)
        for i in range(n):
            runs[i][f.parameter] = vals[i]
    spreads = {p: s for p, s in (spreads or {}).items()
               if s > 0 and p not in spec.mc["exclude"] and all(f.parameter != p for f in spec.factors)}
    nominals = {}
    for p in spreads:
        v = nominal_of(p)
        if is_number(v) and not isinstance(v, int):
            nominals[p] = float(v)
    draws = monte_carlo_draws(nominals, spreads, n, rng, spec.mc["distribution"], float(spec.mc["truncate"]))
    for i in range(n):
        runs[i].update(draws[i])
    return runs




def run_count(spec: DoeSpec) -> int:
    """Number of runs of the design (without generating it)."""
    if spec.design == "full_factorial":
        return math.prod(len(factor_levels(f)) for f in spec.factors)
    return int(spec.n)

