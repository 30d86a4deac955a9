"""Co-simulation algorithms: how one macro step is taken (docs/architecture.md section 9).

Each module of this package defines one algorithm and names it ``ALGORITHM``; the registry
below finds them, so a new algorithm is one new file here (plus its name in
``cosim.model.scenario.ALGORITHMS``, which validates scenario files).

- ``jacobi``, ``gauss-seidel``: fixed step, written as schedules of set / doStep / get
  operations (:mod:`cosim.engine.algorithms.schedule`) that the Python loop, the native loop and
  the composite FMU all run;
- ``iterative``: fixed step, fixed-point coupling with rollback;
- ``ecco``: variable step on the bonds' energy residual.
"""

from __future__ import annotations

import importlib
import pkgutil

from cosim.engine.algorithms.base import Algorithm, AlgorithmBase
from cosim.engine.algorithms.schedule import Schedule, ScheduledAlgorithm

_NOT_ALGORITHMS = frozenset({"base", "schedule"})  # shared machinery, not algorithms


def available() -> dict[str, type]:
    """``{name: class}`` of every algorithm module of this package."""
    found = {}
    for info in pkgutil.iter_modules(__path__):
        if info.name in _NOT_ALGORITHMS:
            continue
        cls = getattr(importlib.import_module(f"{__name__}.{info.name}"), "ALGORITHM", None)
        if cls is not None:
            found[cls.name] = cls
    return found


def algorithm_class(name: str) -> type:
    """The class of algorithm ``name`` (``experiment.algorithm``)."""
    found = available()
    try:
        return found[name]
    except KeyError:
        raise ValueError(f"unknown algorithm {name!r}; known: {', '.join(sorted(found))}") from None


__all__ = ["Algorithm", "AlgorithmBase", "Schedule", "ScheduledAlgorithm", "algorithm_class", "available"]
