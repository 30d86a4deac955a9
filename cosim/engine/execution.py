"""Execution: the clock, the units' life cycle and the step loop (libcosim's ``execution``).

A run is: instantiate and initialise every unit (:meth:`Execution.start`), then per step ask
the algorithm to take it and tell the observers, until the stop time, a unit failure or Ctrl-C;
every unit is freed in all cases and what was recorded is returned.

- Algorithms (``cosim/engine/algorithms/``, one file each) decide how a step is taken:
  ``jacobi``, ``gauss-seidel`` (schedules of set / doStep / get), ``iterative`` (rollback and
  fixed-point coupling), ``ecco`` (variable step on the bonds' energy residual).  Options shared
  by the fixed-step ones: input extrapolation (``zoh``, ``linear`` to the middle of the
  receiving unit's step) and multi-rate (``rates``: a unit steps every m macro steps with step
  m*H; its outputs change at the end of its step).
- Observers (``cosim/engine/observers/``) watch the steps: the recorder, the bond ledger, the
  progress bar.
- Every communication point ends with a feed-through pass (:meth:`Wiring.communicate`).
- A step whose outputs are not finite does not count: the NaN/Inf guard names the unit where it
  started (one reduction per step).

With a schedule, a single rate and zero-order hold, the steps run in blocks in C
(``cosim.engine.steploop``), which also records and captures the bonds; results are
bit-identical to the Python loop.
"""

from __future__ import annotations

import math
import os
import signal
import time as _time
from dataclasses import dataclass, field

import numpy as np

import cosim.engine.steploop as steploop
from cosim.engine.algorithms import algorithm_class
from cosim.engine.observers import BondLedger, BondMonitor, Progress, RealTimePacer, Recorder
from cosim.engine.observers.real_time import steps_per_deadline
from cosim.engine.observers.stream import Stream
from cosim.engine.wiring import Wiring
from cosim.errors import InputError, Terminated, UnitFailure, UnitRefused
from cosim.fmi.unit import check_all_outputs
from cosim.model.system import System

BLOCK = 1024  # steps per native block and per bond-ledger batch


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
    units: dict[str, str] = field(default_factory=dict)  # column -> unit its FMU declares (absent: none declared)

    def column(self, name: str) -> np.ndarray:
        try:
            return self.data[:, self.columns.index(name)]
        except ValueError:
            raise KeyError(f"no recorded column {name!r}; recorded: {', '.join(self.columns)}") from None


class _Interrupt:
    """Ctrl-C (SIGINT) and SIGTERM set a flag that the loop reads between steps, so a unit is never
    interrupted in the middle of an FMI call (and every unit can be freed)."""

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self):
        self.flag = False
        self.signum = signal.SIGINT
        self._previous: dict = {}

    def _handler(self, signum, frame) -> None:
        self.flag = True
        self.signum = signum

    def exception(self) -> KeyboardInterrupt:
        """What the loop raises when the flag is set."""
        return Terminated() if self.signum == signal.SIGTERM else KeyboardInterrupt()

    def install(self) -> None:
        for s in self.SIGNALS:
            try:
                self._previous[s] = signal.signal(s, self._handler)
            except ValueError:  # not in the main thread
                pass

    def restore(self) -> None:
        for s, previous in self._previous.items():
            signal.signal(s, previous)
        self._previous.clear()


class _State:
    """Steps completed and time reached (s): what a failure or Ctrl-C reports."""

    __slots__ = ("k", "t")

    def __init__(self, t0: float):
        self.k = 0
        self.t = t0


