"""Execution: the clock and the step loop, with pluggable algorithms and observers.

Algorithms (how one macro step is taken; docs/architecture.md section 2):

- ``jacobi``: every unit steps from the same communication point with the inputs of that
  point, then all outputs are exchanged.
- ``gauss-seidel``: units step one after the other in the system's order (upstream first
  along the forward ports unless the scenario says otherwise); each takes the newest outputs.
- ``iterative``: per macro step, save every unit's state, step, exchange, compare the
  coupled inputs with those used, roll back and repeat until they agree within
  ``tolerance`` (fixed-point waveform iteration; ``coupling_theta`` weights end-of-step
  values: 1 = implicit, 0.5 = trapezoidal).  A unit that cannot roll back is a clear error.
- ``ecco``: energy-conserving variable step (Sadjina et al. 2017): the power-bond energy
  residual of each step drives a PI step-size controller; a step whose residual exceeds the
  tolerance is rejected and redone from the saved states when every unit supports rollback.

Options shared by all: input extrapolation (``zoh``, ``linear`` to the middle of the
receiving unit's step) and multi-rate (``rates``: a unit steps every m macro steps with
step m*H; its outputs change at the end of its step).

Every communication point ends with a feed-through pass: units with direct feed-through
receive their new inputs in topological order and their outputs are read again, so a
rigid pass-through (slip ring) or a summing unit (interface loads) is exact at the point.
"""

from __future__ import annotations

import math
import signal
import time as _time
from dataclasses import dataclass, field

import numpy as np

from cosim.engine import steploop
from cosim.errors import InputError, UnitFailure
from cosim.fmi.unit import FMI_OK_MAX, check_all_outputs
from cosim.model.system import System


@dataclass
class RunResult:
    """What a run produced (also when it stopped early)."""

    time: np.ndarray
    columns: list[str]
    data: np.ndarray  # (n_samples, n_columns)
    completed: bool
    stop_reason: str = ""
    error: str | None = None
    steps: int = 0
    rejected_steps: int = 0
    iterations: int = 0
    wall_time: float = 0.0
    bond_summary: dict = field(default_factory=dict)
    metadata: dict = field(default_factory=dict)

    def column(self, name: str) -> np.ndarray:
        try:
            return self.data[:, self.columns.index(name)]
        except ValueError:
            raise KeyError(f"no recorded column {name!r}; recorded: {', '.join(self.columns)}") from None


def bond_energies(has_pos, eff_held, pos0, pos1, flow, down_flow, eff0, eff1, h: float):
    """Energy each side of the bonds sees over a step (J): ``(e_up, e_down)``.

    Upstream: its held effort times its displacement (angle change where the unit publishes an
    angle, else flow * h); downstream: its held flow times the trapezoidal integral of its effort.
    Arrays of one step (one value per bond) or of a block of steps (one row per step)."""
    e_up = np.where(has_pos, eff_held * (pos1 - pos0), eff_held * flow * h)
    e_down = down_flow * h * 0.5 * (eff0 + eff1)
    return e_up, e_down


