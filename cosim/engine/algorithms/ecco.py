"""ECCO, energy-conservation-based co-simulation (Sadjina et al. 2017, "Energy conservation in
co-simulation of mechanical systems"): a variable step whose size a PI controller sets from the
power-bond energy residual of each step; a step whose residual exceeds the tolerance is rejected
and redone from the saved states when every unit supports rollback."""

from __future__ import annotations

import numpy as np

from cosim.engine.algorithms.base import AlgorithmBase
from cosim.engine.observers.bond_monitor import BondMonitor


class EccoController:
    """PI step-size control on the bond energy residual (Sadjina et al. 2017, Eq. 16-18).

    ``eps`` is the largest bond energy residual of the step relative to
    ``rtol * (|energy the upstream side sees| + |energy the downstream side sees|) + atol``
    (``ecco_tolerance``, ``ecco_abs_tolerance`` in J).
    h_next = safety * h * eps^-kI * (eps_prev/eps)^kP, clamped to [h_min, h_max] and to
    at most 2x growth per step.
    """

    K_I = 0.3
    K_P = 0.4

    def __init__(self, exp):
        self.rtol = exp.ecco_tolerance
        self.atol = exp.ecco_abs_tolerance
        self.h_min = exp.ecco_min_step
        self.h_max = exp.ecco_max_step
        self.safety = exp.ecco_safety
        self.h = min(max(exp.step, self.h_min), self.h_max)
        self.eps_prev = 1.0

    def accept(self, h: float, eps: float) -> None:
        eps = max(eps, 1e-10)
        factor = self.safety * eps ** -self.K_I * (self.eps_prev / eps) ** self.K_P
        factor = min(2.0, max(0.2, factor))
        self.h = min(self.h_max, max(self.h_min, h * factor))
        self.eps_prev = eps

    def reject(self, h: float, eps: float) -> float:
        factor = max(0.2, self.safety * eps ** -0.5)
        return max(self.h_min, h * min(factor, 0.9))


class Ecco(AlgorithmBase):
    """Jacobi steps of the size the :class:`EccoController` proposes, each checked against the
    bonds' energy residual (its own :class:`BondMonitor`: the error estimate, apart from the
    ledger the bond observer keeps)."""

    name = "ecco"
    needs_rollback = True
    variable_step = True

    def setup(self) -> None:
        w = self.wiring
        self.bonds = BondMonitor(w.system.bonds, w.U, w.Y, w.y_index, w.u_index)
        self.can_roll = all(u.can_get_set_state for u in w.units.values())

    def initialize(self) -> None:
        super().initialize()
        self.ctl = EccoController(self.exp)

    def step_size(self, t: float, stop: float) -> float:
        return min(self.ctl.h, stop - t)

    def do_step(self, t: float, h: float, k: int) -> float:
        w, bonds, ctl, can_roll = self.wiring, self.bonds, self.ctl, self.can_roll
        bonds.start()
        while True:
            states = w.save_states() if can_roll else None
            y_start = w.Y.copy()
            try:
                for u in w.order:
                    w.gather(u.name)
                    u.push()
                    u.step(t, h)
                for u in w.order:
                    u.pull()
                w.communicate(k + 1)
                eps = 0.0
                if bonds.n:
                    e_up, e_down, _ = bonds.energies(h)
                    eps = float(np.max(np.abs(e_up - e_down) / (ctl.rtol * (np.abs(e_up) + np.abs(e_down))
                                                                 + ctl.atol)))
                if eps <= 1.0 or not can_roll or h <= ctl.h_min * (1 + 1e-12):
                    ctl.accept(h, eps)
                    self.iterations += 1
                    return h
                self.rejected += 1
                w.restore(states)
                w.Y[:] = y_start
                h = ctl.reject(h, eps)
            finally:
                if states is not None:
                    w.free_states(states)


ALGORITHM = Ecco
