"""The uncertain factors of a flight prediction and their samples (docs/prediction.md, Method).

Three kinds of factor, each one dimension of a Latin hypercube (``scipy.stats.qmc.LatinHypercube``):

- **datasheet spreads**: every parameter of the flight scenario whose parameter-set line carries a
  ``spread X`` comment (relative 1-sigma, :func:`cosim.doe.spec.datasheet_spreads`), and the spreads
  the repository declares for the Monte Carlo of the flight (:data:`DECLARED_SPREADS`, as
  ``scenarios/doe/monte_carlo_spreads.toml``): normal about the flight value, ``sigma = X |value|``;
- **correlation intervals**: a carried value with a 95 % interval ``[lo, hi]`` replaces the
  datasheet spread of its parameter (it was measured): normal with ``sigma = (hi - lo) / 2 / 1.96``
  about the carried value, or, for a multiplicative interval (``lo hi = value^2``, the hardware
  identification fits log-parameters), normal in ``ln`` with ``sigma = ln(hi / lo) / 2 / 1.96``;
  a carried value without an interval keeps its datasheet spread, if it has one, else it is fixed;
- **friction-law alternatives** the units have (:data:`FRICTION_LAWS`, ``friction_model`` 0 or 1):
  a discrete factor with equiprobable levels (the hypercube's strata give each level the same
  number of samples when the sample count is a multiple of the level count).

Normal factors are truncated at :data:`TRUNCATE` sigma (as the DoE's Monte Carlo): the inverse CDF
of the truncated normal maps the hypercube's uniform coordinates.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from cosim.errors import InputError
from cosim.fmi.description import read_description
from cosim.model.roles import unit_roles
from cosim.model.scenario import Scenario
from cosim.prediction.carry import Carry, si_unit

Z95 = 1.959963984540054  # two-sided 95 % quantile of the standard normal
TRUNCATE = 3.0           # sigma, as the DoE's Monte Carlo (cosim.doe.spec, [monte_carlo] truncate)
# relative 1-sigma spreads the repository declares beside the datasheet comments (scenarios/doe/
# monte_carlo_spreads.toml [monte_carlo] spreads; identify.py: "stiffness 10 %"), by role
DECLARED_SPREADS = (("hd", "stiffness", 0.10), ("hd", "output_bearing_coulomb", 0.30), ("slip_ring", "coulomb", 0.30))
# the friction-law alternatives of the units (fmus_src/*.py, docs/physics.md): role, parameter, levels, names
FRICTION_LAWS = (("motor", "friction_model", (0, 1), ("Dahl hysteresis drag", "smooth tanh")),
                 ("hd", "friction_model", (0, 1), ("LuGre bristles", "smooth tanh")),
                 ("slip_ring", "friction_model", (0, 1), ("LuGre bristles", "smooth tanh")))


@dataclass(frozen=True)
class Factor:
    """One uncertain factor of the prediction.

    Attributes
    ----------
    name : ``unit.parameter`` of the flight scenario.
    kind : ``normal`` (``center``, ``sigma`` in the parameter's unit), ``lognormal`` (``center``,
        ``sigma`` of its natural logarithm) or ``levels`` (equiprobable ``levels``).
    source : where the uncertainty comes from (report).
    si_unit : the parameter's SI unit.
    """

    name: str
    kind: str
    center: float | None = None
    sigma: float | None = None
    levels: tuple = ()
    labels: tuple = ()
    source: str = ""
    si_unit: str = "1"

    def value(self, u: float):
        """The factor's value at the uniform coordinate ``u`` in [0, 1)."""
        from scipy.stats import truncnorm

        if self.kind == "levels":
            return self.levels[min(int(u * len(self.levels)), len(self.levels) - 1)]
        z = float(truncnorm.ppf(min(max(u, 1e-12), 1 - 1e-12), -TRUNCATE, TRUNCATE))
        if self.kind == "lognormal":
            return self.center * math.exp(self.sigma * z)
        return self.center + self.sigma * z

    def as_dict(self) -> dict:
        d = {"parameter": self.name, "kind": self.kind, "source": self.source, "si_unit": self.si_unit}
        if self.kind == "levels":
            d.update(levels=list(self.levels), names=list(self.labels))
        else:
            d.update(center=self.center, sigma=self.sigma,
                     sigma_unit="1 (of the natural logarithm)" if self.kind == "lognormal" else self.si_unit)
        return d


