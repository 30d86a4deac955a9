"""Fixed-step algorithms written as a *schedule*: the set / doStep / get operations of one macro
step, in order, over the units in the system's order.

One definition per algorithm (:meth:`ScheduledAlgorithm.step_ops`), run by three loops:

- the Python loop of this module (:meth:`ScheduledAlgorithm.do_step`);
- the native C loop (``cosim/engine/steploop.c`` ``run_block``), which takes
  :meth:`Schedule.ops` as it is;
- the composite FMU (``cosim/interop/composite_slave.py``), which receives the schedule in its
  configuration (:meth:`Schedule.to_config`).

Semantics of a schedule at step ``k`` from ``t`` (unit rate ``m``: it steps every m macro steps
with step m*h; ``lin``: linear input extrapolation):

- step phase, in order: ``set`` (gather the unit's inputs from the outputs, extrapolated when
  ``lin``, and send them) and ``doStep`` (from t over m*h) when ``k % m == 0``; ``get`` (read
  its outputs) when ``(k + 1) % m == 0``;
- the outputs of time t become the extrapolation's previous values;
- refresh phase: each listed feed-through unit at a point of its rate (``(k + 1) % m == 0``)
  gets its new inputs (no extrapolation) and its outputs are read again, so a rigid pass-through
  is exact at the new communication point.

With every rate 1 and zero-order hold the conditions all hold: the schedule is a flat list of
calls, which is what the C loop and the fast Python path run.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

from cosim.engine.algorithms.base import AlgorithmBase
from cosim.engine.steploop import OP_GET, OP_SET, OP_STEP
from cosim.fmi.unit import FMI_OK_MAX


@dataclass(frozen=True)
class Schedule:
    """One macro step as operations.

    Attributes
    ----------
    units : tuple of str
        Unit names; operations refer to units by index into it (the system's order).
    step : tuple of (int, int)
        ``(OP_SET | OP_STEP | OP_GET, unit index)`` of the step phase.
    refresh : tuple of int
        Feed-through units set and read again at the new communication point.
    """

    units: tuple[str, ...]
    step: tuple[tuple[int, int], ...]
    refresh: tuple[int, ...]

    def ops(self) -> list[tuple[int, int]]:
        """The whole step as a flat list (single rate, zero-order hold): the step phase, then a
        set and a get per refreshed unit."""
        return list(self.step) + [(op, j) for j in self.refresh for op in (OP_SET, OP_GET)]

    def to_config(self) -> dict:
        """JSON-ready form (for the composite FMU)."""
        return {"units": list(self.units), "step": [list(op) for op in self.step], "refresh": list(self.refresh)}


class ScheduledAlgorithm(AlgorithmBase):
    """A fixed-step algorithm defined by its :class:`Schedule` (Jacobi, Gauss-Seidel).

    Subclasses define :meth:`step_ops` (and :meth:`refresh_units` if not every feed-through
    unit needs the refresh) and, where it differs from 0, :meth:`input_time_reference`.
    """

    embeddable: ClassVar[bool] = True  # runs inside a composite FMU (no rollback of its host)

    def __init__(self, wiring, experiment):
        super().__init__(wiring, experiment)
        order = [u.name for u in wiring.order]
        index = {n: j for j, n in enumerate(order)}
        refresh = tuple(index[n] for n in self.refresh_units())
        self.schedule = Schedule(tuple(order), tuple(self.step_ops(len(order))), refresh)
        self._refresh = [wiring.order[j] for j in refresh]
        self._lin = experiment.extrapolation == "linear"
        self._fast = not self._lin and wiring.single_rate
        self._ops: list = []

    @staticmethod
    def step_ops(n_units: int) -> list[tuple[int, int]]:
        """The step phase over ``n_units`` units (indices in the system's order): the algorithm's
        one definition."""
        raise NotImplementedError

    def refresh_units(self) -> list[str]:
        """Feed-through units to refresh at the new point, in topological order (default: all)."""
        w = self.wiring
        return [u.name for u in w.topo if u.name in w.ft_units]

    def native_schedule(self) -> Schedule | None:
        return self.schedule if self._fast else None

    def initialize(self) -> None:
        super().initialize()
        if self._fast:
            # per op the unit's (unit, source indices, input view, factor, offset, set, doStep, get):
            # no dictionary look-up, branch or method frame per unit and call (Unit.fast_calls)
            w = self.wiring
            entries = []
            for u in w.order:
                p = w.ports[u.name]
                entries.append((u, p.src if p.n else None, p.view, p.factor if p.transform else None, p.offset,
                                *u.fast_calls()))
            self._ops = [(code, entries[j]) for code, j in self.schedule.ops()]

    def do_step(self, t: float, h: float, k: int) -> float:
        if self._fast:
            self._step_flat(t, h)
        else:
            self._step_general(t, h, k)
        self.iterations += 1
        return h

    def _step_flat(self, t: float, h: float) -> None:
        """The flat schedule (single rate, zero-order hold), the same calls as ``run_block``."""
        take = self.wiring.Y.take
        t1 = t + h
        for code, entry in self._ops:
            if code == OP_SET:
                u, src, view, factor, offset, put = entry[:6]
                if src is not None:
                    take(src, out=view)
                    if factor is not None:
                        view *= factor
                        view += offset
                s = put()
                if s > FMI_OK_MAX:
                    raise u.failed_call("set", s, t, h)
            elif code == OP_STEP:
                s = entry[6](t, h)
                if s > FMI_OK_MAX:
                    raise entry[0].failed_call("doStep", s, t, h)
                entry[0].time = t1
            else:
                s = entry[7]()
                if s > FMI_OK_MAX:
                    raise entry[0].failed_call("get", s, t, h)

    def _step_general(self, t: float, h: float, k: int) -> None:
        """The schedule with multi-rate conditions and extrapolation (module docstring)."""
        w = self.wiring
        lin = self._lin
        order, rates = w.order, w.rates
        snapshot = w.Y.copy() if lin else None
        for code, j in self.schedule.step:
            u = order[j]
            m = rates[u.name]
            if code == OP_SET:
                if k % m == 0:
                    w.gather(u.name, lin)
                    u.push()
            elif code == OP_STEP:
                if k % m == 0:
                    u.step(t, m * h)
            elif (k + 1) % m == 0:
                u.pull()
        if lin:
            w.Y_prev[:] = snapshot
        w.communicate(k + 1, self._refresh)
