"""The engine's public names, where the rest of the platform has always imported them.

The execution (clock, life cycle, step loop) is :mod:`cosim.engine.execution`; the algorithms are
``cosim/engine/algorithms/`` (one file each); the observers (recorder, bond ledger, progress) are
``cosim/engine/observers/``.
"""

from __future__ import annotations

from cosim.engine.execution import Execution, Master, RunResult, finite_or_none, run_scenario
from cosim.engine.observers.bond_monitor import bond_energies

__all__ = ["Execution", "Master", "RunResult", "bond_energies", "finite_or_none", "run_scenario"]