def interval_factor(name: str, value: float, iv: tuple[float, float], source: str, unit: str) -> Factor:
    """A 95 % interval as a factor: multiplicative (``lo hi = value^2``) -> lognormal, else normal."""
    lo, hi = iv
    if lo > 0 and value > 0 and abs(math.log(lo * hi / value ** 2)) < 1e-6 and hi > lo:
        return Factor(name, "lognormal", value, math.log(hi / lo) / 2 / Z95, source=source, si_unit=unit)
    return Factor(name, "normal", value, (hi - lo) / 2 / Z95, source=source, si_unit=unit)


def uncertain_factors(flight: Scenario, carry: Carry, spreads: dict[str, float], friction_laws: bool = True
                      ) -> list[Factor]:
    """The factors of a flight prediction (module docstring).

    Parameters
    ----------
    flight : the flight scenario with the carried values applied.
    carry : what was carried (the values and their intervals).
    spreads : ``{"unit.parameter": relative 1-sigma}`` of the datasheet.
    friction_laws : include the friction-law alternatives (False: the flight scenario's laws only).

    Raises
    ------
    InputError
        A spread on a parameter that is not a number.
    """
    roles = unit_roles(flight)
    descs = {n: read_description(s.fmu) for n, s in flight.units.items() if n in roles.values()}
    all_spreads = dict(spreads)
    for role, name, s in DECLARED_SPREADS:
        if role in roles and descs[roles[role]].causality(name) == "parameter":
            all_spreads.setdefault(f"{roles[role]}.{name}", s)
    carried = {c.key: c for c in carry.carried}
    out: list[Factor] = []
    for key, c in carried.items():
        if c.interval is not None and c.interval[1] > c.interval[0]:
            out.append(interval_factor(key, c.value, c.interval, f"correlation 95 % interval "
                                       f"[{c.interval[0]:.4g}, {c.interval[1]:.4g}] {c.unit_si} "
                                       f"({'/'.join(c.labels)}, {', '.join(c.sources)})", c.unit_si))
    taken = {f.name for f in out}
    for key, s in all_spreads.items():
        unit, name = key.split(".", 1)
        if key in taken or s <= 0 or unit not in flight.units:
            continue
        desc = descs.get(unit) or read_description(flight.units[unit].fmu)
        v = flight.units[unit].parameters.get(name, desc.starts.get(name))
        if isinstance(v, bool) or not isinstance(v, int | float):
            raise InputError(f"spread of {key}: its value {v!r} is not a number", file=str(flight.path))
        if isinstance(v, int):  # an integer parameter (tooth count, ratio) is not a toleranced quantity
            continue
        what = "carried value" if key in carried else "flight value"
        out.append(Factor(key, "normal", float(v), abs(float(v)) * s,
                          source=f"datasheet spread {100 * s:g} % (1 sigma) about the {what}",
                          si_unit=si_unit(desc, name)))
    for role, name, levels, labels in FRICTION_LAWS if friction_laws else ():
        unit = roles.get(role)
        if unit is None or descs[unit].causality(name) != "parameter":
            continue
        out.append(Factor(f"{unit}.{name}", "levels", levels=levels, labels=labels,
                          source="friction-law alternative of the unit (equiprobable)", si_unit="1"))
    return out


def draw(factors: list[Factor], n: int, seed: int) -> list[dict]:
    """``n`` samples ``{"unit.parameter": value}`` of the factors on a Latin hypercube (seeded)."""
    from scipy.stats import qmc

    if not factors:
        return [{} for _ in range(n)]
    u = qmc.LatinHypercube(d=len(factors), seed=np.random.default_rng(seed)).random(n)
    return [{f.name: f.value(float(u[i, j])) for j, f in enumerate(factors)} for i in range(n)]
