"""The slave of the SADA composite FMU (``cosim export-fmu``); runs *inside* that FMU.

``cosim.interop.composite`` copies this file into the FMU as ``sada_composite_<hash>.py`` (a
unique, versioned module name: all pythonfmu FMUs of a process share ``sys.modules``,
docs/architecture.md section 8) beside its configuration ``sada_composite_<hash>.json`` and the
scenario's own unit modules.  It imports nothing of ``cosim``: only the standard library,
pythonfmu (bundled in every pythonfmu FMU) and the embedded units.

The step repeats the execution's sequence (``cosim/engine/execution.py``): the same
initialisation (parameters, exit of initialisation in declaration order, feed-through passes
until consistent), and per macro step the algorithm's *schedule* of set / doStep / get
operations (``cosim/engine/algorithms/schedule.py``, handed over in the configuration) with the
same multi-rate and extrapolation rules, the same connection arithmetic and the same time points
``start + k h``.  Values move as Python floats, which is what pythonfmu hands a unit through
fmi2SetReal / fmi2GetReal, so the composite reproduces ``cosim run`` of the same scenario to the
last bit.
"""

from __future__ import annotations

import importlib
import json
import math
from pathlib import Path

from pythonfmu import Boolean, Fmi2Causality, Fmi2Slave, Fmi2Variability, Integer, Real, String
from pythonfmu.default_experiment import DefaultExperiment
from pythonfmu.enums import Fmi2Initial

# operation codes of a schedule (cosim.engine.steploop OP_SET, OP_STEP, OP_GET)
OP_SET, OP_STEP, OP_GET = 0, 1, 2
CASTS = {"Real": float, "Integer": int, "String": str, "Boolean": bool}
VARIABLES = {"Real": Real, "Integer": Integer, "String": String, "Boolean": Boolean}


def config_path(resources: str | Path, module: str = __name__) -> Path:
    """The configuration file beside this module in the FMU's resources."""
    return Path(resources) / f"{module}.json"


def _close(a: float, b: float) -> bool:
    # numpy.allclose(a, b, rtol=1e-12, atol=1e-15) element rule, as the execution's initial exchange
    return a == b or abs(a - b) <= 1e-15 + 1e-12 * abs(b)


class _Embedded:
    """One embedded unit: its instance, gather plan (indices into Y, factor, offset), outputs."""

    __slots__ = ("name", "inst", "in_names", "in_vals", "src", "factor", "offset", "transform", "out_names",
                 "out0", "rate", "ft")


