"""What an algorithm is to the execution (libcosim's ``algorithm``: set-up, initialise, do_step).

The execution owns the clock, the units' life cycle, interrupts and the observers; an algorithm
decides how one macro step is taken: which unit gets which inputs, steps, and publishes its
outputs when.  It moves values only through the :class:`cosim.engine.wiring.Wiring`.

Life cycle, in this order:

1. ``Algorithm(wiring, experiment)`` when the execution is made (units not instantiated);
2. :meth:`Algorithm.input_time_reference` per unit that declares the timing-convention parameter,
   in initialisation mode;
3. :meth:`Algorithm.setup` once the units are bound to the wiring;
4. :meth:`Algorithm.initialize` at the start of each run, before the first step;
5. :meth:`Algorithm.do_step` per step (or :meth:`Algorithm.native_schedule` handed to the C loop).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, ClassVar, Protocol

if TYPE_CHECKING:
    from cosim.engine.algorithms.schedule import Schedule
    from cosim.engine.wiring import Wiring
    from cosim.model.scenario import Experiment


class Algorithm(Protocol):
    """The algorithm seam.

    Attributes
    ----------
    name : str
        The value of ``experiment.algorithm`` that selects it.
    needs_rollback : bool
        It restores earlier FMU states (every unit must support get/set FMU state, and no
        doStep is told ``noSetFMUStatePriorToCurrentPoint``).
    variable_step : bool
        It chooses the step size (:meth:`step_size`); every step is then recorded.
    iterations, rejected : int
        Counters of the current run (unit steps attempted per macro step, rejected steps).
    """

    name: ClassVar[str]
    needs_rollback: ClassVar[bool]
    variable_step: ClassVar[bool]
    iterations: int
    rejected: int

    def __init__(self, wiring: Wiring, experiment: Experiment) -> None: ...

    def input_time_reference(self, unit: str) -> float:
        """When, within the step a unit takes, its inputs apply: 0 at the start, 1 at the end
        (the value of the unit's ``input_time_reference`` parameter)."""
        ...

    def setup(self) -> None:
        """The units are bound: build what the steps need."""
        ...

    def initialize(self) -> None:
        """A run starts: reset counters and controllers."""
        ...

    def native_schedule(self) -> Schedule | None:
        """The schedule the native loop may run for this run's steps, or None."""
        ...

    def step_size(self, t: float, stop: float) -> float:
        """The next step from ``t`` (s); called only when ``variable_step``."""
        ...

    def do_step(self, t: float, h: float, k: int) -> float:
        """Take macro step ``k`` from ``t`` with proposed size ``h`` (s); return the size taken."""
        ...


class AlgorithmBase:
    """Defaults shared by the algorithms: fixed step, no rollback, inputs at the step start,
    no native schedule."""

    name: ClassVar[str] = ""
    needs_rollback: ClassVar[bool] = False
    variable_step: ClassVar[bool] = False

    def __init__(self, wiring: Wiring, experiment: Experiment):
        self.wiring = wiring
        self.exp = experiment
        self.iterations = 0
        self.rejected = 0

    def input_time_reference(self, unit: str) -> float:
        return 0.0

    def setup(self) -> None:
        pass

    def initialize(self) -> None:
        self.iterations = 0
        self.rejected = 0

    def native_schedule(self) -> Schedule | None:
        return None

    def step_size(self, t: float, stop: float) -> float:
        return self.exp.step
