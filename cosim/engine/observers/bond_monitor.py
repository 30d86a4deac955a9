"""The power-bond energy ledger (docs/architecture.md section 3), vectorised over all bonds.

Energy the upstream side of a bond sees over a step: its held effort input (torque, current)
times its own displacement (angle change; for electrical bonds flow * h).  Energy the downstream
side sees: its held flow input (speed, voltage) times the trapezoidal integral of its own effort
output.  Their difference is the bond's energy residual (Sadjina et al. 2017, "Energy conservation
in co-simulation", Eq. 9-11); the momentum residual is h times the difference between the effort
the upstream unit held and the one the downstream unit published at the start of the step.

:class:`BondMonitor` computes them for one step (ECCO uses it as its error estimate);
:class:`BondBatch` does the same for blocks of fixed steps; :class:`BondLedger` is the observer
that keeps the running sums and writes them into the recorded rows.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from cosim.engine.observers.recorder import Recorder


def bond_energies(has_pos, eff_held, pos0, pos1, flow, down_flow, eff0, eff1, h: float):
    """Energy each side of the bonds sees over a step (J): ``(e_up, e_down)``.

    Upstream: its held effort times its displacement (angle change where the unit publishes an
    angle, else flow * h); downstream: its held flow times the trapezoidal integral of its effort.
    Arrays of one step (one value per bond) or of a block of steps (one row per step)."""
    e_up = np.where(has_pos, eff_held * (pos1 - pos0), eff_held * flow * h)
    e_down = down_flow * h * 0.5 * (eff0 + eff1)
    return e_up, e_down


def _position_variable(bond) -> str | None:
    """The upstream unit's angle output of a mechanical bond (``unit.variable``), or None.

    The bond's declared position port (cosim.model.ports.Bond.position; docs/architecture.md
    section 3): None for electrical bonds and for a port without an angle in rad."""
    return f"{bond.up}.{bond.position}" if bond.position is not None else None


class BondMonitor:
    """Energy and momentum residuals of every bond of a system, one step at a time.

    Parameters
    ----------
    bonds : list of cosim.model.system.Bond
        The bonds to monitor.
    U, Y : numpy.ndarray
        The execution's input and output vectors (:class:`cosim.engine.wiring.Wiring`).
    y_index, u_index : dict
        ``unit.variable`` -> index into ``Y`` / ``U``.
    """

    def __init__(self, bonds, U, Y, y_index, u_index):
        self.bonds = list(bonds)
        self.U, self.Y = U, Y
        n = len(self.bonds)
        self.n = n
        self.up_eff = np.array([u_index[f"{b.up}.{b.up_effort}"] for b in bonds], dtype=np.intp)
        self.down_flow = np.array([u_index[f"{b.down}.{b.down_flow}"] for b in bonds], dtype=np.intp)
        self.up_flow = np.array([y_index[f"{b.up}.{b.up_flow}"] for b in bonds], dtype=np.intp)
        self.down_eff = np.array([y_index[f"{b.down}.{b.down_effort}"] for b in bonds], dtype=np.intp)
        pos = [y_index.get(v) if (v := _position_variable(b)) is not None else None for b in bonds]
        self.has_pos = np.array([p is not None for p in pos], dtype=bool)
        self.up_pos = np.array([p if p is not None else 0 for p in pos], dtype=np.intp)
        self.pos0 = np.zeros(n)
        self.eff0 = np.zeros(n)
        self.e_cum = np.zeros(n)
        self.e_abs = np.zeros(n)
        self.transferred = np.zeros(n)
        self.p_cum = np.zeros(n)

    def start(self) -> None:
        """Take the start-of-step values (angle, effort the downstream unit publishes)."""
        self.Y.take(self.up_pos, out=self.pos0)
        self.Y.take(self.down_eff, out=self.eff0)

    def energies(self, h: float):
        """``(e_up, e_down, effort held)`` of the step just taken (J, J, N.m or A)."""
        Y, U = self.Y, self.U
        eff_held = U[self.up_eff]
        e_up, e_down = bond_energies(self.has_pos, eff_held, self.pos0, Y[self.up_pos], Y[self.up_flow],
                                     U[self.down_flow], self.eff0, Y[self.down_eff], h)
        return e_up, e_down, eff_held

    def update(self, h: float) -> None:
        """Add the step just taken (of size ``h``, s) to the running sums."""
        e_up, e_down, eff_held = self.energies(h)
        de = e_up - e_down
        self.e_cum += de
        self.e_abs += np.abs(de)
        self.transferred += np.abs(e_down)
        self.p_cum += h * (eff_held - self.eff0)

    def summary(self) -> dict:
        """Per bond: kind, energy residual (J), its absolute sum (J), energy transferred (J),
        momentum residual (N.m.s)."""
        return {b.name: {"kind": b.kind, "energy_residual_J": float(self.e_cum[j]),
                         "energy_residual_abs_J": float(self.e_abs[j]),
                         "energy_transferred_J": float(self.transferred[j]),
                         "momentum_residual_Nms": float(self.p_cum[j])} for j, b in enumerate(self.bonds)}


class BondBatch:
    """Fixed-step bond monitoring in blocks: per step, two gathers into a preallocated block; the
    energies of a whole block are then computed at once with the same operations, in the same
    order, as :meth:`BondMonitor.update` (bit-identical sums).  Per-step numpy work on five-element
    vectors cost ~8 us of a ~95 us flight step; a block costs ~0.5 us per step.

    The start-of-step values (``pos0``, ``eff0``) are the previous step's end values: at a fixed
    step nothing changes the outputs between two steps.  The native loop
    (``cosim.engine.steploop``) fills ``u_rows`` / ``y_rows`` itself.
    """

    def __init__(self, mon: BondMonitor, size: int):
        self.mon = mon
        n = mon.n
        self.n = n
        self.size = size
        self.u_idx = np.concatenate([mon.up_eff, mon.down_flow])
        self.y_idx = np.concatenate([mon.up_pos, mon.up_flow, mon.down_eff])
        self.u_rows = np.empty((size, 2 * n))
        self.y_rows = np.empty((size + 1, 3 * n))  # row 0: the start of the block's first step
        mon.Y.take(self.y_idx, out=self.y_rows[0])
        self.j = 0
        self.marks: list[tuple[int, int]] = []  # (recorded row, step in the block)

    def capture(self) -> bool:
        """Keep this step's held inputs and end outputs; True when the block is full."""
        j = self.j
        self.mon.U.take(self.u_idx, out=self.u_rows[j])
        j += 1
        self.mon.Y.take(self.y_idx, out=self.y_rows[j])
        self.j = j
        return j == self.size

    def mark(self, row: int) -> None:
        """Recorded row ``row`` shows the residuals after the last captured step."""
        self.marks.append((row, self.j - 1))

    def flush(self, h: float, data: np.ndarray, ncr: int) -> None:
        """Accumulate the block into the monitor and fill the marked rows' residual columns."""
        j, n, m = self.j, self.n, self.mon
        if j == 0:
            return
        u, y1, y0 = self.u_rows[:j], self.y_rows[1:j + 1], self.y_rows[:j]
        eff_held = u[:, :n]
        e_up, e_down = bond_energies(m.has_pos, eff_held, y0[:, :n], y1[:, :n], y1[:, n:2 * n], u[:, n:],
                                     y0[:, 2 * n:], y1[:, 2 * n:], h)
        de = e_up - e_down
        # running sums in step order, as the per-step loop adds them
        e_run = np.add.accumulate(np.vstack([m.e_cum, de]))
        p_run = np.add.accumulate(np.vstack([m.p_cum, h * (eff_held - y0[:, 2 * n:])]))
        m.e_abs = np.add.accumulate(np.vstack([m.e_abs, np.abs(de)]))[-1]
        m.transferred = np.add.accumulate(np.vstack([m.transferred, np.abs(e_down)]))[-1]
        m.e_cum = e_run[-1].copy()
        m.p_cum = p_run[-1].copy()
        if self.marks:
            rows = np.array([r for r, _ in self.marks], dtype=np.intp)
            at = np.array([k + 1 for _, k in self.marks], dtype=np.intp)
            data[rows, ncr::2] = e_run[at]
            data[rows, ncr + 1::2] = p_run[at]
            self.marks.clear()
        self.y_rows[0] = self.y_rows[j]
        self.j = 0


