"""Jacobi: every unit steps from the same communication point with the inputs of that point,
then all outputs are exchanged (parallel in principle; one step of delay on every coupling)."""

from __future__ import annotations

from cosim.engine.algorithms.schedule import ScheduledAlgorithm
from cosim.engine.steploop import OP_GET, OP_SET, OP_STEP


class Jacobi(ScheduledAlgorithm):
    """Set and step every unit on the outputs of time t, then read them all."""

    name = "jacobi"

    @staticmethod
    def step_ops(n_units: int) -> list[tuple[int, int]]:
        return [(op, j) for j in range(n_units) for op in (OP_SET, OP_STEP)] + \
               [(OP_GET, j) for j in range(n_units)]


ALGORITHM = Jacobi