class _BondMonitor:
    """Power-bond monitor (docs/architecture.md section 3), vectorised over all bonds.

    Energy the upstream side sees over a step: its held effort input (torque, current) times
    its own displacement (angle change; for electrical bonds flow * h).  Energy the downstream
    side sees: its held flow input (speed, voltage) times the trapezoidal integral of its own
    effort output.  Their difference is the bond's energy residual (Sadjina et al. 2017); the
    momentum residual is h times the difference between the effort the upstream unit held and
    the one the downstream unit published at the start of the step.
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
        pos = [y_index.get(f"{b.up}.{b.position}") if b.position is not None else None for b in bonds]
        self.has_pos = np.array([p is not None for p in pos], dtype=bool)
        self.up_pos = np.array([p if p is not None else 0 for p in pos], dtype=np.intp)
        self.pos0 = np.zeros(n)
        self.eff0 = np.zeros(n)
        self.e_cum = np.zeros(n)
        self.e_abs = np.zeros(n)
        self.transferred = np.zeros(n)
        self.p_cum = np.zeros(n)

    def start(self) -> None:
        self.Y.take(self.up_pos, out=self.pos0)
        self.Y.take(self.down_eff, out=self.eff0)

    def energies(self, h: float):
        Y, U = self.Y, self.U
        eff_held = U[self.up_eff]
        e_up, e_down = bond_energies(self.has_pos, eff_held, self.pos0, Y[self.up_pos], Y[self.up_flow],
                                     U[self.down_flow], self.eff0, Y[self.down_eff], h)
        return e_up, e_down, eff_held

    def update(self, h: float) -> None:
        e_up, e_down, eff_held = self.energies(h)
        de = e_up - e_down
        self.e_cum += de
        self.e_abs += np.abs(de)
        self.transferred += np.abs(e_down)
        self.p_cum += h * (eff_held - self.eff0)

    def summary(self) -> dict:
        return {b.name: {"kind": b.kind, "energy_residual_J": float(self.e_cum[j]),
                         "energy_residual_abs_J": float(self.e_abs[j]),
                         "energy_transferred_J": float(self.transferred[j]),
                         "momentum_residual_Nms": float(self.p_cum[j])} for j, b in enumerate(self.bonds)}


class _BondBatch:
    """Fixed-step bond monitoring in blocks: per step, two gathers into a preallocated block; the
    energies of a whole block are then computed at once with the same operations, in the same
    order, as :meth:`_BondMonitor.update` (bit-identical sums).  Per-step numpy work on five-element
    vectors cost ~8 us of a ~95 us flight step; a block costs ~0.5 us per step.

    The start-of-step values (``pos0``, ``eff0``) are the previous step's end values: at a fixed
    step nothing changes the outputs between two steps.
    """

    def __init__(self, mon: _BondMonitor, size: int):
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


class _Port:
    """Gather plan of one unit's inputs from the global output vector."""

    __slots__ = ("unit", "src", "factor", "offset", "transform", "n", "view")

    def __init__(self, unit, src, factor, offset):
        self.unit = unit
        self.n = len(src)
        self.src = np.asarray(src, dtype=np.intp)
        self.factor = np.asarray(factor, dtype=float)
        self.offset = np.asarray(offset, dtype=float)
        self.transform = bool(np.any(self.factor != 1.0) or np.any(self.offset != 0.0))
        self.view = unit.in_vals[: self.n]