class BondLedger:
    """Observer: the running energy and momentum residual of every bond, written into the
    recorded rows (columns ``bond.NAME.energy_residual``, ``bond.NAME.momentum_residual``).

    Parameters
    ----------
    monitor : BondMonitor
        The bonds and the execution's vectors.
    recorder : Recorder
        Whose rows receive the residual columns (after the recorded variables).
    h : float
        The fixed macro step (s), or None for a variable step: then every step is added
        on its own; otherwise blocks of ``block`` steps are batched (:class:`BondBatch`).
    """

    def __init__(self, monitor: BondMonitor, recorder: Recorder, h: float | None, block: int):
        self.mon = monitor
        self.n = monitor.n
        self.rec = recorder
        self.h = h
        self.batch = BondBatch(monitor, block) if h is not None and self.n else None

    @staticmethod
    def columns(bonds) -> list[str]:
        """Names of the recorded columns, two per bond."""
        cols = []
        for b in bonds:
            cols += [f"bond.{b.name}.energy_residual", f"bond.{b.name}.momentum_residual"]
        return cols

    @staticmethod
    def column_units(bonds, unit_of) -> dict[str, str]:
        """Units of the residual columns: energy in J when effort and flow are declared in N.m and
        rad/s or in A and V (their product is then W), momentum in the effort's unit times s.
        ``unit_of("unit.variable")``: the unit the FMU declares, or None (then no unit is written)."""
        out = {}
        for b in bonds:
            effort = unit_of(f"{b.up}.{b.up_effort}")
            if (effort, unit_of(f"{b.up}.{b.up_flow}")) in (("N.m", "rad/s"), ("A", "V")):
                out[f"bond.{b.name}.energy_residual"] = "J"
            if effort:
                out[f"bond.{b.name}.momentum_residual"] = f"{effort}.s"
        return out

    def simulation_initialized(self, t0: float) -> None:
        self.final = 1  # recorded rows whose residual columns are final (row 0: zeros)
        if self.batch is None:
            self.mon.start()

    def step_complete(self, k: int, t: float, h: float) -> None:
        rec, ncr = self.rec, self.rec.n_vars
        batch = self.batch
        if batch is not None:
            full = batch.capture()
            if rec.row >= 0:
                batch.mark(rec.row)
            if full:
                batch.flush(h, rec.data, ncr)
                self.final = rec.n
            return
        mon = self.mon
        mon.update(h)
        if rec.row >= 0:
            row = rec.data[rec.row]
            row[ncr::2] = mon.e_cum
            row[ncr + 1::2] = mon.p_cum
        self.final = rec.n
        mon.start()  # the end of this step is the start of the next: nothing changes Y in between

    def block_complete(self, k0: int, done: int, first_row: int, rows: int, dec: int) -> None:
        """A native block (``cosim.engine.steploop``) captured steps ``k0 .. k0 + done - 1`` into
        the batch rows from ``batch.j`` and recorded ``rows`` rows from ``first_row`` (every
        ``dec``-th step)."""
        batch = self.batch
        j0 = batch.j
        first = k0 + (dec - (k0 + 1) % dec) % dec  # first recorded step of the block
        batch.marks += [(first_row + r, j0 + first - k0 + r * dec) for r in range(rows)]
        batch.j = j0 + done
        if batch.j == batch.size:
            batch.flush(self.h, self.rec.data, self.rec.n_vars)
            self.final = self.rec.n

    def simulation_finished(self) -> None:
        # the steps completed before a failure or Ctrl-C count too
        if self.batch is not None:
            self.batch.flush(self.h, self.rec.data, self.rec.n_vars)
        self.final = self.rec.n

    def summary(self) -> dict:
        return self.mon.summary()
