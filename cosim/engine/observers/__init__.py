"""Observers of an execution (libcosim's observer seam): told when the simulation is initialised,
after every completed step and when it ends (also after a failure or Ctrl-C).

An observer reads the execution's vectors; it never changes a unit or the step.  The
execution calls them in the order given, so the recorder comes before the bond ledger that writes
into its rows.
"""

from __future__ import annotations

from typing import Protocol

from cosim.engine.observers.bond_monitor import BondBatch, BondLedger, BondMonitor, bond_energies
from cosim.engine.observers.progress import Progress
from cosim.engine.observers.real_time import RealTimePacer
from cosim.engine.observers.recorder import Recorder


class Observer(Protocol):
    """What the execution calls (``k``: steps completed, ``t``: time reached, s; ``h``: step, s)."""

    def simulation_initialized(self, t0: float) -> None: ...

    def step_complete(self, k: int, t: float, h: float) -> None: ...

    def simulation_finished(self) -> None: ...


__all__ = ["BondBatch", "BondLedger", "BondMonitor", "Observer", "Progress", "RealTimePacer", "Recorder",
           "bond_energies"]
