"""Motorization analysis of the SADA per ECSS-E-ST-33-01C (6 March 2009), clause 4.7.5.3.

Source (read in the standard's text, clause 4.7.5.3.1 "Motorization factors", Table 4-2):

- b. the components of resistance, in worst-case in-orbit conditions, are multiplied by the
  minimum uncertainty factors of Table 4-2 (``FACTORS`` below):

  ======================== ====== =========== ========
  component of resistance  symbol theoretical measured
  ======================== ====== =========== ========
  inertia                  I      1.1         1.1
  spring                   S      1.2         1.2
  motor magnetic losses    HM     1.5         1.2
  friction                 FR     3           1.5
  hysteresis               HY     3           1.5
  others (harness)         HA     3           1.5
  adhesion                 HD     3           3
  ======================== ====== =========== ========

  (the "measured" column applies only where the worst-case resistive components were measured
  by a procedure the customer approved);
- d. the minimum actuation torque is::

      T_min = 2 x (1.1 I + 1.2 S + 1.5 HM + 3 FR + 3 HY + 3 HA + 3 HD) + 1.25 T_D + T_L

  with the Table 4-2 factors inside the bracket (theoretical column shown), ``I`` the inertial
  torque of a mechanism in an accelerated frame (e.g. a spinning spacecraft), ``T_D`` the inertial
  resistance torque of the worst-case acceleration function specified at mechanism level and
  ``T_L`` the deliverable output torque;
- 4.7.5.3.2 b/c: the actuation torque ``T`` supplied by an electronically controlled device is
  taken in worst-case conditions (voltage, current, frequency) and shall satisfy ``T >= T_min``;
  f.: kinetic energy of moving parts is not counted as motorization.

What this module computes from a scenario (every torque reflected to the motor shaft through the
Harmonic Drive ratio N, so output-side torques count 1/N):

- **available torque** ``T``: the minimum motor torque of the drive law, with the docs/architecture.md
  saturation law ``i_eff = i_sat tanh(i / i_sat)``::

      T = Km_min * i_sat * tanh(I_min / i_sat) - Td_max

  ``Km_min = Km0 (1 + aK (T_w - T_ref)) (1 - k s_Km)`` at the worst winding temperature ``T_w``
  of the analysed range, ``I_min`` the commanded peak current (minus a current tolerance),
  limited by the supply headroom at speed ``(Vs - Km w_m) / |R_hot + j Nr w_m L|`` (voltage mode:
  the peak voltage), and ``Td_max = Td (1 + k s_Td)`` the detent torque amplitude, which can act
  against the motor at the worst rotor angle.  The holding torque of one energised phase is the
  smallest torque vector of the micro-step sequence (tanh is concave), so it bounds every
  micro-step position.  ``s_X`` are the datasheet 1-sigma relative spreads, ``k`` = ``k_sigma``.
- **resistive torques** at the operating speed ``w_m = step_rate * pi / (2 Nr)`` (output
  ``w_o = w_m / N``), each raised by ``(1 + k s)`` where a spread is known:

  - HM (motor magnetic losses): hysteresis drag ``Tmh`` + damping ``bm w_m``;
  - FR (friction): wave-generator bearing ``Tc_in + c_in w_m``, tooth mesh breakaway
    ``max(static, Coulomb) + c_mesh w_m``, bearing ripple amplitude, output bearing
    ``(Tc_out + c_out w_o) / N``, slip-ring brushes ``(Tc_sr + c_sr w_o) / N``;
  - HY (hysteresis): Harmonic Drive compliance hysteresis half-width ``T_hyst / N``;
  - S, HA, HD, I: spring, harness, adhesion, accelerated-frame torques given in the settings
    (at the output, N.m; none in the SEPTA24 model: default 0);
- ``T_D = J_m * alpha_m`` with ``J_m = Jr + (J_out + J_load + J_array) / N^2`` and the worst-case
  acceleration ``alpha_m`` (settings ``acceleration``, rad/s^2 at the motor; default: the
  commanded speed reached within one full-step period, ``alpha_m = w_m * step_rate``);
- ``T_L``: deliverable output torque of the settings (at the output) plus a fixed load torque set
  on an unconnected motor shaft (the motor-alone scenarios).

Reported per run: ``T``, ``T_min``, the motorization factor
``MoF = (T - 1.25 T_D - T_L) / sum(k_i C_i)`` (the standard requires ``MoF >= 2``) and the
torque margin ``T / T_min - 1`` (>= 0 passes), with every component, nominal and factored.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from cosim.errors import InputError

# The former private helper, still imported by cosim/doe/core.py (being restructured): to be ported
# there to cosim.fmi.description.typed_start, then this alias goes.

# ECSS-E-ST-33-01C Table 4-2 (minimum uncertainty factors of the components of resistance).
FACTORS = {
    "theoretical": {"I": 1.1, "S": 1.2, "HM": 1.5, "FR": 3.0, "HY": 3.0, "HA": 3.0, "HD": 3.0},
    "measured": {"I": 1.1, "S": 1.2, "HM": 1.2, "FR": 1.5, "HY": 1.5, "HA": 1.5, "HD": 3.0},
}
COMPONENT_NAMES = {"I": "inertia (accelerated frame)", "S": "spring", "HM": "motor magnetic losses",
                   "FR": "friction", "HY": "hysteresis", "HA": "others (harness)", "HD": "adhesion"}
MOTORIZATION_FACTOR = 2.0  # clause 4.7.5.3.1 d: the bracket is doubled
TD_FACTOR = 1.25  # factor on the inertial resistance torque T_D

SETTINGS_KEYS = {"enabled", "factors", "k_sigma", "temperatures", "acceleration", "current_tolerance",
                 "spring_torque", "harness_torque", "adhesion_torque", "inertial_torque", "output_torque"}

# Roles (cosim.model.roles) of the units the analysis reads its parameters from.
ANALYSED_ROLES = ("sade", "motor", "hd", "slip_ring", "solar_array")


@dataclass
class MotorizationSettings:
    factors: str = "theoretical"
    k_sigma: float = 3.0
    temperatures: list[float] | None = None  # winding temperatures (degC); None: the motor's
    acceleration: float | None = None  # rad/s^2 at the motor; None: w_m * step_rate
    current_tolerance: float = 0.0  # relative, on the peak current / voltage
    spring_torque: float = 0.0  # N.m at the output
    harness_torque: float = 0.0
    adhesion_torque: float = 0.0
    inertial_torque: float = 0.0
    output_torque: float = 0.0  # T_L, N.m at the output

    @classmethod
    def from_dict(cls, d: dict | None, where: str = "[motorization]") -> MotorizationSettings:
        d = dict(d or {})
        d.pop("enabled", None)
        for k in d:
            if k not in SETTINGS_KEYS:
                raise InputError(f"{where}: unknown key {k!r} (allowed: {', '.join(sorted(SETTINGS_KEYS))})")
        s = cls()
        for k, v in d.items():
            if k == "factors":
                if v not in FACTORS:
                    raise InputError(f"{where}: factors must be one of {', '.join(FACTORS)}, got {v!r}")
                s.factors = v
            elif k == "temperatures":
                if not isinstance(v, list) or not v or not all(isinstance(x, int | float) for x in v):
                    raise InputError(f"{where}: temperatures must be a list of numbers (degC)")
                s.temperatures = [float(x) for x in v]
            else:
                if isinstance(v, bool) or not isinstance(v, int | float):
                    raise InputError(f"{where}: {k} must be a number, got {v!r}")
                setattr(s, k, float(v))
        if s.k_sigma < 0:
            raise InputError(f"{where}: k_sigma must not be negative")
        return s


@dataclass
class Component:
    kind: str  # I, S, HM, FR, HY, HA, HD
    name: str
    torque: float  # worst-case value at the motor shaft (N.m), before the ECSS factor
    source: str = ""


@dataclass
class MotorizationResult:
    available_torque: float
    required_torque: float
    motorization_factor: float
    torque_margin: float
    passed: bool
    components: list[Component] = field(default_factory=list)
    details: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        return {
            "standard": "ECSS-E-ST-33-01C clause 4.7.5.3 (Table 4-2 factors)",
            "available_torque_Nm": self.available_torque,
            "required_torque_Nm": self.required_torque,
            "motorization_factor": self.motorization_factor,
            "required_motorization_factor": MOTORIZATION_FACTOR,
            "torque_margin": self.torque_margin,
            "pass": self.passed,
            "components": [{"kind": c.kind, "name": c.name, "torque_Nm": c.torque, "source": c.source}
                           for c in self.components],
            **self.details,
        }


def required_torque(components: list[Component], t_d: float = 0.0, t_l: float = 0.0,
                    factors: str = "theoretical") -> tuple[float, float, dict[str, float]]:
    """ECSS T_min = 2 sum(k_i C_i) + 1.25 T_D + T_L.  Returns (T_min, sum k_i C_i, factored per kind)."""
    k = FACTORS[factors]
    per_kind: dict[str, float] = {}
    for c in components:
        per_kind[c.kind] = per_kind.get(c.kind, 0.0) + k[c.kind] * c.torque
    factored = sum(per_kind.values())
    return MOTORIZATION_FACTOR * factored + TD_FACTOR * t_d + t_l, factored, per_kind


def evaluate(available: float, components: list[Component], t_d: float = 0.0, t_l: float = 0.0,
             factors: str = "theoretical", details: dict | None = None) -> MotorizationResult:
    """Motorization factor and torque margin of an available torque against resistive components."""
    t_min, factored, per_kind = required_torque(components, t_d, t_l, factors)
    mof = (available - TD_FACTOR * t_d - t_l) / factored if factored > 0 else math.inf
    margin = available / t_min - 1.0 if t_min > 0 else math.inf
    det = {"factors": factors, "factor_table": FACTORS[factors], "factored_resistive_Nm": factored,
           "factored_by_kind_Nm": per_kind, "inertial_resistance_torque_Nm": t_d,
           "deliverable_output_torque_Nm": t_l}
    det.update(details or {})
    return MotorizationResult(available, t_min, _finite(mof), _finite(margin), available >= t_min,
                              components, det)


def _finite(x: float) -> float:
    return x if math.isfinite(x) else 1e9


def unit_parameters(scenario) -> dict[str, tuple[str, dict]]:
    """``{unit name: (role, nominal values)}`` for our SADA units: FMU start values + the scenario's values."""
    from cosim.fmi.description import nominal_values, read_description
    from cosim.model.roles import role_of

    out = {}
    for name, spec in scenario.units.items():
        try:
            desc = read_description(spec.fmu)
        except InputError:  # not readable here: the run itself reports it
            continue
        kind = role_of(desc)
        if kind not in ANALYSED_ROLES:
            continue
        out[name] = (kind, nominal_values(spec.parameters, desc))
    return out