class Execution:
    """Runs a :class:`System` with the scenario's experiment settings.

    Parameters
    ----------
    system : System
        The checked system.
    record : list of str, optional
        ``unit.output`` names to record (default: the scenario's, else every Real output).
    decimation : int, optional
        Record every n-th step (default: the scenario's).
    progress : bool, optional
        Show a progress bar (default: the experiment's setting).
    """

    TIMING_PARAMETER = "input_time_reference"

    def __init__(self, system: System, record: list[str] | None = None, decimation: int | None = None,
                 progress: bool | None = None, sink=None):
        self.system = system
        sc = system.scenario
        self.exp = sc.experiment
        self.record_refs = record if record is not None else sc.record
        self.decimation = decimation or sc.decimation
        self.progress = self.exp.progress if progress is None else progress
        self.wiring = Wiring(system)
        self.units = system.units
        self.order = self.wiring.order
        self.rates = self.wiring.rates
        self.ft_units = self.wiring.ft_units
        self.algorithm = algorithm_class(self.exp.algorithm)(self.wiring, self.exp)
        self.step_loop = "python"  # which loop ran the last run: "native" (cosim.engine.steploop) or "python"
        self.step_loop_note = ""  # why not native, when it could have been
        self._observers: list = []
        self._started = False
        self.sink = sink  # a RowSink (cosim.engine.observers.stream) that receives the rows as they are recorded
        self.stream_interval_s = 1.0  # wall time between two hand-overs to the sink at most

    def add_observer(self, observer) -> None:
        """Call ``observer`` (:class:`cosim.engine.observers.Observer`) at every step of the next
        runs, after the recorder and the bond ledger.  It sees every step, so the steps then run
        in the Python loop (the native loop calls no Python between the steps of a block)."""
        self._observers.append(observer)

    @property
    def Y(self) -> np.ndarray:
        """The output vector (every unit's Real outputs)."""
        return self.wiring.Y

    # --- life cycle ------------------------------------------------------------------
    def start(self) -> None:
        """Instantiate, set parameters, initialise and make the initial outputs consistent."""
        sc = self.system.scenario
        t0, t1 = self.exp.start, self.exp.stop
        # A signal that lands while a unit's code runs (a Python FMU imports its model in the
        # same interpreter) would be raised inside that code, and the FMU reports it as its own
        # failure ("cannot instantiate"): held here as a flag, raised once the units are ready.
        interrupt = _Interrupt()
        interrupt.install()
        try:
            self._start(sc, t0, t1)
        except BaseException:
            if interrupt.flag:  # what failed was the signal reaching a unit's code
                raise interrupt.exception() from None
            raise
        finally:
            interrupt.restore()
        if interrupt.flag:
            self.free()
            raise interrupt.exception()

    def _start(self, sc, t0: float, t1: float) -> None:
        try:
            for u in self.units.values():
                u.instantiate()
            self._started = True
            timing = self.input_time_references()
            for n, u in self.units.items():
                u.enter_initialization(t0, t1)
                for p, value in {**timing.get(n, {}), **sc.units[n].parameters}.items():
                    u.set_value(p, value)
            self.wiring.bind(rollback=self.algorithm.needs_rollback)
            self.algorithm.setup()
            for u in self.units.values():
                u.exit_initialization()
            self.wiring.exchange_initial(t0)
        except UnitFailure as exc:  # before the first step: the unit refused what it was given
            self.free()
            raise UnitRefused(exc, str(sc.path)) from None
        except BaseException:
            self.free()
            raise

    def input_time_references(self) -> dict[str, dict[str, float]]:
        """Values of the timing convention parameter (docs/physics/CONVENTIONS_FOR_UNITS.md rule 12).

        A unit that declares a Real parameter ``input_time_reference`` is told when, within
        the step it takes, the inputs it receives apply (the algorithm's answer: 0 at the start,
        1 at the end, ``coupling_theta`` for the iterative algorithm).  A value set in the
        scenario wins.
        """
        out: dict[str, dict[str, float]] = {}
        for n, u in self.units.items():
            v = u.variables.get(self.TIMING_PARAMETER)
            if v is None or v.type != "Real" or v.causality != "parameter":
                continue
            out[n] = {self.TIMING_PARAMETER: self.algorithm.input_time_reference(n)}
        return out

    def free(self) -> None:
        """Terminate and free every unit (idempotent; also after errors)."""
        for u in self.units.values():
            try:
                u.free()
            except Exception:
                pass
        self._started = False

    def _record_plan(self) -> tuple[list[str], np.ndarray]:
        y_index = self.wiring.y_index
        refs = self.record_refs
        if refs is None:
            refs = list(y_index)
        idx = []
        for r in refs:
            if r not in y_index:
                unit, _, var = r.partition(".")
                if unit in self.units:
                    self.units[unit].var(var)  # raises with a suggestion if unknown
                    raise InputError(f"record.variables: {r!r} is not a Real output of unit {unit!r}",
                                     file=str(self.system.scenario.path),
                                     line=self.system.scenario.line_of("record", "variables"))
                raise InputError(f"record.variables: unknown unit in {r!r}",
                                 file=str(self.system.scenario.path))
            idx.append(y_index[r])
        return list(refs), np.asarray(idx, dtype=np.intp)

    # --- the run -----------------------------------------------------------------------
    def run(self) -> RunResult:
        """Run from start to stop.  On a unit failure or Ctrl-C, stop, free every unit and
        return what was recorded with ``completed = False`` and the reason."""
        exp, alg, w = self.exp, self.algorithm, self.wiring
        # a signal from here on sets a flag the step loop reads: it never lands inside a unit's
        # code (start-up, the algorithm's set-up), and the units are freed whatever happens
        interrupt = _Interrupt()
        interrupt.install()
        try:
            if not self._started:
                self.start()
            t_wall = _time.perf_counter()
            columns, rec_idx = self._record_plan()
            n_steps = int(round((exp.stop - exp.start) / exp.step))
            if n_steps < 1:
                raise InputError("experiment: stop - start is shorter than one step",
                                 file=str(self.system.scenario.path))
            variable = alg.variable_step
            dec = self.decimation
            bonds = BondMonitor(self.system.bonds, w.U, w.Y, w.y_index, w.u_index)
            bond_cols = BondLedger.columns(bonds.bonds)
            cap = max(n_steps // dec + 2, 1024) if variable else n_steps // dec + 2
            check_memory(cap, len(columns) + len(bond_cols) + 1, self.system.scenario)
            recorder = Recorder(w.Y, rec_idx, len(bond_cols), dec, cap, exp.start, every_step=variable)
            ledger = BondLedger(bonds, recorder, None if variable else exp.step, min(n_steps, BLOCK))
            progress = Progress(None if variable else n_steps) if self.progress else None
            if progress is not None and progress.bar is None:  # no tqdm: no bar
                progress = None
            # real time (experiment.real_time = F > 0): the pacer comes last, so a step's cost includes the observers
            pacer = None
            if exp.real_time:
                every = 1 if variable else steps_per_deadline(exp.step)
                pacer = RealTimePacer(exp.real_time, every, cap if variable else n_steps // every + 1)
            col_units = self.column_units(columns + bond_cols, bonds.bonds)
            # the rows stream to the sink as they are recorded; not in real time, where writing a second of
            # rows (~0.2 s for the flight chain) would miss every deadline of that time: written at the end
            stream = Stream(self.sink, recorder, columns + bond_cols, col_units, BLOCK, self.stream_interval_s,
                            ledger=ledger if bonds.n else None) if self.sink is not None and pacer is None else None
            observers = [recorder] + ([ledger] if bonds.n else []) + ([stream] if stream is not None else []) \
                + ([progress] if progress is not None else []) + self._observers \
                + ([pacer] if pacer is not None else [])
            alg.initialize()
            native = self._native_loop(alg.native_schedule(), recorder, ledger)
            self.step_loop = "native" if native is not None else "python"
        except BaseException:
            interrupt.restore()
            self.free()
            raise
        state = _State(exp.start)
        err_state = np.seterr(all="ignore")  # an overflowing unit is caught by the NaN/Inf guard
        completed, stop_reason, error = True, "completed", None
        try:
            for o in observers:
                o.simulation_initialized(exp.start)
            if native is not None:
                self._run_native(native, state, n_steps, interrupt, recorder, ledger, progress, pacer, stream)
            else:
                self._run_python(state, n_steps, interrupt, observers)
        except UnitFailure as exc:
            completed, stop_reason, error = False, "unit failure", str(exc)
        except Terminated:
            completed, stop_reason = False, "terminated"
            error = f"terminated (SIGTERM) at t = {state.t:.6g} s"
        except KeyboardInterrupt:
            completed, stop_reason = False, "interrupted"
            error = f"interrupted by the user at t = {state.t:.6g} s"
        finally:
            for o in observers:
                o.simulation_finished()
            np.seterr(**err_state)
            interrupt.restore()
            self.free()
        times, data = recorder.result()
        return RunResult(times, columns + bond_cols, data, completed, stop_reason, error, state.k, alg.rejected,
                         alg.iterations, _time.perf_counter() - t_wall, bonds.summary(),
                         {**self.system.describe(), "step_loop": self.step_loop,
                          **({"real_time": pacer.summary()} if pacer is not None else {}),
                          **({"stream_write_s": stream.write_s} if stream is not None else {})}, col_units)

    def column_units(self, columns: list[str], bonds) -> dict[str, str]:
        """The unit of each recorded column as its FMU declares it (columns without one are left out);
        a bond's residuals: :meth:`BondLedger.column_units` from its effort's declared unit."""
        def unit_of(ref: str) -> str | None:
            unit, _, var = ref.partition(".")
            v = self.units[unit].variables.get(var) if unit in self.units else None
            return v.unit if v is not None else None

        out = {c: u for c in columns if c in self.wiring.y_index and (u := unit_of(c))}
        out.update(BondLedger.column_units(bonds, unit_of))
        return out

    def _run_python(self, state: _State, n_steps: int, interrupt: _Interrupt, observers: list) -> None:
        """The step loop: the algorithm takes the step, the guard checks it, the observers see it."""
        exp, alg, Y = self.exp, self.algorithm, self.wiring.Y
        units = self.units.values()
        isfinite = math.isfinite
        stop, t0, h = exp.stop, exp.start, exp.step
        end = stop - 1e-12 * max(1.0, abs(stop))  # a variable step ends within rounding of stop
        variable = alg.variable_step
        k, t = 0, t0
        while (t < end) if variable else (k < n_steps):
            if interrupt.flag:
                raise interrupt.exception()
            h = alg.do_step(t, alg.step_size(t, stop) if variable else h, k)
            if not isfinite(Y.sum()):  # NaN/Inf guard: a step with non-finite outputs does not count
                check_all_outputs(units)  # names the unit where it started
            k += 1
            t = t + h if variable else t0 + k * h
            state.k, state.t = k, t
            for o in observers:
                o.step_complete(k, t, h)

    # --- the native loop ---------------------------------------------------------------
    def _native_loop(self, schedule, recorder: Recorder, ledger: BondLedger):
        """The algorithm's schedule as the C loop's plan (cosim.engine.steploop), or None (the Python
        loop runs): no schedule for these settings, an added observer, an FMI 3 unit, no compiler,
        or ``COSIM_STEP_LOOP=python``."""
        if schedule is None:
            return None
        if self._observers:
            self.step_loop_note = "an added observer sees every step"
            return None
        if any(not u.fmi_version.startswith("2") for u in self.order):
            self.step_loop_note = "an FMI 3.0 unit: the native loop calls FMI 2.0"
            return None
        fn, why = steploop.load_library()
        if fn is None:
            self.step_loop_note = why
            return None
        w = self.wiring
        ports = []
        for u in self.order:
            p = w.ports[u.name]
            ports.append((p.src if p.n else None, p.factor if p.transform else None, p.offset))
        batch = ledger.batch
        self.step_loop_note = ""
        return steploop.NativeLoop(fn, self.order, ports, schedule.ops(), w.Y, w.U, recorder.rec_idx, recorder.dec,
                                   recorder.n_cols, batch.u_idx if batch is not None else None,
                                   batch.y_idx if batch is not None else None)

    def _run_native(self, native, state: _State, n_steps: int, interrupt: _Interrupt, recorder: Recorder,
                    ledger: BondLedger, progress: Progress | None, pacer: RealTimePacer | None = None,
                    stream: Stream | None = None) -> None:
        """Blocks of steps in C: the schedule's calls, the NaN/Inf guard, the recorder's rows and
        the bond ledger's capture, per block one ctypes call.  In real time a block ends at every
        deadline and the pacer waits after it."""
        exp = self.exp
        h, dec = exp.step, recorder.dec
        batch = ledger.batch
        block = pacer.every if pacer is not None else BLOCK
        k = 0
        while k < n_steps:
            if interrupt.flag:
                raise interrupt.exception()
            n = min(n_steps - k, BLOCK if batch is None else batch.size - batch.j)
            if pacer is not None:
                n = min(n, block - k % block)
            rec_t, rec_data = recorder.reserve(n // dec + 1)
            j0 = batch.j if batch is not None else 0
            done, fail, op, status, rows = native.run(
                k, n, exp.start, h, rec_t, rec_data, batch.u_rows[j0:] if batch is not None else None,
                batch.y_rows[j0 + 1:] if batch is not None else None)
            first_row = recorder.n
            recorder.block_complete(rows)
            k += done
            t = exp.start + k * h if k else exp.start
            state.k, state.t = k, t
            for u in self.order:
                u.time = t
            if progress is not None:
                progress.steps_complete(done)
            if batch is not None:  # before a failure is raised: the block's completed steps count
                ledger.block_complete(k - done, done, first_row, rows, dec)
            if fail == steploop.FAIL_CALL:
                u, call = native.failed_op(op)
                raise u.failed_call(call, status, t, h)
            if fail == steploop.FAIL_NONFINITE:
                for u in self.order:
                    u.time = t + h
                check_all_outputs(self.units.values())  # names the unit where it started
                raise UnitFailure("master", t + h, "an output is not finite")
            if stream is not None:
                stream.block_complete(k, t)
            if pacer is not None and (k % block == 0 or k == n_steps):
                pacer.block_complete(k, t)


Master = Execution  # the historical name

MEMORY_FRACTION = 0.5  # of the memory available now that the recorded results may take


def check_memory(rows: int, columns: int, scenario) -> None:
    """Refuse, before the run, results that cannot fit in memory (rows x columns of float64)."""
    need = rows * columns * 8
    try:
        avail = os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):  # not on this system: no estimate
        return
    if need > MEMORY_FRACTION * avail:
        raise InputError(f"the recorded results would take {need / 2**30:.3g} GiB ({rows} rows x {columns} columns "
                         f"of 8 bytes), more than half the {avail / 2**30:.3g} GiB available: record fewer variables "
                         "(record.variables), decimate (record.decimation) or shorten the run",
                         file=str(scenario.path))


def run_scenario(scenario, record=None, decimation=None, progress=None) -> RunResult:
    """Load the system of a scenario, run it and return the result (units always freed)."""
    system = System(scenario)
    execution = Execution(system, record=record, decimation=decimation, progress=progress)
    try:
        return execution.run()
    finally:
        execution.free()


def finite_or_none(x: float) -> float | None:
    return x if math.isfinite(x) else None
