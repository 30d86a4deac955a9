"""Engine layer: the execution of a system.

- :mod:`cosim.engine.execution`: the clock, the units' life cycle, the step loop;
- :mod:`cosim.engine.algorithms`: how one macro step is taken (one file per algorithm);
- :mod:`cosim.engine.observers`: recorder, bond ledger, progress bar;
- :mod:`cosim.engine.wiring`: the output and input vectors and the gather plans;
- :mod:`cosim.engine.steploop` (+ ``steploop.c``): the single-rate schedules in C.
"""

from cosim.engine.execution import Execution, Master, RunResult, finite_or_none, run_scenario
from cosim.engine.observers.bond_monitor import bond_energies

__all__ = ["Execution", "Master", "RunResult", "bond_energies", "finite_or_none", "run_scenario"]
