"""Units: one interface over FMI 2.0 and FMI 3.0 co-simulation FMUs (through fmpy).

A :class:`Unit` owns one FMU instance for its whole life: extraction into a private
folder (:mod:`cosim.fmi.archive`), instantiation, parameters before initialisation,
initialisation, stepping, state get/set, termination and freeing (idempotent, also after
errors).  The step loop uses a fast path: the value references of the connected inputs and
recorded outputs are preallocated ctypes arrays and their values live in numpy arrays whose
memory ctypes reads and writes directly, so one ``set`` and one ``get`` call per unit and
step move every value, with no Python object built per step.
"""

from __future__ import annotations

import collections
import ctypes
import itertools
import re
import shutil
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from fmpy.model_description import ModelDescription

from cosim.errors import InputError, UnitFailure
from cosim.fmi.archive import check_binary, safe_extract
from cosim.fmi.description import read_description, variable_unit

FMI_OK_MAX = 1  # ok, warning
FMI_ERROR = 3
FMI_FATAL = 4
STATUS_NAMES = {0: "ok", 1: "warning", 2: "discard", 3: "error", 4: "fatal", 5: "pending"}

# Instances that returned fmi2Fatal / fmi3Fatal.  The FMI standard allows no further call on
# them, not even freeInstance, and pythonfmu really breaks: after a Python exception its C++
# wrapper has already released the Python objects of the instance (without clearing its
# pointers), so fmi2Terminate uses freed memory and fmi2FreeInstance releases them a second
# time, which crashes the interpreter (at once or at exit).  Such instances are leaked: their
# fmpy objects (and logger callbacks) stay referenced here and their library stays loaded.
_LEAKED: list = []

# FMU log messages, per unit (componentEnvironment -> deque of (status, text)), kept to name
# the cause of a failure.  pythonfmu FMUs call the logger directly: pythonfmu passes the
# message text as the printf format, so a Python exception text containing "%s" or "%n"
# must never reach vsnprintf.  Other FMUs format printf-style messages, so they go through
# fmpy's native proxy, which formats and then calls the same Python logger (the proxy keeps
# one global target: messages of FMUs instantiated with fmpy's default callbacks arrive
# without a known environment and are printed as fmpy prints them).
_SINKS: dict[int, collections.deque] = {}
_ENV_IDS = itertools.count(1)
_PY_PREFIX = re.compile(r"^Fatal py exception encountered:\s*\[[^\]]*\]\s*\S+\s*")


def _fmi2_log(env, instance_name, status, category, message) -> None:
    try:
        sink = _SINKS.get(env or 0)
        if sink is None:
            if env is None:  # an FMU on fmpy's default callbacks: behave like fmpy's printLogMessage
                label = STATUS_NAMES.get(status, str(status)).upper()
                print(f"[{label}] {message.decode('utf-8', 'replace') if message else ''}")
            return
        if status < 1:
            return
        text = message.decode("utf-8", "replace")[:2000] if message else ""
        sink.append((int(status), text))
    except Exception:  # a logger must never raise into native code
        pass


def _make_fmi2_logger():
    from fmpy.fmi2 import fmi2CallbackLoggerTYPE

    return fmi2CallbackLoggerTYPE(_fmi2_log)


_FMI2_LOGGER = None


@dataclass(frozen=True)
class Variable:
    """What the master needs to know of a model variable."""

    name: str
    vr: int
    type: str  # "Real" (Float64 in FMI 3), "Integer", "Boolean", "String", "Enumeration"
    causality: str
    variability: str
    unit: str | None
    start: object  # typed (float, int, bool, str) or None: cosim.fmi.description.typed_start
    description: str
    min: float | None = None  # the declared FMI min / max (numeric variables), None when not declared
    max: float | None = None

    def out_of_range(self, value) -> str:
        """Why ``value`` is outside the declared [min, max] ('' if inside or none is declared)."""
        if isinstance(value, bool) or not isinstance(value, int | float):
            return ""
        if self.min is not None and value < self.min:
            return f"{value!r} is below its declared min {self.min:g}"
        if self.max is not None and value > self.max:
            return f"{value!r} is above its declared max {self.max:g}"
        return ""


