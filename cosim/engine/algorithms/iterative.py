"""Iterative coupling: per macro step, save every unit's state, step, exchange, compare the
coupled inputs with those used, roll back and repeat until they agree within ``tolerance``
(fixed-point waveform iteration; ``coupling_theta`` weights end-of-step values: 1 = implicit,
0.5 = trapezoidal).  A unit that cannot roll back is a clear error."""

from __future__ import annotations

import math

import numpy as np

from cosim.engine.algorithms.base import AlgorithmBase
from cosim.errors import UnitFailure
from cosim.fmi.unit import check_all_outputs


class Iterative(AlgorithmBase):
    """Fixed-point coupling of the step's inputs u = G(u), accelerated by Anderson mixing.

    G steps every unit over [t, t+h] with held inputs u and returns
    (1 - theta) u(t) + theta u(t+h).  Plain fixed-point iteration diverges on a stiff coupling
    (the map is not a contraction); Anderson acceleration (Walker & Ni 2011, equivalent to GMRES
    on a linear map) converges there in a few iterations.  Inputs are compared in the scale
    (1 + |u|) so units of different size weigh alike.
    """

    name = "iterative"
    needs_rollback = True
    MEMORY = 8  # Anderson history length

    def input_time_reference(self, unit: str) -> float:
        return float(self.exp.coupling_theta)

    def setup(self) -> None:
        w = self.wiring
        self._names = [n for n, p in w.ports.items() if p.n]
        self._sizes = [w.ports[n].n for n in self._names]

    def _inputs(self) -> np.ndarray:
        ports = self.wiring.ports
        return np.concatenate([ports[n].view for n in self._names]) if self._names else np.zeros(0)

    def do_step(self, t: float, h: float, k: int) -> float:
        w, exp = self.wiring, self.exp
        theta = exp.coupling_theta
        names, sizes = self._names, self._sizes
        states = w.save_states()
        try:
            y_start = w.Y.copy()
            for n in names:
                w.gather(n)
            u0 = self._inputs()
            u = u0.copy()
            hist_u: list[np.ndarray] = []
            hist_r: list[np.ndarray] = []
            worst = math.inf
            for it in range(1, exp.max_iterations + 1):
                off = 0
                for n, m in zip(names, sizes, strict=True):
                    w.ports[n].view[:] = u[off:off + m]
                    off += m
                for unit in w.order:
                    unit.push()
                    unit.step(t, h)
                for unit in w.order:
                    unit.pull()
                w.communicate(k + 1)
                for n in names:
                    w.gather(n)
                g = (1.0 - theta) * u0 + theta * self._inputs()
                if not np.all(np.isfinite(g)):  # a unit gave NaN/Inf: name it instead of iterating on it
                    check_all_outputs(w.units.values())
                    raise UnitFailure("iterative coupling", t, "coupled inputs are not finite")
                scale = 1.0 + np.abs(g)
                r = (g - u) / scale
                worst = float(np.abs(r).max()) / exp.tolerance if len(r) else 0.0
                if worst <= 1.0:
                    self.iterations += it
                    return h
                if it == exp.max_iterations:
                    break
                w.restore(states)
                w.Y[:] = y_start
                hist_u.append(u.copy())
                hist_r.append(r.copy())
                if len(hist_u) > self.MEMORY + 1:
                    hist_u.pop(0)
                    hist_r.pop(0)
                if len(hist_u) >= 2:
                    dR = np.column_stack([hist_r[i + 1] - hist_r[i] for i in range(len(hist_r) - 1)])
                    dU = np.column_stack([hist_u[i + 1] - hist_u[i] for i in range(len(hist_u) - 1)])
                    gamma = np.linalg.lstsq(dR, r, rcond=None)[0]
                    u = u + r * scale - (dU + dR * scale[:, None]) @ gamma
                else:
                    u = u + r * scale
            raise UnitFailure("iterative coupling", t, f"coupled inputs did not converge in "
                              f"{exp.max_iterations} iterations (residual {worst:.3g} x tolerance); "
                              "raise max_iterations or reduce the step")
        finally:
            w.free_states(states)


ALGORITHM = Iterative
