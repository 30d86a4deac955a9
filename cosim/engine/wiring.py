"""The data plane of an execution: where every output and connected input lives, and how inputs
are gathered from outputs.

All Real outputs of all units live in one vector ``Y`` and all connected inputs in one vector
``U``; each unit's bound arrays (:meth:`cosim.fmi.unit.Unit.bind`) are views into them, so an
exchange is one ``numpy.take`` per unit and the bond monitor reads both vectors with one gather.
Algorithms (``cosim/engine/algorithms/``) move values only through this class.
"""

from __future__ import annotations

import numpy as np

from cosim.errors import InputError, UnitFailure
from cosim.model.system import System


class Port:
    """Gather plan of one unit's inputs from the global output vector.

    ``src`` are indices into ``Y``; an input receives ``Y[src] * factor + offset`` (the
    connection's linear transformation; ``transform`` is False when it is the identity, so the
    two in-place operations are skipped)."""

    __slots__ = ("unit", "src", "factor", "offset", "transform", "n", "view")

    def __init__(self, unit, src, factor, offset):
        self.unit = unit
        self.n = len(src)
        self.src = np.asarray(src, dtype=np.intp)
        self.factor = np.asarray(factor, dtype=float)
        self.offset = np.asarray(offset, dtype=float)
        self.transform = bool(np.any(self.factor != 1.0) or np.any(self.offset != 0.0))
        self.view = unit.in_vals[: self.n]


class Wiring:
    """Units of a system in the orders the algorithms need, and (after :meth:`bind`) the output
    vector ``Y``, the input vector ``U`` and each unit's :class:`Port`.

    Parameters
    ----------
    system : System
        The checked system (units not yet instantiated).
    """

    def __init__(self, system: System):
        self.system = system
        exp = system.scenario.experiment
        self.units = system.units
        self.order = [self.units[n] for n in system.order]
        self.topo = [self.units[n] for n in system.topo_order]
        self.ft_units = system.feedthrough_units()
        # multi-rate: a unit steps every m macro steps with step m*H
        self.rates = {n: int(exp.rates.get(n, 1)) for n in self.units}
        self.single_rate = all(m == 1 for m in self.rates.values())
        self.Y = np.zeros(1)
        self.Y_prev = np.zeros(1)  # outputs at the previous communication point (linear extrapolation)
        self.U = np.zeros(1)
        self.y_index: dict[str, int] = {}
        self.u_index: dict[str, int] = {}
        self.input_index: dict[str, tuple[str, int]] = {}
        self.ports: dict[str, Port] = {}

    def bind(self, rollback: bool) -> None:
        """Allocate ``Y`` and ``U`` and bind every instantiated unit to its slices.

        ``rollback``: the algorithm may restore an earlier state, so no doStep is told
        ``noSetFMUStatePriorToCurrentPoint``."""
        inputs: dict[str, list] = {n: [] for n in self.units}
        for c in self.system.connections:
            inputs[c.dst_unit].append(c)
        offsets = {}
        total = 0
        out_names = {}
        for n, u in self.units.items():
            outs = [v.name for v in u.variables.values() if v.causality == "output" and v.type == "Real"]
            out_names[n] = outs
            offsets[n] = total
            total += len(outs)
        self.Y = np.zeros(max(total, 1))
        self.Y_prev = np.zeros_like(self.Y)
        # all connected inputs in one vector too, so the bond monitor reads them vectorised
        self.U = np.zeros(max(sum(len(v) for v in inputs.values()), 1))
        self.y_index = {}
        self.u_index = {}
        ua = 0
        for n, u in self.units.items():
            a = offsets[n]
            view = self.Y[a:a + len(out_names[n])]
            nin = len(inputs[n])
            u.bind([c.dst_var for c in inputs[n]], out_names[n], rollback=rollback, out_vals=view,
                   in_vals=self.U[ua:ua + nin])
            for i, o in enumerate(out_names[n]):
                self.y_index[f"{n}.{o}"] = a + i
            for i, c in enumerate(inputs[n]):
                self.u_index[f"{n}.{c.dst_var}"] = ua + i
            ua += nin
        self.ports = {}
        for n, u in self.units.items():
            cs = inputs[n]
            src = [self.y_index.get(f"{c.src_unit}.{c.src_var}") for c in cs]
            for c, s in zip(cs, src, strict=True):
                if s is None:
                    raise InputError(f"connection {c.label}: source is not a Real output", line=c.line,
                                     file=str(self.system.scenario.path))
            self.ports[n] = Port(u, src, [c.factor for c in cs], [c.offset for c in cs])
        self.input_index = {}
        for n, u in self.units.items():
            for i, name in enumerate(u.input_names):
                self.input_index[f"{n}.{name}"] = (n, i)

    def gather(self, name: str, extrapolate: bool = False) -> None:
        """Fill unit ``name``'s input view from ``Y`` (not yet sent to the FMU).

        ``extrapolate``: linear extrapolation to the middle of the receiving unit's step,
        ``u = y + (m/2) (y - y_prev)`` with m its rate (a first-order hold seen by a unit that
        steps over m macro steps)."""
        p = self.ports[name]
        if not p.n:
            return
        v = p.view
        self.Y.take(p.src, out=v)
        if extrapolate:
            c = 0.5 * self.rates[name]
            prev = np.take(self.Y_prev, p.src)
            v += c * (v - prev)
        if p.transform:
            v *= p.factor
            v += p.offset

    def communicate(self, k_next: int, units=None) -> None:
        """Feed-through pass at communication point ``k_next`` over ``units`` (default: every unit
        in topological order): a unit with direct feed-through that is at a point of its own rate
        gets its new inputs and its outputs are read again, so a rigid pass-through (slip ring) or
        a summing unit (interface loads) is exact at the point."""
        for u in self.topo if units is None else units:
            if u.name in self.ft_units and k_next % self.rates[u.name] == 0:
                self.gather(u.name)
                u.push()
                u.pull()

    def exchange_initial(self, t0: float, max_passes: int = 50) -> None:
        """Make the initial outputs consistent: feed-through passes in topological order until
        ``Y`` no longer changes (relative 1e-12)."""
        for u in self.units.values():
            u.pull()
        for _ in range(max_passes):
            before = self.Y.copy()
            for u in self.topo:
                self.gather(u.name)
                u.push()
                u.pull()
            if np.allclose(self.Y, before, rtol=1e-12, atol=1e-15):
                break
        else:
            raise UnitFailure("system", t0, f"initial outputs did not become consistent "
                              f"in {max_passes} exchange passes")
        self.Y_prev[:] = self.Y

    # --- rollback (iterative, ECCO) ---------------------------------------------------------
    def save_states(self) -> list:
        """Every unit's FMU state (raises :class:`UnitFailure` naming a unit that cannot roll back)."""
        return [(u, u.get_state()) for u in self.units.values()]

    @staticmethod
    def restore(states) -> None:
        for u, s in states:
            u.set_state(s)

    @staticmethod
    def free_states(states) -> None:
        for u, s in states:
            u.free_state(s)