class Master:
    """Runs a :class:`System` with the scenario's experiment settings."""

    def __init__(self, system: System, record: list[str] | None = None, decimation: int | None = None,
                 progress: bool | None = None):
        self.system = system
        sc = system.scenario
        self.exp = sc.experiment
        self.record_refs = record if record is not None else sc.record
        self.decimation = decimation or sc.decimation
        self.progress = self.exp.progress if progress is None else progress
        self.units = system.units
        self.order = [self.units[n] for n in system.order]
        self.topo = [self.units[n] for n in system.topo_order]
        self.ft_units = system.feedthrough_units()
        self.rates = {n: int(self.exp.rates.get(n, 1)) for n in self.units}
        # Gauss-Seidel: a feed-through unit needs a second pass only if one of its sources
        # steps after it in the order (e.g. the slip ring, whose torque input comes from the
        # array stepping after it); the interface loads, last, are already up to date.
        pos = {n: i for i, n in enumerate(system.order)}
        late = set()
        for c in system.connections:
            if c.dst_unit in self.ft_units and pos[c.src_unit] >= pos[c.dst_unit]:
                late.add(c.dst_unit)
        self.gs_refresh = [u for u in self.topo if u.name in late]
        self.step_loop = "python"  # which loop ran the last run: "native" (cosim.engine.steploop) or "python"
        self.step_loop_note = ""  # why not native, when it could have been
        self._started = False

    # --- set-up ----------------------------------------------------------------------
    def _bind(self) -> None:
        rollback = self.exp.algorithm in ("iterative", "ecco")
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
        self.ports: dict[str, _Port] = {}
        for n, u in self.units.items():
            cs = inputs[n]
            src = [self.y_index.get(f"{c.src_unit}.{c.src_var}") for c in cs]
            for c, s in zip(cs, src, strict=True):
                if s is None:
                    raise InputError(f"connection {c.label}: source is not a Real output", line=c.line,
                                     file=str(self.system.scenario.path))
            self.ports[n] = _Port(u, src, [c.factor for c in cs], [c.offset for c in cs])
        self.input_index = {}
        for n, u in self.units.items():
            for i, name in enumerate(u.input_names):
                self.input_index[f"{n}.{name}"] = (n, i)

    def _gather(self, name: str, extrapolate: bool = False) -> None:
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

    def start(self) -> None:
        """Instantiate, set parameters, initialise and make the initial outputs consistent."""
        sc = self.system.scenario
        t0, t1 = self.exp.start, self.exp.stop
        try:
            for u in self.units.values():
                u.instantiate()
            self._started = True
            timing = self.input_time_references()
            for n, u in self.units.items():
                u.enter_initialization(t0, t1)
                for p, value in {**timing.get(n, {}), **sc.units[n].parameters}.items():
                    u.set_value(p, value)
            self._bind()
            for u in self.units.values():
                u.exit_initialization()
            self._exchange_initial()
        except BaseException:
            self.free()
            raise

    TIMING_PARAMETER = "input_time_reference"

    def input_time_references(self) -> dict[str, dict[str, float]]:
        """Values of the timing convention parameter (CONVENTIONS_FOR_UNITS rule 12).

        A unit that declares a Real parameter ``input_time_reference`` is told when, within
        the step it takes, the inputs it receives apply: 0 at the start (Jacobi, ECCO, and
        Gauss-Seidel when a source steps after it), 1 at the end (upstream-first Gauss-Seidel:
        every source of its forward inputs has already stepped), ``coupling_theta`` for the
        iterative algorithm.  A value set in the scenario wins.
        """
        alg = self.exp.algorithm
        pos = {n: i for i, n in enumerate(self.system.order)}
        out: dict[str, dict[str, float]] = {}
        for n, u in self.units.items():
            v = u.variables.get(self.TIMING_PARAMETER)
            if v is None or v.type != "Real" or v.causality != "parameter":
                continue
            if alg == "gauss-seidel":
                srcs = [c.src_unit for c in self.system.connections if c.dst_unit == n
                        and c.direction != "backward"]
                r = 1.0 if srcs and all(pos[s] < pos[n] for s in srcs) and self.rates[n] == 1 else 0.0
            elif alg == "iterative":
                r = float(self.exp.coupling_theta)
            else:
                r = 0.0
            out[n] = {self.TIMING_PARAMETER: r}
        return out

    def _exchange_initial(self, max_passes: int = 50) -> None:
        for u in self.units.values():
            u.pull()
        for _ in range(max_passes):
            before = self.Y.copy()
            for u in self.topo:
                self._gather(u.name)
                u.push()
                u.pull()
            if np.allclose(self.Y, before, rtol=1e-12, atol=1e-15):
                break
        else:
            raise UnitFailure("system", self.exp.start, f"initial outputs did not become consistent "
                              f"in {max_passes} exchange passes")
        self.Y_prev[:] = self.Y

    def free(self) -> None:
        """Terminate and free every unit (idempotent; also after errors)."""
        for u in self.units.values():
            try:
                u.free()
            except Exception:
                pass
        self._started = False

    # --- recording ---------------------------------------------------------------------
    def _record_plan(self) -> tuple[list[str], np.ndarray]:
        refs = self.record_refs
        if refs is None:
            refs = [k for k in self.y_index]
        idx = []
        for r in refs:
            if r not in self.y_index:
                unit, _, var = r.partition(".")
                if unit in self.units:
                    self.units[unit].var(var)  # raises with a suggestion if unknown
                    raise InputError(f"record.variables: {r!r} is not a Real output of unit {unit!r}",
                                     file=str(self.system.scenario.path),
                                     line=self.system.scenario.line_of("record", "variables"))
                raise InputError(f"record.variables: unknown unit in {r!r}",
                                 file=str(self.system.scenario.path))
            idx.append(self.y_index[r])
        return list(refs), np.asarray(idx, dtype=np.intp)

    # --- bonds -----------------------------------------------------------------------
    def _bond_monitor(self) -> _BondMonitor:
        return _BondMonitor(self.system.bonds, self.U, self.Y, self.y_index, self.u_index)

    # --- the run -----------------------------------------------------------------------
    def run(self) -> RunResult:
        """Run from start to stop.  On a unit failure or Ctrl-C, stop, free every unit and
        return what was recorded with ``completed = False`` and the reason."""
        exp = self.exp
        if not self._started:
            self.start()
        t_wall = _time.perf_counter()
        columns, rec_idx = self._record_plan()
        bonds = self._bond_monitor()
        h = exp.step
        n_steps = int(round((exp.stop - exp.start) / h))
        if n_steps < 1:
            raise InputError("experiment: stop - start is shorter than one step",
                             file=str(self.system.scenario.path))
        dec = self.decimation
        variable = exp.algorithm == "ecco"
        cap = (n_steps // dec + 2) if not variable else max(n_steps // dec + 2, 1024)
        nb = bonds.n
        ncr = len(columns)
        ncol = ncr + 2 * nb
        bond_cols = []
        for b in bonds.bonds:
            bond_cols += [f"bond.{b.name}.energy_residual", f"bond.{b.name}.momentum_residual"]
        all_cols = columns + bond_cols
        times = np.empty(cap)
        data = np.empty((cap, ncol))
        n_rec = 0
        t = exp.start
        times[0] = t
        data[0, : len(columns)] = self.Y[rec_idx]
        data[0, len(columns):] = 0.0
        n_rec = 1
        stop_reason = "completed"
        error = None
        completed = True
        interrupted = {"flag": False}
        prev_handler = None

        def _sigint(signum, frame):
            interrupted["flag"] = True

        try:
            prev_handler = signal.signal(signal.SIGINT, _sigint)
        except ValueError:  # not in the main thread
            prev_handler = None
        bar = None
        if self.progress:
            try:
                from tqdm import tqdm

                bar = tqdm(total=n_steps if not variable else None, unit="step", mininterval=0.5,
                           desc="cosim", leave=False)
            except Exception:
                bar = None
        step_fn = {"jacobi": self._step_jacobi, "gauss-seidel": self._step_gauss_seidel,
                   "iterative": self._step_iterative, "ecco": None}[exp.algorithm]
        if exp.algorithm in ("gauss-seidel", "jacobi") and exp.extrapolation == "zoh" and \
                all(m == 1 for m in self.rates.values()):
            self._plan = self._fast_plan()
            self._gauss_seidel = exp.algorithm == "gauss-seidel"
            self._refresh = self._fast_plan(self.gs_refresh if self._gauss_seidel else
                                            [u for u in self.topo if u.name in self.ft_units])
            step_fn = self._step_single_rate
        k = 0
        rejected = 0
        iterations = 0
        ecco = _EccoController(exp) if variable else None
        batch = _BondBatch(bonds, min(n_steps, 1024)) if nb and not variable else None
        native = None
        if step_fn == self._step_single_rate:
            native = self._native_loop(rec_idx, dec, ncol, batch)
        self.step_loop = "native" if native is not None else "python"
        err_state = np.seterr(all="ignore")  # an overflowing unit is caught by the NaN/Inf guard
        try:
            while native is not None and k < n_steps:  # blocks of steps in C (cosim.engine.steploop)
                if interrupted["flag"]:
                    raise KeyboardInterrupt
                n = min(n_steps - k, 1024 if batch is None else batch.size - batch.j)
                if n_rec + n // dec + 1 > cap:
                    cap = max(2 * cap, n_rec + n // dec + 1)
                    times = np.resize(times, cap)
                    data = np.resize(data, (cap, ncol))
                j0 = batch.j if batch is not None else 0
                done, fail, op, status, rows = native.run(
                    k, n, exp.start, h, times[n_rec:], data[n_rec:],
                    batch.u_rows[j0:] if batch is not None else None,
                    batch.y_rows[j0 + 1:] if batch is not None else None)
                if batch is not None:
                    first = k + (dec - (k + 1) % dec) % dec  # first recorded step of the block
                    batch.marks += [(n_rec + r, j0 + first - k + r * dec) for r in range(rows)]
                    batch.j = j0 + done
                n_rec += rows
                k += done
                t = exp.start + k * h if k else exp.start
                for u in self.order:
                    u.time = t
                if bar is not None:
                    bar.update(done)
                if fail == steploop.FAIL_CALL:
                    u, call = native.failed_op(op)
                    raise u.failed_call(call, status, t, h)
                if fail == steploop.FAIL_NONFINITE:
                    for u in self.order:
                        u.time = t + h
                    check_all_outputs(self.units.values())  # names the unit where it started
                    raise UnitFailure("master", t + h, "an output is not finite")
                if batch is not None and batch.j == batch.size:
                    batch.flush(h, data, ncr)
            while native is None:
                if variable:
                    if t >= exp.stop - 1e-12 * max(1.0, abs(exp.stop)):
                        break
                    h = min(ecco.h, exp.stop - t)
                elif k >= n_steps:
                    break
                if interrupted["flag"]:
                    raise KeyboardInterrupt
                if nb and batch is None:
                    bonds.start()
                if variable:
                    h, nrej, nit = self._step_ecco(t, h, k, bonds, ecco)
                    rejected += nrej
                    iterations += nit
                else:
                    iterations += step_fn(t, h, k)
                if not math.isfinite(self.Y.sum()):  # NaN/Inf guard: one reduction per step
                    check_all_outputs(self.units.values())  # names the unit where it started
                # power-bond monitor (docs/architecture.md section 3): energy each side sees over the step
                full = False
                if batch is not None:
                    full = batch.capture()
                elif nb:
                    bonds.update(h)
                t = exp.start + (k + 1) * h if not variable else t + h
                k += 1
                if k % dec == 0 or variable:
                    if n_rec >= cap:
                        times = np.resize(times, 2 * cap)
                        data = np.resize(data, (2 * cap, ncol))
                        cap *= 2
                    times[n_rec] = t
                    row = data[n_rec]
                    self.Y.take(rec_idx, out=row[:ncr])
                    if batch is not None:
                        batch.mark(n_rec)
                    elif nb:
                        row[ncr::2] = bonds.e_cum
                        row[ncr + 1::2] = bonds.p_cum
                    n_rec += 1
                if full:
                    batch.flush(h, data, ncr)
                if bar is not None:
                    bar.update(1)
        except UnitFailure as exc:
            completed = False
            stop_reason = "unit failure"
            error = str(exc)
        except KeyboardInterrupt:
            completed = False
            stop_reason = "interrupted"
            error = f"interrupted by the user at t = {t:.6g} s"
        finally:
            if batch is not None:  # the steps completed before a failure or Ctrl-C count too
                batch.flush(h, data, ncr)
            np.seterr(**err_state)
            if bar is not None:
                bar.close()
            if prev_handler is not None:
                signal.signal(signal.SIGINT, prev_handler)
            self.free()
        summary = bonds.summary()
        return RunResult(times[:n_rec].copy(), all_cols, data[:n_rec].copy(), completed, stop_reason,
                         error, k, rejected, iterations, _time.perf_counter() - t_wall, summary,
                         {**self.system.describe(), "step_loop": self.step_loop})

    # --- algorithms --------------------------------------------------------------------
    def _communicate(self, k_next: int, units=None) -> None:
        """Feed-through pass at a communication point (topological order)."""
        for u in self.topo if units is None else units:
            if u.name in self.ft_units and k_next % self.rates[u.name] == 0:
                self._gather(u.name)
                u.push()
                u.pull()

    def _step_jacobi(self, t: float, h: float, k: int) -> int:
        lin = self.exp.extrapolation == "linear"
        self.Y_prev_next = self.Y.copy() if lin else None
        for u in self.order:
            m = self.rates[u.name]
            if k % m == 0:
                self._gather(u.name, lin)
                u.push()
                u.step(t, m * h)
        for u in self.order:
            if (k + 1) % self.rates[u.name] == 0:
                u.pull()
        if lin:
            self.Y_prev[:] = self.Y_prev_next
        self._communicate(k + 1)
        return 1

    def _native_loop(self, rec_idx: np.ndarray, dec: int, ncol: int, batch: _BondBatch | None):
        """The plan of the single-rate loop in C (cosim.engine.steploop), or None (the Python loop runs):
        an FMI 3 unit, no compiler, or ``COSIM_STEP_LOOP=python``."""
        if any(not u.fmi_version.startswith("2") for u in self.order):
            self.step_loop_note = "an FMI 3.0 unit: the native loop calls FMI 2.0"
            return None
        fn, why = steploop.load_library()
        if fn is None:
            self.step_loop_note = why
            return None
        index = {u.name: j for j, u in enumerate(self.order)}
        S, T, G = steploop.OP_SET, steploop.OP_STEP, steploop.OP_GET
        if self.exp.algorithm == "gauss-seidel":
            ops = [(op, index[u.name]) for u in self.order for op in (S, T, G)]
        else:  # Jacobi: every unit steps on the outputs of time t, then all outputs are read
            ops = [(op, index[u.name]) for u in self.order for op in (S, T)] + \
                  [(G, index[u.name]) for u in self.order]
        ops += [(op, index[u.name]) for u, *_ in self._refresh for op in (S, G)]
        ports = [(src, factor, offset) for _, src, _, factor, offset, *_ in self._plan]
        self.step_loop_note = ""
        return steploop.NativeLoop(fn, self.order, ports, ops, self.Y, self.U, rec_idx, dec, ncol,
                                   batch.u_idx if batch is not None else None,
                                   batch.y_idx if batch is not None else None)

    def _fast_plan(self, units=None):
        """Per unit (unit, source indices, input view, factor, offset, set, doStep, get) for the
        single-rate, zero-order-hold loops: no dictionary look-up, branch or method frame per
        unit and call (``Unit.fast_calls``)."""
        plan = []
        for u in self.order if units is None else units:
            p = self.ports[u.name]
            plan.append((u, p.src if p.n else None, p.view, p.factor if p.transform else None, p.offset,
                         *u.fast_calls()))
        return plan

    def _step_single_rate(self, t: float, h: float, k: int) -> int:
        """One single-rate, zero-order-hold step: Gauss-Seidel reads each unit's outputs right after
        its step (the next unit sees them); Jacobi steps every unit on the outputs of time t, then
        reads them all.  Then the feed-through refresh at the new communication point."""
        take = self.Y.take
        t1 = t + h
        gauss_seidel = self._gauss_seidel
        put_inputs = self._put_inputs
        for entry in self._plan:
            put_inputs(entry, take, t, h)
            u, advance, fetch = entry[0], entry[6], entry[7]
            s = advance(t, h)
            if s > FMI_OK_MAX:
                raise u.failed_call("doStep", s, t, h)
            u.time = t1
            if gauss_seidel:
                s = fetch()
                if s > FMI_OK_MAX:
                    raise u.failed_call("get", s, t, h)
        if not gauss_seidel:
            for u, *_, fetch in self._plan:
                s = fetch()
                if s > FMI_OK_MAX:
                    raise u.failed_call("get", s, t, h)
        self._refresh_fast(t, h)
        return 1

    def _refresh_fast(self, t: float, h: float) -> None:
        """Feed-through pass at the new communication point over ``self._refresh`` (the single-rate
        form of :meth:`_communicate`)."""
        take = self.Y.take
        put_inputs = self._put_inputs
        for entry in self._refresh:
            put_inputs(entry, take, t, h)
            s = entry[7]()
            if s > FMI_OK_MAX:
                raise entry[0].failed_call("get", s, t, h)

    @staticmethod
    def _put_inputs(entry, take, t: float, h: float) -> None:
        """Gather a unit's inputs from the output vector (with their linear transform) and set them,
        for a :meth:`_fast_plan` entry."""
        u, src, view, factor, offset, put = entry[:6]
        if src is not None:
            take(src, out=view)
            if factor is not None:
                view *= factor
                view += offset
        s = put()
        if s > FMI_OK_MAX:
            raise u.failed_call("set", s, t, h)

    def _step_gauss_seidel(self, t: float, h: float, k: int) -> int:
        lin = self.exp.extrapolation == "linear"
        if lin:
            snapshot = self.Y.copy()
        for u in self.order:
            m = self.rates[u.name]
            if k % m == 0:
                self._gather(u.name, lin)
                u.push()
                u.step(t, m * h)
                if (k + 1) % m == 0:
                    u.pull()
            elif (k + 1) % m == 0:
                u.pull()
        if lin:
            self.Y_prev[:] = snapshot
        self._communicate(k + 1, self.gs_refresh)
        return 1

    def _save_states(self):
        return [(u, u.get_state()) for u in self.units.values()]

    def _restore(self, states) -> None:
        for u, s in states:
            u.set_state(s)

    def _free_states(self, states) -> None:
        for u, s in states:
            u.free_state(s)

    def _step_iterative(self, t: float, h: float, k: int) -> int:
        """Fixed-point coupling of the step's inputs u = G(u), accelerated by Anderson mixing.

        G steps every unit over [t, t+h] with held inputs u and returns
        (1 - theta) u(t) + theta u(t+h).  Plain fixed-point iteration diverges on a stiff
        coupling (the map is not a contraction); Anderson acceleration (Walker & Ni 2011,
        equivalent to GMRES on a linear map) converges there in a few iterations.
        Inputs are compared in the scale (1 + |u|) so units of different size weigh alike.
        """
        exp = self.exp
        theta = exp.coupling_theta
        states = self._save_states()
        names = [n for n, p in self.ports.items() if p.n]
        sizes = [self.ports[n].n for n in names]
        try:
            y_start = self.Y.copy()
            for n in names:
                self._gather(n)
            u0 = np.concatenate([self.ports[n].view for n in names]) if names else np.zeros(0)
            u = u0.copy()
            hist_u: list[np.ndarray] = []
            hist_r: list[np.ndarray] = []
            memory = 8
            worst = math.inf
            for it in range(1, exp.max_iterations + 1):
                off = 0
                for n, m in zip(names, sizes, strict=True):
                    self.ports[n].view[:] = u[off:off + m]
                    off += m
                for unit in self.order:
                    unit.push()
                    unit.step(t, h)
                for unit in self.order:
                    unit.pull()
                self._communicate(k + 1)
                for n in names:
                    self._gather(n)
                g = (1.0 - theta) * u0 + theta * np.concatenate([self.ports[n].view for n in names])
                if not np.all(np.isfinite(g)):  # a unit gave NaN/Inf: name it instead of iterating on it
                    check_all_outputs(self.units.values())
                    raise UnitFailure("iterative coupling", t, "coupled inputs are not finite")
                scale = 1.0 + np.abs(g)
                r = (g - u) / scale
                worst = float(np.abs(r).max()) / exp.tolerance if len(r) else 0.0
                if worst <= 1.0:
                    return it
                if it == exp.max_iterations:
                    break
                self._restore(states)
                self.Y[:] = y_start
                hist_u.append(u.copy())
                hist_r.append(r.copy())
                if len(hist_u) > memory + 1:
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
            self._free_states(states)

    def _step_ecco(self, t, h, k, bonds, ctl) -> tuple[float, int, int]:
        """One accepted ECCO step; returns (h_taken, rejected, iterations)."""
        can_roll = all(u.can_get_set_state for u in self.units.values())
        rejected = 0
        while True:
            states = self._save_states() if can_roll else None
            y_start = self.Y.copy()
            try:
                for u in self.order:
                    self._gather(u.name)
                    u.push()
                    u.step(t, h)
                for u in self.order:
                    u.pull()
                self._communicate(k + 1)
                eps = 0.0
                if bonds.n:
                    e_up, e_down, _ = bonds.energies(h)
                    eps = float(np.max(np.abs(e_up - e_down) / (ctl.rtol * (np.abs(e_up) + np.abs(e_down))
                                                                 + ctl.atol)))
                accept = eps <= 1.0 or not can_roll or h <= ctl.h_min * (1 + 1e-12)
                if accept:
                    ctl.accept(h, eps)
                    return h, rejected, 1
                rejected += 1
                self._restore(states)
                self.Y[:] = y_start
                h = ctl.reject(h, eps)
            finally:
                if states is not None:
                    self._free_states(states)


class _EccoController:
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


def run_scenario(scenario, record=None, decimation=None, progress=None) -> RunResult:
    """Load the system of a scenario, run it and return the result (units always freed)."""
    system = System(scenario)
    master = Master(system, record=record, decimation=decimation, progress=progress)
    try:
        return master.run()
    finally:
        master.free()


def finite_or_none(x: float) -> float | None:
    return x if math.isfinite(x) else None
