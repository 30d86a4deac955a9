"""Gauss-Seidel: units step one after the other in the system's order (upstream first along the
forward ports unless the scenario says otherwise); each takes the newest outputs."""

from __future__ import annotations

from cosim.engine.algorithms.schedule import ScheduledAlgorithm
from cosim.engine.steploop import OP_GET, OP_SET, OP_STEP
from cosim.model.ports import Direction


def _is_backward(connection) -> bool:
    """Whether a connection carries a generalized force (torque, coil current) back upstream, by its
    declared direction (cosim.model.ports.Direction).  Backward inputs come from units that step
    later, so they are not sources of the input-time reference.  (Before the ports were declared
    the coil currents counted as forward sources; the SADE, the only unit reading them, has its
    reference 0 either way: its one source, the motor, steps after it.)"""
    return connection.direction == Direction.BACKWARD


class GaussSeidel(ScheduledAlgorithm):
    """Set, step and read each unit in turn."""

    name = "gauss-seidel"

    @staticmethod
    def step_ops(n_units: int) -> list[tuple[int, int]]:
        return [(op, j) for j in range(n_units) for op in (OP_SET, OP_STEP, OP_GET)]

    def refresh_units(self) -> list[str]:
        # a feed-through unit needs a second pass only if one of its sources steps after it in
        # the order (e.g. the slip ring, whose torque input comes from the array stepping after
        # it); the interface loads, last, are already up to date
        w = self.wiring
        pos = {n: i for i, n in enumerate(w.system.order)}
        late = {c.dst_unit for c in w.system.connections
                if c.dst_unit in w.ft_units and pos[c.src_unit] >= pos[c.dst_unit]}
        return [u.name for u in w.topo if u.name in late]

    def input_time_reference(self, unit: str) -> float:
        # 1 (inputs at the end of the step) when every source of the unit's forward inputs has
        # already stepped to t + h: upstream-first order, single rate
        w = self.wiring
        pos = {n: i for i, n in enumerate(w.system.order)}
        srcs = [c.src_unit for c in w.system.connections if c.dst_unit == unit and not _is_backward(c)]
        return 1.0 if srcs and all(pos[s] < pos[unit] for s in srcs) and w.rates[unit] == 1 else 0.0


ALGORITHM = GaussSeidel