def declared_bound(text) -> float | None:
    """A model description's min or max attribute as a number (None if absent or not a number)."""
    try:
        x = float(text)
    except (TypeError, ValueError):
        return None
    return x if x == x else None


def _float_type(t: str) -> str:
    return "Real" if t in ("Real", "Float64", "Float32") else ("Integer" if t.startswith(("Int", "UInt"))
                                                              else t)


def raw_function(fn, keep_gil: bool = False):
    """The C function behind a ctypes function, as a prototype-free callable returning int.

    ``keep_gil``: call without releasing the GIL (``PYFUNCTYPE``).  A pythonfmu FMU takes the GIL
    again at once to run its Python slave, so releasing it first is pure cost (about 0.35 us per
    call, 6 us per flight step: benchmarks/); other FMUs are called with the GIL released."""
    proto = ctypes.PYFUNCTYPE if keep_gil else ctypes.CFUNCTYPE
    f = proto(ctypes.c_int)(ctypes.cast(fn, ctypes.c_void_p).value)
    f.argtypes = None
    return f


def _remove_folder(folder: Path) -> None:
    shutil.rmtree(folder, ignore_errors=True)


class Unit:
    """One co-simulation FMU instance (FMI 2.0 or 3.0).

    ``extract``: the checked extraction of the archive at :meth:`instantiate` (``Path -> folder``,
    default :func:`cosim.fmi.archive.safe_extract`); a caller that runs many units of the same
    archives may pass a cache (``cosim.doe.worker_env.ExtractionCache``) or set the attribute before
    the unit is instantiated.
    """

    def __init__(self, name: str, fmu: Path, extract: Callable[[Path], Path] | None = None):
        self.name = name
        self.path = Path(fmu)
        self.extract = extract if extract is not None else safe_extract
        # what frees the extraction folder when the unit is freed (a shared extraction counts its users)
        self.release: Callable[[Path], None] = _remove_folder
        self._dir: Path | None = None
        self._fmu = None
        self.python_slave = False  # a pythonfmu FMU (its binary runs a Python slave in this process)
        self._instantiated = False
        self._terminated = False
        self._fatal = False  # an FMI call returned fatal: no further call, not even freeInstance
        self._error = False  # an FMI call returned error: free without terminate
        self.leaked = False  # returned fatal, so deliberately never freed (see _LEAKED)
        self.messages: collections.deque = collections.deque(maxlen=16)  # (status, text) of the FMU log
        self._env = next(_ENV_IDS)
        desc = read_description(self.path)  # archive checks, hardened XML, schema (cosim.fmi.description)
        self.description = desc
        self.md: ModelDescription = desc.md
        self.fmi_version = self.md.fmiVersion
        if self.md.coSimulation is None:
            raise InputError("FMU has no co-simulation interface", file=str(self.path))
        self.can_get_set_state = bool(getattr(self.md.coSimulation, "canGetAndSetFMUstate", False))
        self.variables: dict[str, Variable] = {}
        for v in self.md.modelVariables:
            self.variables[v.name] = Variable(
                v.name, v.valueReference, _float_type(v.type), v.causality, v.variability,
                variable_unit(v),
                desc.starts.get(v.name), v.description or "",
                declared_bound(getattr(v, "min", None)), declared_bound(getattr(v, "max", None)),
            )
        self.guid = getattr(self.md, "guid", None) or getattr(self.md, "instantiationToken", None)
        if not self.guid:
            raise InputError("modelDescription.xml has no guid / instantiationToken", file=str(self.path))
        check_binary(self.path, self.fmi_version, self.md.coSimulation.modelIdentifier, list(desc.entries))
        self.dependencies = self._read_dependencies()
        self.time = 0.0

    # --- model description -----------------------------------------------------------
    def _read_dependencies(self) -> dict[str, tuple[str, ...] | None]:
        """Output name -> names of the inputs it depends on directly (None: unknown = all)."""
        deps: dict[str, tuple[str, ...] | None] = {}
        for out in self.md.outputs:
            if out.dependencies is None:
                deps[out.variable.name] = None
            else:
                deps[out.variable.name] = tuple(d.name for d in out.dependencies
                                                if d.causality == "input")
        return deps

    def var(self, name: str) -> Variable:
        try:
            return self.variables[name]
        except KeyError:
            import difflib

            close = difflib.get_close_matches(name, self.variables, n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            raise InputError(f"unit {self.name!r} has no variable {name!r}{hint}") from None

    # --- life cycle -------------------------------------------------------------------
    def instantiate(self) -> None:
        from fmpy.fmi2 import FMU2Slave
        from fmpy.fmi3 import FMU3Slave

        global _FMI2_LOGGER

        self._dir = self.extract(self.path)
        ident = self.md.coSimulation.modelIdentifier
        # pythonfmu passes even its error messages to the logger only with loggingOn
        pythonfmu = "pythonfmu" in (self.md.generationTool or "").lower()
        self.python_slave = pythonfmu
        logging_on = pythonfmu
        _SINKS[self._env] = self.messages
        try:
            if self.fmi_version.startswith("3"):
                self._fmu = FMU3Slave(guid=self.guid, unzipDirectory=str(self._dir),
                                      modelIdentifier=ident, instanceName=self.name)
                sink = self.messages

                def log3(env, status, category, message):
                    try:
                        if status >= 1:
                            sink.append((int(status), message.decode("utf-8", "replace")[:2000] if message else ""))
                    except Exception:
                        pass

                self._fmu.instantiate(loggingOn=logging_on, logMessage=log3)
            else:
                from fmpy.fmi2 import defaultCallbacks, fmi2CallbackFunctions

                if _FMI2_LOGGER is None:
                    _FMI2_LOGGER = _make_fmi2_logger()
                cb = fmi2CallbackFunctions()
                cb.logger = _FMI2_LOGGER
                cb.allocateMemory = defaultCallbacks.allocateMemory
                cb.freeMemory = defaultCallbacks.freeMemory
                cb.componentEnvironment = self._env
                if not pythonfmu:
                    from fmpy.logging import addLoggerProxy

                    addLoggerProxy(ctypes.byref(cb))
                self._callbacks = cb  # the FMU keeps a pointer to it
                self._fmu = FMU2Slave(guid=self.guid, unzipDirectory=str(self._dir),
                                      modelIdentifier=ident, instanceName=self.name)
                self._fmu.instantiate(callbacks=cb, loggingOn=logging_on)
        except Exception as exc:
            detail = self.fmu_message()
            self.free()
            msg = f"unit {self.name!r}: cannot instantiate (modelIdentifier {ident!r}, guid {self.guid}): " \
                  f"{_one_line(exc)}" + (f": {detail}" if detail else "")
            raise InputError(msg, file=str(self.path)) from None
        self._instantiated = True

    def enter_initialization(self, start_time: float, stop_time: float | None) -> None:
        self.time = start_time
        self._call("enter initialisation", lambda: self._enter_init(start_time, stop_time))

    def _enter_init(self, t0: float, t1: float | None) -> None:
        if self.fmi_version.startswith("3"):
            self._fmu.enterInitializationMode(startTime=t0, stopTime=t1)
        else:
            self._fmu.setupExperiment(startTime=t0, stopTime=t1)
            self._fmu.enterInitializationMode()

    def exit_initialization(self) -> None:
        self._call("exit initialisation", self._fmu.exitInitializationMode)

    def set_value(self, name: str, value) -> None:
        """Set one variable by name with its declared type (slow path: parameters, starts)."""
        v = self.var(name)
        f = self._fmu
        try:
            if v.type == "Real":
                value = float(value)
                (f.setFloat64 if self.fmi_version.startswith("3") else f.setReal)([v.vr], [value])
            elif v.type in ("Integer", "Enumeration"):
                if isinstance(value, float) and not value.is_integer():
                    raise InputError(f"unit {self.name!r}: {name!r} is an Integer, got {value}")
                (f.setInt32 if self.fmi_version.startswith("3") else f.setInteger)([v.vr], [int(value)])
            elif v.type == "Boolean":
                f.setBoolean([v.vr], [bool(value)])
            elif v.type == "String":
                f.setString([v.vr], [str(value)])
            else:
                raise InputError(f"unit {self.name!r}: cannot set {name!r} of type {v.type}")
        except (TypeError, ValueError, OverflowError) as exc:
            raise InputError(f"unit {self.name!r}: bad value {value!r} for {name!r}: {_one_line(exc)}") from None
        except InputError:
            raise
        except Exception as exc:
            self._note_status(getattr(exc, "status", FMI_ERROR))
            detail = self.fmu_message()
            raise UnitFailure(self.name, self.time, f"setting {name!r} = {value!r} failed: {_one_line(exc)}"
                              + (f": {detail}" if detail else ""), name) from None

    def get_value(self, name: str):
        v = self.var(name)
        f = self._fmu
        v3 = self.fmi_version.startswith("3")

        def get():
            if v.type == "Real":
                return (f.getFloat64 if v3 else f.getReal)([v.vr])[0]
            if v.type in ("Integer", "Enumeration"):
                return (f.getInt32 if v3 else f.getInteger)([v.vr])[0]
            if v.type == "Boolean":
                return f.getBoolean([v.vr])[0]
            return f.getString([v.vr])[0]

        return self._call(f"getting {name!r}", get, name)

    # --- fast path ----------------------------------------------------------------------
    def bind(self, inputs: list[str], outputs: list[str], rollback: bool = False,
             out_vals: np.ndarray | None = None, in_vals: np.ndarray | None = None) -> None:
        """Preallocate the fast-path arrays for these Real inputs and outputs.

        ``rollback``: the algorithm may restore an earlier state, so doStep must not be told
        ``noSetFMUStatePriorToCurrentPoint``.  ``out_vals``: caller-owned contiguous float64
        array of length ``len(outputs)`` that receives the outputs.
        """
        final = 0 if rollback else 1
        self._final = final
        for n in inputs + outputs:
            if self.var(n).type != "Real":
                raise InputError(f"unit {self.name!r}: {n!r} is {self.var(n).type}; only Real "
                                 "variables can be connected in the fast path")
        self.input_names = list(inputs)
        self.output_names = list(outputs)
        self.n_in = len(inputs)
        self.n_out = len(outputs)
        self._in_vr = (ctypes.c_uint32 * max(self.n_in, 1))(*[self.var(n).vr for n in inputs])
        self._out_vr = (ctypes.c_uint32 * max(self.n_out, 1))(*[self.var(n).vr for n in outputs])
        self.in_vals = in_vals if in_vals is not None and self.n_in else np.zeros(max(self.n_in, 1))
        # out_vals may be a view into the master's global output vector (contiguous slice)
        self.out_vals = out_vals if out_vals is not None else np.zeros(max(self.n_out, 1))
        dp = ctypes.POINTER(ctypes.c_double)
        self._in_ptr = self.in_vals.ctypes.data_as(dp)
        self._out_ptr = self.out_vals.ctypes.data_as(dp)
        dll = self._fmu.dll
        comp = self._fmu.component
        if self.fmi_version.startswith("3"):
            set_f, get_f, step_f = dll.fmi3SetFloat64, dll.fmi3GetFloat64, dll.fmi3DoStep
            n_in, n_out = self.n_in, self.n_out
            in_vr, out_vr, in_ptr, out_ptr = self._in_vr, self._out_vr, self._in_ptr, self._out_ptr
            flags = [ctypes.c_bool() for _ in range(3)]
            last = ctypes.c_double()
            refs = [ctypes.byref(x) for x in flags] + [ctypes.byref(last)]
            self._push = (lambda: set_f(comp, in_vr, n_in, in_ptr, n_in)) if n_in else (lambda: 0)
            self._pull = (lambda: get_f(comp, out_vr, n_out, out_ptr, n_out)) if n_out else (lambda: 0)
            self._step = lambda t, h: step_f(comp, t, h, final, *refs)
        else:
            # Raw function pointers without argtypes, called with ready-made ctypes arguments:
            # ctypes then converts nothing, which saves 2-3 us per call (benchmarks/).
            vp, sz, dbl = ctypes.c_void_p, ctypes.c_size_t, ctypes.c_double
            keep = self.python_slave
            set_f = raw_function(dll.fmi2SetReal, keep)
            get_f = raw_function(dll.fmi2GetReal, keep)
            step_f = raw_function(dll.fmi2DoStep, keep)
            c = vp(comp)
            in_args = (c, ctypes.cast(self._in_vr, vp), sz(self.n_in), ctypes.cast(self._in_ptr, vp))
            out_args = (c, ctypes.cast(self._out_vr, vp), sz(self.n_out), ctypes.cast(self._out_ptr, vp))
            fin = ctypes.c_int(final)
            self._push = (lambda: set_f(*in_args)) if self.n_in else (lambda: 0)
            self._pull = (lambda: get_f(*out_args)) if self.n_out else (lambda: 0)
            self._step = lambda t, h: step_f(c, dbl(t), dbl(h), fin)

    def push(self) -> None:
        """Send ``in_vals`` to the FMU's bound inputs (one set call)."""
        status = self._push()
        if status > FMI_OK_MAX:
            raise self._failed(status, f"setting inputs ({', '.join(self.input_names)})", self.time)

    def pull(self) -> np.ndarray:
        """Read the bound outputs into ``out_vals`` (one get call).

        The master checks the whole output vector for NaN/Inf once per step and calls
        :meth:`check_outputs` to name the culprit."""
        status = self._pull()
        if status > FMI_OK_MAX:
            raise self._failed(status, "getting outputs", self.time)
        return self.out_vals

    def check_outputs(self) -> None:
        """Raise :class:`UnitFailure` naming the first NaN/Inf output."""
        vals = self.out_vals[: self.n_out]
        bad = np.flatnonzero(~np.isfinite(vals))
        if len(bad):
            i = int(bad[0])
            raise UnitFailure(self.name, self.time, f"output is {vals[i]}", self.output_names[i])

    def step(self, t: float, h: float) -> None:
        status = self._step(t, h)
        if status > FMI_OK_MAX:
            raise self._failed(status, f"doStep from t = {t:.6g} s, h = {h:.3g} s", t)
        self.time = t + h

    def raw_fmi2(self) -> dict:
        """Addresses for a native step loop (cosim.engine.steploop) of this bound FMI 2.0 unit: the
        component, fmi2SetReal / fmi2DoStep / fmi2GetReal, the value-reference arrays, and the
        ``noSetFMUStatePriorToCurrentPoint`` flag of its doStep calls."""
        if not self.fmi_version.startswith("2"):
            raise ValueError(f"unit {self.name!r} is FMI {self.fmi_version}: the native loop calls FMI 2.0")
        dll = self._fmu.dll

        def addr(f) -> int:
            return ctypes.cast(f, ctypes.c_void_p).value

        return {"component": ctypes.c_void_p(self._fmu.component).value, "set": addr(dll.fmi2SetReal),
                "doStep": addr(dll.fmi2DoStep), "get": addr(dll.fmi2GetReal),
                "in_vr": ctypes.addressof(self._in_vr), "out_vr": ctypes.addressof(self._out_vr),
                "final": self._final}

    def fast_calls(self):
        """``(set, doStep, get)``: the raw bound calls, each returning the FMI status.

        For the master's single-rate loops, which call them directly (one Python frame less per
        call than :meth:`push`, :meth:`step`, :meth:`pull`) and hand a status above
        ``FMI_OK_MAX`` to :meth:`failed_call`; the caller keeps :attr:`time` up to date."""
        return self._push, self._step, self._pull

    def failed_call(self, call: str, status: int, t: float, h: float) -> UnitFailure:
        """The error of a :meth:`fast_calls` call (``call``: 'set', 'doStep' or 'get') that
        returned ``status`` in the step from ``t`` of size ``h``: the same as the slow path's."""
        if call == "set":
            return self._failed(status, f"setting inputs ({', '.join(self.input_names)})", t)
        if call == "doStep":
            return self._failed(status, f"doStep from t = {t:.6g} s, h = {h:.3g} s", t)
        return self._failed(status, "getting outputs", t + h)

    # --- state --------------------------------------------------------------------------
    def get_state(self):
        if not self.can_get_set_state:
            raise UnitFailure(self.name, self.time, "cannot roll back: the FMU does not declare "
                              "canGetAndSetFMUstate")
        f = self._fmu
        get = f.getFMUState if self.fmi_version.startswith("3") else f.getFMUstate
        return self._call("getting the FMU state", get), self.time

    def set_state(self, state) -> None:
        f = self._fmu
        put = f.setFMUState if self.fmi_version.startswith("3") else f.setFMUstate
        self._call("restoring the FMU state", lambda: put(state[0]))
        self.time = state[1]

    def free_state(self, state) -> None:
        f = self._fmu
        if f is None or self._fatal:
            return
        try:
            (f.freeFMUState if self.fmi_version.startswith("3") else f.freeFMUstate)(state[0])
        except Exception:  # freeing a state must never mask the original error
            pass

    def _call(self, what: str, fn, variable: str | None = None):
        """Call into the FMU; any failure is a UnitFailure naming the unit and the time."""
        try:
            return fn()
        except (UnitFailure, InputError):
            raise
        except Exception as exc:
            self._note_status(getattr(exc, "status", FMI_ERROR))
            detail = self.fmu_message()
            raise UnitFailure(self.name, self.time, f"{what} failed: {_one_line(exc)}"
                              + (f": {detail}" if detail else ""), variable) from None

    def _note_status(self, status) -> None:
        try:
            status = int(status)
        except (TypeError, ValueError):
            status = FMI_ERROR
        if status >= FMI_FATAL:
            self._fatal = True
        elif status == FMI_ERROR:
            self._error = True

    def _failed(self, status: int, what: str, t: float, variable: str | None = None) -> UnitFailure:
        self._note_status(status)
        kind = STATUS_NAMES.get(status, str(status))
        detail = self.fmu_message()
        return UnitFailure(self.name, t, f"{what} returned {kind}" + (f": {detail}" if detail else ""), variable)

    def fmu_message(self) -> str:
        """The FMU's last log message of warning level or worse, on one line ('' if none).

        Of the messages at the worst level, the last one that says something; pythonfmu follows a
        model's own error message ("Sade: mode 'bogus' is not valid; ...") with a fatal
        "Fatal py exception encountered: ... unknown error", which says nothing: then the model's
        own words of the level below are given."""
        said = [(s, " ".join(_PY_PREFIX.sub("", t.strip()).split())) for s, t in self.messages]
        said = [(s, t) for s, t in said if t and t.lower() != "unknown error"]
        if not said:
            return ""
        worst = max(s for s, _ in said)
        text = next(t for s, t in reversed(said) if s == worst)
        return text[:300] + ("..." if len(text) > 300 else "")

    def terminate(self) -> None:
        if self._fmu is not None and self._instantiated and not self._terminated:
            self._terminated = True
            if self._fatal or self._error:  # FMI: after error only freeInstance, after fatal nothing
                return
            try:
                self._fmu.terminate()
            except Exception:
                pass

    def free(self) -> None:
        """Terminate (if needed) and free the instance; remove the extraction folder.

        Idempotent.  After a fatal status the instance is not freed but leaked (see _LEAKED)."""
        if self._fmu is not None:
            if self._fatal:
                _LEAKED.append(self._fmu)
                self.leaked = True
            else:
                self.terminate()
                try:
                    if self._instantiated:
                        self._fmu.freeInstance()
                except Exception:
                    pass
            self._fmu = None
            self._instantiated = False
        _SINKS.pop(self._env, None)
        if self._dir is not None:
            self.release(self._dir)
            self._dir = None

    def __del__(self):
        try:
            self.free()
        except Exception:
            pass


def check_all_outputs(units) -> None:
    """Raise :class:`UnitFailure` naming a NaN/Inf output of ``units`` (bound units).

    A non-finite value spreads within one step through direct feed-through to the units
    downstream, so the unit named is one whose own inputs were still finite: where it started."""
    bad = [u for u in units if u.n_out and not np.all(np.isfinite(u.out_vals[: u.n_out]))]
    if not bad:
        return
    origin = [u for u in bad if np.all(np.isfinite(u.in_vals[: u.n_in]))]
    (origin or bad)[0].check_outputs()


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    return text or type(exc).__name__
