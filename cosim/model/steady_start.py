"""``[experiment] initial_state = "steady"``: the unit parameters of a steady start, and a settle time.

The units compute their own equilibrium (docs/physics/*.md, "Steady start"); what a unit cannot know
from its own parameters is the commanded speed of the shaft it sits on.  This module turns the
option into those parameters, along the bonds of the scenario (docs/architecture.md section 3):

- the source of a ``coils`` bond (the SADE) commands ``f = step_rate * direction`` full steps/s;
  it gets ``initial_state = "steady"`` and ``coil_resistance = R0 (1 + aR (T - Tref))`` of the motor
  (the PI integrator's steady value is R i_ref);
- the motor turns at ``w = (pi/2) f / rotor_teeth`` (paper Eq. 3: the electrical angle advances
  pi/2 per full step, the rotor by 1/Nr of it): ``steady_speed = w``;
- each unit downstream of a ``shaft`` bond receives the speed of the shaft that drives it as its
  ``steady_speed``; a unit with a ``ratio`` parameter (the Harmonic Drive) divides it by the ratio
  for its own downstream shaft.

A parameter is set only on a unit whose FMU declares it: a foreign unit in the chain keeps its own
start.  It runs after the scenario's overrides (load_scenario, apply_overrides), so a changed step rate,
tooth count, ratio or motor temperature is always carried into the derived parameters.

Settle time (``analysis.settle_time`` not given): three time constants of the slowest mode the
start excites, i.e. the response has decayed to exp(-3) = 5 % of its start.  From rest every mode is
excited; the slowest is the array's torsional mode on the series of its clamped-root spring
``k = J (2 pi f1)^2`` and the flexspline ``K`` (the motor's magnetic spring, N^2 Nr Km I, is 20
times stiffer and is left out), ``w = sqrt(k_eff / J)``, ``1/k_eff = 1/k + 1/K``.  In that mode the
array damper ``c = 2 zeta J 2 pi f1`` sees the share ``K/(k + K)`` of the modal displacement and the
flexspline damper ``c_s`` (with the output bearing's viscous term) the share ``k/(k + K)``, so
``tau = 2 J / (c (K/(k+K))^2 + c_s (k/(k+K))^2)`` (61 s for the flight chain; measured from the
decay of the [0:5] Hz line from rest: 65 s).  A steady start puts every spring in equilibrium, so
only the fast hub mode (output body on the flexspline, ``tau = 2 J_o / c_s``) is left to settle.
"""

from __future__ import annotations

import math
from pathlib import Path

from cosim.errors import InputError
from cosim.model.ports import Direction, Kind

INITIAL_STATES = ("rest", "steady")
SETTLE_TIME_CONSTANTS = 3.0  # settle = 3 tau: a start transient down to exp(-3) = 5 %


def _variables(fmu: Path) -> frozenset[str] | None:
    """Names of the variables an FMU declares (None if it cannot be read: the run will say why)."""
    from cosim.fmi.description import read_description

    try:
        return frozenset(v.name for v in read_description(fmu).md.modelVariables)
    except Exception:  # noqa: BLE001 - an unreadable FMU is refused with its reason when the run loads it
        return None


def _set(sc, unit: str, name: str, value, declared: dict) -> None:
    """Set a derived parameter on a unit that declares it; a foreign unit without a steady start
    (e.g. third_party/slip_ring_c) keeps its own start.  ``declared``: unit -> its FMU's variable
    names, read once per :func:`apply_initial_state`."""
    if name in sc.units[unit].parameters:  # set by the scenario or an override: the user's value stays
        return
    if unit not in declared:
        fmu = Path(sc.units[unit].fmu)
        declared[unit] = _variables(fmu) if fmu.is_file() else None
    names = declared[unit]
    if names is None or name in names:
        sc.units[unit].parameters[name] = value
        sc.derived.add((unit, name))


def _need(sc, unit: str, name: str):
    try:
        return sc.units[unit].parameters[name]
    except KeyError:
        raise InputError(f"experiment.initial_state = \"steady\" needs units.{unit}.parameters.{name} "
                         f"(the commanded speed of the chain is derived from it)", file=str(sc.path)) from None