def analyze_scenario(scenario, spreads: dict[str, float] | None = None,
                     settings: MotorizationSettings | dict | None = None) -> MotorizationResult | None:
    """Motorization of the drive chain of ``scenario`` (None when it has no motor and drive).

    ``spreads``: ``{"unit.param": relative 1-sigma}`` (the datasheet "spread" comments).
    """
    if not isinstance(settings, MotorizationSettings):
        settings = MotorizationSettings.from_dict(settings)
    spreads = spreads or {}
    units = unit_parameters(scenario)
    by_kind: dict[str, tuple[str, dict]] = {}
    for name, (kind, params) in units.items():
        by_kind.setdefault(kind, (name, params))
    if "motor" not in by_kind or "sade" not in by_kind:
        return None
    connected = {(c.dst_unit, c.dst_var) for c in scenario.connections}
    k = settings.k_sigma

    def up(unit: str, param: str, value: float) -> float:
        """Worst-case high value: value (1 + k s)."""
        return value * (1.0 + k * spreads.get(f"{unit}.{param}", 0.0))

    def down(unit: str, param: str, value: float) -> float:
        return value * max(0.0, 1.0 - k * spreads.get(f"{unit}.{param}", 0.0))

    sname, sade = by_kind["sade"]
    mname, motor = by_kind["motor"]
    hd_name, hd = by_kind.get("hd", (None, None))
    sr_name, sr = by_kind.get("slip_ring", (None, None))
    sa_name, sa = by_kind.get("solar_array", (None, None))

    nr = int(motor.get("rotor_teeth", 50))
    ratio = float(hd.get("ratio", 1.0)) if hd is not None else 1.0
    step_rate = abs(float(sade.get("step_rate", 0.0)))
    w_m = step_rate * math.pi / (2.0 * nr)  # rad/s at the motor
    w_o = w_m / ratio
    t_ref = float(motor.get("reference_temperature", 20.0))
    temps = settings.temperatures or [float(motor.get("temperature", t_ref))]
    km0 = float(motor.get("torque_constant", 0.6))
    a_k = float(motor.get("torque_constant_tempco", 0.0))
    a_r = float(motor.get("resistance_tempco", 0.0))
    km_t = min(km0 * (1.0 + a_k * (t - t_ref)) for t in temps)
    km_min = down(mname, "torque_constant", km_t)
    km_max = up(mname, "torque_constant", max(km0 * (1.0 + a_k * (t - t_ref)) for t in temps))
    r_hot = up(mname, "resistance", max(float(motor.get("resistance", 30.0)) * (1.0 + a_r * (t - t_ref))
                                       for t in temps))
    ind = up(mname, "inductance", float(motor.get("inductance", 0.02)))
    z = math.hypot(r_hot, nr * w_m * ind)
    vs = float(sade.get("supply_voltage", 28.0))
    mode = str(sade.get("mode", "microstep"))
    tol = settings.current_tolerance
    if mode == "fullstep_voltage":
        v = min(vs, float(sade.get("peak_voltage", 8.0))) * (1.0 - tol)
        i_min = max(0.0, (v - km_max * w_m) / z)
        current_note = "peak_voltage / |Z|"
    else:
        i_cmd = float(sade.get("peak_current", 0.19)) * (1.0 - tol)
        i_headroom = max(0.0, (vs - km_max * w_m) / z)
        i_min = min(i_cmd, i_headroom)
        current_note = "peak_current" if i_cmd <= i_headroom else "supply headroom at speed"
    i_sat = float(motor.get("saturation_current", 0.0))
    i_eff = i_sat * math.tanh(i_min / i_sat) if i_sat > 0 else i_min
    t_em = km_min * i_eff
    td_max = up(mname, "detent_torque", abs(float(motor.get("detent_torque", 0.0))))
    available = t_em - td_max

    comps: list[Component] = []
    tmh = up(mname, "hysteresis_torque", float(motor.get("hysteresis_torque", 0.0)))
    bm = up(mname, "viscous_damping", float(motor.get("viscous_damping", 0.0)))
    comps.append(Component("HM", "motor hysteresis drag Tmh", tmh, f"{mname}.hysteresis_torque"))
    comps.append(Component("HM", "motor damping bm w_m", bm * w_m, f"{mname}.viscous_damping"))
    if hd is not None:
        def p(name, default=0.0):
            return float(hd.get(name, default))
        comps.append(Component("FR", "wave-generator bearing",
                               up(hd_name, "input_bearing_coulomb", p("input_bearing_coulomb"))
                               + up(hd_name, "input_bearing_viscous", p("input_bearing_viscous")) * w_m,
                               f"{hd_name}.input_bearing_*"))
        mesh = max(up(hd_name, "mesh_static", p("mesh_static")), up(hd_name, "mesh_coulomb", p("mesh_coulomb")))
        comps.append(Component("FR", "tooth mesh (breakaway)",
                               mesh + up(hd_name, "mesh_viscous", p("mesh_viscous")) * w_m, f"{hd_name}.mesh_*"))
        if p("bearing_ripple"):
            comps.append(Component("FR", "bearing ripple amplitude",
                                   up(hd_name, "bearing_ripple", abs(p("bearing_ripple"))),
                                   f"{hd_name}.bearing_ripple"))
        comps.append(Component("FR", "output bearing (at the motor)",
                               (up(hd_name, "output_bearing_coulomb", p("output_bearing_coulomb"))
                                + up(hd_name, "output_bearing_viscous", p("output_bearing_viscous")) * w_o) / ratio,
                               f"{hd_name}.output_bearing_*"))
        if p("stiffness_hysteresis"):
            comps.append(Component("HY", "Harmonic Drive compliance hysteresis (at the motor)",
                                   up(hd_name, "stiffness_hysteresis", p("stiffness_hysteresis")) / ratio,
                                   f"{hd_name}.stiffness_hysteresis"))
    if sr is not None:
        comps.append(Component("FR", "slip-ring brushes (at the motor)",
                               (up(sr_name, "coulomb", float(sr.get("coulomb", 0.0)))
                                + up(sr_name, "viscous", float(sr.get("viscous", 0.0))) * w_o) / ratio,
                               f"{sr_name}.coulomb, viscous"))
    for kind, attr, label in (("S", "spring_torque", "spring"), ("HA", "harness_torque", "harness"),
                              ("HD", "adhesion_torque", "adhesion"), ("I", "inertial_torque",
                                                                      "accelerated-frame inertia")):
        val = getattr(settings, attr)
        if val:
            comps.append(Component(kind, f"{label} (settings, at the motor)", val / ratio, f"[motorization] {attr}"))

    j_m = float(motor.get("rotor_inertia", 0.0))
    if hd is not None:
        j_m += (float(hd.get("output_inertia", 0.0)) + float(hd.get("load_inertia", 0.0))) / ratio ** 2
    if sa is not None:
        j_m += float(sa.get("inertia", 0.0)) / ratio ** 2
    alpha = settings.acceleration if settings.acceleration is not None else w_m * step_rate
    t_d = j_m * alpha
    t_l = settings.output_torque / ratio
    if (mname, "shaft_out_tau") not in connected:
        t_l += abs(float(motor.get("shaft_out_tau", 0.0)))
    details = {
        "motor_speed_rad_s": w_m, "ratio": ratio, "temperatures_degC": temps, "k_sigma": k,
        "torque_constant_min": km_min, "current_min_A": i_min, "current_limited_by": current_note,
        "effective_current_A": i_eff, "electromagnetic_torque_min_Nm": t_em, "detent_torque_max_Nm": td_max,
        "reflected_inertia_kgm2": j_m, "acceleration_rad_s2": alpha,
    }
    return evaluate(available, comps, t_d, t_l, settings.factors, details)