class SADA(Fmi2Slave):
    author = "SADA co-simulation platform (cosim export-fmu)"
    license = "Apache-2.0"

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        cfg = json.loads(config_path(kwargs["resources"]).read_text())
        self.description = cfg["description"]
        exp = cfg["experiment"]
        self.default_experiment = DefaultExperiment(start_time=exp["start"], stop_time=exp["stop"],
                                                    step_size=exp["step"])
        self._h = exp["step"]
        self._t0 = exp["start"]
        self._lin = exp["extrapolation"] == "linear"
        units = {}
        for u in cfg["units"]:
            cls = getattr(importlib.import_module(u["module"]), u["class"])
            e = _Embedded()
            e.name = u["name"]
            e.inst = cls(instance_name=u["name"], resources=kwargs.get("resources"), visible=False)
            e.in_names = [i[0] for i in u["inputs"]]
            e.src = [i[1] for i in u["inputs"]]
            e.factor = [i[2] for i in u["inputs"]]
            e.offset = [i[3] for i in u["inputs"]]
            e.transform = any(f != 1.0 for f in e.factor) or any(o != 0.0 for o in e.offset)
            e.in_vals = [0.0] * len(e.in_names)
            e.out_names = u["outputs"]
            e.out0 = u["out0"]
            e.rate = u["rate"]
            e.ft = u["ft"]
            units[e.name] = e
        self._units = units
        self._list = list(units.values())
        self._topo = [units[n] for n in cfg["topo"]]
        schedule = cfg["schedule"]
        by_index = [units[n] for n in schedule["units"]]
        self._step_ops = [(code, by_index[j]) for code, j in schedule["step"]]
        self._refresh = [by_index[j] for j in schedule["refresh"]]
        self._Y = [0.0] * cfg["n_outputs"]
        self._Y_prev = [0.0] * cfg["n_outputs"]
        self._k = 0
        self._started = False
        self._out_idx = cfg["load_outputs"]
        # the execution's timing-convention values, then the scenario's parameter values (the
        # execution sets both in initialisation mode; the scenario's win)
        for unit, values in cfg["timing"].items():
            for name, value in values.items():
                setattr(units[unit].inst, name, float(value))
        for unit, name, vtype, value, _unit, _desc in cfg["parameters"]:
            setattr(units[unit].inst, name, CASTS[vtype](value))
        for unit, name, vtype, _value, _unit, desc in cfg["parameters"]:
            inst = units[unit].inst
            self.register_variable(VARIABLES[vtype](
                f"{unit}.{name}", causality=Fmi2Causality.parameter, variability=Fmi2Variability.fixed,
                description=desc, getter=(lambda i=inst, n=name: getattr(i, n)),
                setter=(lambda v, i=inst, n=name, c=CASTS[vtype]: setattr(i, n, c(v)))))
        sade = cfg["sade"]
        self._sade = units[sade].inst if sade else None
        if self._sade is not None:
            if not hasattr(self._sade, "motion_command"):
                raise ValueError("this SADE version has no command inputs (step_rate_command, direction_command)")
            self._sade.motion_command = "input"  # the composite's commands drive it through its inputs
        start = cfg["command_start"]
        self.step_rate_command = float(self._sade.step_rate if start[0] is None else start[0]) if sade else 0.0
        self.direction_command = float(self._sade.direction if start[1] is None else start[1]) if sade else 1.0
        if sade:
            for name, _param, _unit, desc in cfg["commands"]:
                self.register_variable(Real(name, causality=Fmi2Causality.input,
                                            variability=Fmi2Variability.continuous, description=desc))
        for i, name in enumerate(cfg["load_names"]):
            self.register_variable(Real(name, causality=Fmi2Causality.output, variability=Fmi2Variability.continuous,
                                        initial=Fmi2Initial.exact, description=cfg["load_descriptions"][i],
                                        getter=(lambda j=self._out_idx[i]: self._Y[j])))

    # --- the execution's sequence (cosim.engine.execution) ---------------------------------
    def setup_experiment(self, start_time, stop_time, tolerance):
        if start_time is not None:
            self._t0 = float(start_time)
        for e in self._list:
            e.inst.setup_experiment(self._t0, stop_time, None)

    def enter_initialization_mode(self):
        for e in self._list:
            e.inst.enter_initialization_mode()

    def exit_initialization_mode(self):
        if self._sade is not None:
            # the start command is the SADE's rate parameter (the steady start and the angle origin use
            # it) and its first command input; later commands go through its inputs only
            self._sade.step_rate = float(self.step_rate_command)
            self._sade.direction = 1 if self.direction_command >= 0.0 else -1
            self._sade.step_rate_command = float(self.step_rate_command)
            self._sade.direction_command = float(self.direction_command)
        for e in self._list:
            e.inst.exit_initialization_mode()
        Y = self._Y
        for e in self._list:
            self._pull(e)
        for _ in range(50):
            before = list(Y)
            for e in self._topo:
                self._gather(e, False)
                self._push(e)
                self._pull(e)
            if all(_close(a, b) for a, b in zip(Y, before, strict=True)):
                break
        else:
            raise ValueError("initial outputs did not become consistent in 50 exchange passes")
        self._Y_prev[:] = Y
        self._started = True

    def _gather(self, e, extrapolate):
        if not e.src:
            return
        Y = self._Y
        v = [Y[s] for s in e.src]
        if extrapolate:
            c = 0.5 * e.rate
            P = self._Y_prev
            v = [x + c * (x - P[s]) for x, s in zip(v, e.src, strict=True)]
        if e.transform:
            v = [x * f + o for x, f, o in zip(v, e.factor, e.offset, strict=True)]
        e.in_vals = v

    @staticmethod
    def _push(e):
        inst = e.inst
        for n, x in zip(e.in_names, e.in_vals, strict=True):
            setattr(inst, n, x)

    def _pull(self, e):
        inst = e.inst
        Y = self._Y
        j = e.out0
        for n in e.out_names:
            Y[j] = float(getattr(inst, n))
            j += 1

    @staticmethod
    def _advance(e, t, h):
        try:
            e.inst.do_step(t, h)
        except Exception as exc:
            raise ValueError(f"unit {e.name!r} at t = {t:.6g} s: {exc}") from None

    def _communicate(self, k_next, units):
        for e in units:
            if e.ft and k_next % e.rate == 0:
                self._gather(e, False)
                self._push(e)
                self._pull(e)

    def _macro_step(self, k):
        """Macro step ``k``: the schedule's step phase (a unit of rate m is set and stepped when
        k % m == 0 and read when (k + 1) % m == 0), then the refresh of the feed-through units."""
        h = self._h
        t = self._t0 + k * h
        lin = self._lin
        snapshot = list(self._Y) if lin else None
        for code, e in self._step_ops:
            m = e.rate
            if code == OP_SET:
                if k % m == 0:
                    self._gather(e, lin)
                    self._push(e)
            elif code == OP_STEP:
                if k % m == 0:
                    self._advance(e, t, m * h)
            elif (k + 1) % m == 0:
                self._pull(e)
        if lin:
            self._Y_prev[:] = snapshot
        self._communicate(k + 1, self._refresh)
        if not math.isfinite(sum(self._Y)):
            for e in self._list:
                for i, n in enumerate(e.out_names):
                    if not math.isfinite(self._Y[e.out0 + i]):
                        raise ValueError(f"unit {e.name!r} output {n!r} is {self._Y[e.out0 + i]} at t = "
                                         f"{t + h:.6g} s")

    def _apply_commands(self):
        """Hand the composite's command inputs to the SADE's own inputs (motion_command = input): the
        SADE integrates the commanded rate into its electrical angle, continuous at the first
        controller sample of the step (fmus_src/sade.py ``_command``; an unchanged command changes nothing)."""
        self._sade.step_rate_command = float(self.step_rate_command)
        self._sade.direction_command = float(self.direction_command)

    def do_step(self, current_time, step_size):
        n = round(step_size / self._h)
        if n < 1 or abs(n * self._h - step_size) > 1e-9 * step_size:
            raise ValueError(f"communication step {step_size} s is not a multiple of the SADA macro step "
                             f"{self._h} s")
        if self._sade is not None:
            self._apply_commands()
        for _ in range(n):
            self._macro_step(self._k)
            self._k += 1
        return True

    # --- state: every embedded unit's full state plus the composite's vectors ------------
    def _get_fmu_state(self):
        return {"units": [e.inst._get_fmu_state() for e in self._list],
                "in": [list(e.in_vals) for e in self._list], "Y": list(self._Y), "Y_prev": list(self._Y_prev),
                "k": self._k,
                "commands": (self.step_rate_command, self.direction_command)}

    def _set_fmu_state(self, state):
        for e, s, v in zip(self._list, state["units"], state["in"], strict=True):
            e.inst._set_fmu_state(dict(s))
            e.in_vals = list(v)
        self._Y[:] = state["Y"]
        self._Y_prev[:] = state["Y_prev"]
        self._k = state["k"]
        self.step_rate_command, self.direction_command = state["commands"]