def apply_initial_state(sc) -> None:
    """Write the steady-start parameters into ``sc.units[...].parameters`` (none for a rest start).

    Called after every change of the scenario (overrides, another FMU folder): the parameters an
    earlier call derived are removed first, so they always follow the scenario as it is now."""
    for unit, name in sc.derived:
        sc.units[unit].parameters.pop(name, None)
    sc.derived.clear()
    if getattr(sc.experiment, "initial_state", "rest") != "steady":
        return
    # the chain from the declared ports (cosim.model.ports): coil voltages from the SADE to the
    # motor, shaft motion from each unit to the next
    drives = list(dict.fromkeys((c.src_unit, c.dst_unit) for c in sc.connections
                                if c.kind == Kind.VOLTAGE and c.direction == Direction.FORWARD))
    if not drives:
        raise InputError("experiment.initial_state = \"steady\" needs a coils bond from a SADE to a motor",
                         file=str(sc.path))
    shafts = {c.src_unit: c.dst_unit for c in sc.connections
              if c.kind == Kind.MOTION and c.direction == Direction.FORWARD}
    declared: dict = {}  # unit -> variable names of its FMU
    for sade, motor in drives:
        f = float(_need(sc, sade, "step_rate")) * float(sc.units[sade].parameters.get("direction", 1))
        m = sc.units[motor].parameters
        w = 0.5 * math.pi * f / float(_need(sc, motor, "rotor_teeth"))
        _set(sc, sade, "initial_state", "steady", declared)
        if "resistance" in m:
            t_ref = float(m.get("reference_temperature", 20.0))  # the motor's defaults: 20 degC, copper
            d_t = float(m.get("temperature", t_ref)) - t_ref
            _set(sc, sade, "coil_resistance",
                 float(m["resistance"]) * (1.0 + float(m.get("resistance_tempco", 0.00393)) * d_t), declared)
        _set(sc, motor, "initial_state", "steady", declared)
        _set(sc, motor, "steady_speed", w, declared)
        unit, seen = motor, {motor}
        while unit in shafts and shafts[unit] not in seen:
            if "ratio" in sc.units[unit].parameters and unit != motor:
                w /= float(sc.units[unit].parameters["ratio"])
            unit = shafts[unit]
            seen.add(unit)
            _set(sc, unit, "initial_state", "steady", declared)
            _set(sc, unit, "steady_speed", w, declared)


def derived_settle_time(sc) -> float | None:
    """Settle time (s) from the slowest mode the start excites (module docstring); None if unknown."""
    steady = getattr(sc.experiment, "initial_state", "rest") == "steady"
    taus = []
    gears = [(float(u.parameters["stiffness"]), float(u.parameters["structural_damping"])
              + float(u.parameters.get("output_bearing_viscous", 0.0)))
             for u in sc.units.values() if {"ratio", "stiffness", "structural_damping"} <= u.parameters.keys()]
    for u in sc.units.values():
        p = u.parameters
        if {"inertia", "first_frequency", "damping_ratio"} <= p.keys() and not steady:
            j, zeta = float(p["inertia"]), float(p["damping_ratio"])
            wn = 2.0 * math.pi * float(p["first_frequency"])
            k, c = j * wn * wn, 2.0 * zeta * j * wn
            big_k, c_s = gears[0] if gears else (math.inf, 0.0)
            share = 1.0 if math.isinf(big_k) else big_k / (k + big_k)  # array spring's share
            c_mode = c * share**2 + c_s * (1.0 - share) ** 2
            if c_mode > 0 and j > 0:
                taus.append(2.0 * j / c_mode)
        if {"ratio", "structural_damping", "output_inertia"} <= p.keys():
            j_o = float(p["output_inertia"]) + float(p.get("load_inertia", 0.0))
            c = float(p["structural_damping"]) + float(p.get("output_bearing_viscous", 0.0))
            if c > 0:
                taus.append(2.0 * j_o / c)
    return SETTLE_TIME_CONSTANTS * max(taus) if taus else None
