"""Hardware emulator of the SADM breadboard: test records from "hardware the project has never seen".

A monolithic model of the breadboard (SADE drive electronics -> 2-phase hybrid stepper -> Harmonic
Drive 1:160 with compliant flexspline and output body + rigid dummy inertia -> slip ring), written
independently of the FMUs (it imports none of ``fmus_src``, pythonfmu, fmpy or ``cosim.engine.master``;
only the dataclasses :class:`TestPoint` and :class:`Facility` and the record writer come from
``record_io``, which imports nothing of the co-simulation stack).  It is the same physical system
as the FMU model (paper Eq. 1-3, Taghirad & Belanger's Harmonic Drive) with different modelling choices wherever the
datasheet leaves room (:class:`ModellingChoices`).  Records go through a facility (mount, tones,
anti-alias filter, sampling, sensor noise) and are written in the measured format with the same
sidecar as :func:`cosim.testbench.make_record`, which says nothing of the effects or choices.

Nominal hardware: ``scenarios/params/septa24_nominal.toml`` (sections sade, motor,
harmonic_drive, slip_ring); keys the file does not have: ``sade.dac_full_scale`` = 1 A,
``slip_ring.noise_bandwidth`` = 50 Hz, ``hd.bearing_ripple_order`` = 4.37, every effect 0.
``off_nominal = {"role.param": factor}`` multiplies them (roles sade, motor, hd, slip_ring,
loads), ``hidden = {"role.param": value}`` sets them (the effect names of ``cosim/effects.py``);
an unknown or unmodelled key raises ValueError naming it.

Equations (SI units; ``x = Nr phi_r``, ``N`` ratio)
--------------------------------------------------
SADE (paper Eq. 3), sampled at ``t_s = j / controller_rate_hz``:
``s = theta0/(pi/2) + dir f_s t_s``, ``n = floor(mu s + 1e-9)``, ``theta_q = n pi / (2 mu)``
(``mu = 1`` in the full-step modes); references ``I1 = Ipk cos theta_q + offset_coil1``,
``I2 = (1 + gain_error_coil2) Ipk sin theta_q + offset_coil2`` through the DAC, then the PI;
``fullstep_voltage``: ``v_j = clip(peak_voltage (cos, sin) theta_q, +-Vs)`` open loop.

* DAC, codes c in [-2^(b-1), 2^(b-1)-1], levels ``c LSB``: ``"2^n"``: ``LSB = 2 FS / 2^b``;
  ``"2^n-1"``: ``LSB = 2 FS / (2^b - 1)`` (+-FS spans 2^b - 1 steps).  ``"offset_binary"``:
  ``LSB = 2 FS / (2^b - 1)``, levels ``-FS + c LSB``, c in [0, 2^b - 1]: no zero level, a zero
  reference gives +LSB/2 (a pattern of offsets: lines at f_e, 3 f_e, 5 f_e).
  ``dac_rounding``: ``c = floor(x + 1/2)`` or ``floor(x)`` (truncation: a -LSB/2 offset).
* PI ``"velocity"``: ``v_k = clip(v_(k-1) + kp (e_k - e_(k-1)) + ki T e_k, +-Vs)`` (incremental
  form, backward-Euler integral, the output clamp is the anti-windup); ``"positional"``:
  ``v_k = clip(kp e_k + x_k)``, ``x_(k+1) = x_k + ki T e_k`` unless saturated the same way.

Motor (paper Eq. 1-2): ``L i_j' = v_j - R i_j - Km w_r f_j(x)``,
``T_em = Km (i1e f1(x) + i2e f2(x)) - Td sin(4x + detent_phase)``,
``f1 = -(sin x + sum_K h_K sin(K x + p_K))``, ``f2(x) = f1(x - pi/2)``, ``i_je = i_sat tanh(i_j/i_sat)``,
``R = R0 (1 + aR (T - Tref))``, ``Km = Km0 (1 + aK (T - Tref))``,
``Jr w_r' = T_em - bm w_r - F_r(w_r) - (b_ib + b_m) w_r - T_rip - T_fs g``.

Harmonic Drive: ``theta_k = phi_r/N + A1 sin(phi_r + p1) + A2 sin(2 phi_r + p2)``,
``g = d theta_k / d phi_r``, ``delta = theta_k - phi_o``, ``T_fs = K delta + T_d``,
``T_rip = bearing_ripple sin(order phi_r + phase)`` (WG to housing),
``J_o w_o' = T_fs - F_o(w_o) - (b_ob + b_sr) w_o - n(t)``, ``J_o = output_inertia + dummy``.

Dry friction, rotor ``F_r`` (hysteresis drag Tmh, WG bearing, mesh) and output body ``F_o``
(output bearing, slip-ring brushes), ``Fc`` / ``Fs`` the summed Coulomb / static levels, ``Fs``
above ``Fc`` only for the mesh (``mesh_static``, Stribeck velocity ``v_st``):

* ``tanh``: ``F = Fc tanh(w / v_reg)``;  ``linear_saturated``: ``F = Fc clip(w / v_reg, -1, 1)``;
* ``stribeck_exp``: ``F = (Fc + (Fs - Fc) exp(-|w/v_st|^delta)) tanh(w / v_reg)``, delta = ``stribeck_exponent``;
* ``karnopp``: stick band ``|w| < v_reg`` (velocity at the start of each friction half step): ``F``
  balances the other torques up to ``Fs`` (the body is held at ``w = 0``); outside ``Fc sgn w``.

Flexspline damping ``T_d``: ``viscous``: ``c d(delta)/dt``, ``c = structural_damping``.
``loss_factor``: constant loss factor ``eta = c w_r / K`` (``w_r = sqrt(K/J_o)``, the output-body
resonance): equal to the viscous law at ``w_r`` only; the equivalent viscous coefficient is
``eta K / w`` (more damping below, less above).  Realised causally by generalized Maxwell elements
``f_m' = k_m delta' - w_m f_m`` (2 per decade, ``k_m`` by NNLS so that ``sum k_m w w_m/(w^2+w_m^2)
= eta K`` over 3..1000 Hz: within 3 % at 20 kHz, 40 % at 10 kHz; elements with ``w_m dt > 0.5`` become their
dashpot limit ``k_m/w_m``) in parallel with ``K_par`` chosen so that the dynamic stiffness at
``w_r`` is ``K``: the static stiffness is then 0.83 K (Kramers-Kronig: a constant loss factor
over a band implies that dispersion).  Breadboard: ``eta`` = 0.060 at 26.6 Hz.

Housing torque: ``Tz = -(d/dt)(Jr w_r + J_o w_o)`` = the sum of the reactions (stator,
circular spline ``-T_fs (1 - g)``, bearings, mesh, brushes), evaluated at each state (not a
momentum difference): smooth reactions at the state of ``t_k`` plus the mean of the two friction
half steps around it.  Its integral equals ``-Delta H`` to the quadrature's accuracy (second order;
2.4e-5 of the momentum change over 0.5 s with ``rk4`` at 20 kHz).
Brush noise ``n``: white Gaussian noise (``default_rng(seed)``) through a first-order Butterworth
(bilinear, prewarped) low-pass at ``noise_bandwidth``, scaled to ``noise_rms``, burnt in.

Numerics: fixed step ``dt = 1/rate_hz``; the coil equation solved exactly (exponential) with the
voltage and the back-EMF held over the step; the mechanics (``phi_r, w_r, phi_o, w_o``) without dry
friction by ``rk4``, ``rk2`` (explicit midpoint) or ``semi_implicit_euler`` (symplectic);
the dry friction of each body as backward-Euler velocity corrections ``w = w* - (dt/2) F(w)/J``
before and after it (Strang splitting; closed form, or safeguarded Newton on the monotone
residual): unconditionally stable, no chatter, exact stick for ``karnopp``.  At 20 kHz:
``w dt`` = 0.06 for the rotor's magnetic resonance (~190 Hz at 0.4 A with the detent), 0.008 for
the output body (27 Hz); the electrical pole (R/L = 1500 1/s) is integrated exactly.
The Maxwell forces are linearised inside the step and updated exactly after it.

Facility (:func:`emulate_record`): mount ``y'' + 2 zeta wn y' + wn^2 y = wn^2 u`` on Tz (exact ZOH
discretisation; ``facility.mount_*`` or else the hidden ``loads.mount_*``), tones
``A sin(2 pi f t + phase)`` (``t`` drive time) added at the sensor, Butterworth anti-alias filter
(``anti_alias_order``, cut-off ``facility.anti_alias_hz`` or ``anti_alias_fraction`` fs; causal
``sosfilt`` or ``sosfiltfilt``) at the integration rate, linear interpolation at ``drive_time + i/fs``,
white sensor noise ``facility.noise_rms`` from ``default_rng([seed, facility.seed])``.

Where the emulator differs from the FMU model (defaults first)
--------------------------------------------------------------
=====================  =========================================  ===========================================
item                   FMU model                                   emulator
=====================  =========================================  ===========================================
dry friction           LuGre/Dahl bristles (presliding springs)    ``tanh`` / ``linear_saturated`` /
                       at the WG, output bearing, brushes, Dahl    ``stribeck_exp`` / ``karnopp``, implicit,
                       hysteresis drag                             ``v_reg`` = 1e-3 rad/s
Stribeck (mesh)        Gaussian, exponent 2                        ``stribeck_exp``: exponent 1 (default);
                                                                   ``karnopp``: static level in the band
DAC                    ``LSB = 2 FS/2^n``, round                   ``LSB = 2 FS/(2^n - 1)``, round
PI current loop        positional, forward Euler, cond. integr.    incremental (velocity) form, output clamp
flexspline damping     viscous ``c delta'``                        viscous (default) or constant loss factor
integrator             RK4, 10 kHz macro step + sub-steps,         exponential coils + ``rk4`` at 20 kHz,
                       co-simulation (ZOH coupling of units)       monolithic, split implicit friction
Tz                     momentum difference per macro step          point sum of reactions at 20 kHz
brush noise            exact AR(1) (SplitMix64)                    bilinear low-pass of numpy white noise
mount                  RK4 transition at the macro step            exact ZOH at 20 kHz
anti-alias, sampling   causal 4th-order at 0.4 fs on 10 kHz        same law on 20 kHz (or zero phase)
=====================  =========================================  ===========================================

Speed (this 2-core machine, Python 3.11, TestPoint()): 5 s of drive at 20 kHz (1e5 steps) in 1.1 s of
wall time with the defaults (11 us per step); ``loss_factor`` 1.7 s, ``stribeck_exp`` 1.5 s, ``rk2``
0.9 s, ``karnopp`` 0.8 s, ``semi_implicit_euler`` 0.7 s.  A 3 s record with 1 s of drive before it
(``emulate_record``): 0.85 s, against 3.5 s for ``make_record`` on the FMUs.

Agreement with the FMU model at TestPoint() (no effect, no sensor noise; tests/test_emulator.py):
band rms [0.2, 500] Hz and the full-step line 4 f_e within 0.1 %, 2 f_e +9 %, the output-body
resonance 25.98 Hz in both (start-up ringing; 26.58 Hz is ``sqrt(K/J_o)``, the rest is the rotor's
magnetic compliance in series), the hidden effects' lines within 1 % and their phases within
0.06 rad; time series nrmse 1.4 %.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy import signal

import cosim
import cosim.testbench.emulator_core as emulator_core
from cosim.testbench.record_io import Facility, TestPoint, write_record

PARAMS_FILE = Path(cosim.__file__).resolve().parents[1] / "scenarios" / "params" / "septa24_nominal.toml"
SECTIONS = {"sade": "sade", "motor": "motor", "hd": "harmonic_drive", "slip_ring": "slip_ring"}
MARGIN_S = 0.05  # run past the record end (filter tails), as make_record

USED = {
    "sade": ("supply_voltage", "peak_voltage", "kp", "ki", "dac_bits"),
    "motor": ("rotor_teeth", "torque_constant", "resistance", "inductance", "rotor_inertia", "viscous_damping",
              "hysteresis_torque", "detent_torque", "saturation_current", "reference_temperature",
              "resistance_tempco", "torque_constant_tempco"),
    "hd": ("ratio", "stiffness", "structural_damping", "output_inertia", "input_bearing_coulomb",
           "input_bearing_viscous", "mesh_static", "mesh_coulomb", "mesh_stribeck_velocity", "mesh_viscous",
           "output_bearing_coulomb", "output_bearing_viscous", "kinematic_error_2x"),
    "slip_ring": ("coulomb", "viscous", "noise_rms"),
}
EXTRA_DEFAULTS = {
    "sade.dac_full_scale": 1.0, "sade.offset_coil1": 0.0, "sade.offset_coil2": 0.0,
    "sade.gain_error_coil2": 0.0, "sade.initial_electrical_angle": 0.0,
    "motor.detent_phase": 0.0, **{f"motor.torque_harmonic_{k}{s}": 0.0 for k in (2, 3, 4) for s in ("", "_phase")},
    "hd.kinematic_error_1x": 0.0, "hd.kinematic_error_1x_phase": 0.0, "hd.kinematic_error_2x_phase": 0.0,
    "hd.bearing_ripple": 0.0, "hd.bearing_ripple_order": 4.37, "hd.bearing_ripple_phase": 0.0,
    "slip_ring.noise_bandwidth": 50.0, "loads.mount_frequency": 0.0, "loads.mount_damping": 0.05,
}
FROM_POINT = ("sade.peak_current", "sade.step_rate", "motor.temperature", "hd.load_inertia")
INTEGER = ("sade.dac_bits", "motor.rotor_teeth", "hd.ratio")
NOT_HERE = {
    "sade.mode": "the TestPoint", "sade.microsteps": "the TestPoint", "sade.direction": "the TestPoint",
    "sade.controller_rate": "ModellingChoices.controller_rate_hz",
}
LAWS = ("tanh", "linear_saturated", "stribeck_exp", "karnopp")


@dataclass(frozen=True)
class ModellingChoices:
    """Modelling choices the datasheet leaves open (see the module docstring for every law)."""

    friction_law: str = "tanh"              # tanh | linear_saturated | stribeck_exp | karnopp
    friction_regularisation: float = 1e-3   # rad/s, v_reg (tanh scale, linear band, Karnopp stick band)
    dac_full_scale_convention: str = "2^n-1"  # "2^n-1" | "2^n" | "offset_binary" (LSB 2 FS/(2^n-1), no 0)
    dac_rounding: str = "round"             # round | truncate
    damping_law: str = "viscous"            # viscous | loss_factor
    integrator: str = "rk4"                 # rk4 | rk2 | semi_implicit_euler
    rate_hz: float = 20000.0                # integration rate, an integer multiple of controller_rate_hz
    controller_rate_hz: float = 10000.0     # SADE reference and PI sample rate
    pi_form: str = "velocity"               # velocity | positional
    stribeck_exponent: float = 1.0          # delta of stribeck_exp, 1..2
    anti_alias: str = "causal"              # causal | zero_phase
    anti_alias_order: int = 4
    anti_alias_fraction: float = 0.4        # cut-off / sampling rate (when facility.anti_alias_hz is 0)

    def __post_init__(self):
        options = {"friction_law": LAWS, "dac_full_scale_convention": ("2^n-1", "2^n", "offset_binary"),
                   "dac_rounding": ("round", "truncate"), "damping_law": ("viscous", "loss_factor"),
                   "integrator": ("rk4", "rk2", "semi_implicit_euler"), "pi_form": ("velocity", "positional"),
                   "anti_alias": ("causal", "zero_phase")}
        for name, valid in options.items():
            if getattr(self, name) not in valid:
                raise ValueError(f"ModellingChoices.{name} = {getattr(self, name)!r}: choose one of {valid}")
        if not self.friction_regularisation > 0.0:
            raise ValueError("ModellingChoices.friction_regularisation must be > 0")
        if not 1.0 <= self.stribeck_exponent <= 2.0:
            raise ValueError("ModellingChoices.stribeck_exponent must be in [1, 2]")
        if not (self.controller_rate_hz > 0.0 and self.rate_hz > 0.0):
            raise ValueError("ModellingChoices rates must be > 0")
        m = self.rate_hz / self.controller_rate_hz
        if round(m) < 1 or abs(m - round(m)) > 1e-9 * m:
            raise ValueError("ModellingChoices.rate_hz must be an integer multiple of controller_rate_hz")
        if self.anti_alias_order < 1 or not 0.0 < self.anti_alias_fraction < 0.5:
            raise ValueError("ModellingChoices: anti_alias_order >= 1 and 0 < anti_alias_fraction < 0.5")


@dataclass
class EmulatedFacility(Facility):
    """A :class:`Facility` with tones ``(frequency Hz, amplitude N.m, phase rad)`` (a pump on the floor)."""

    tones: tuple = ()


def nominal_parameters(path: Path = PARAMS_FILE) -> dict:
    """``{"role.param": value}``: the emulator's nominal hardware (TOML values + EXTRA_DEFAULTS)."""
    with open(path, "rb") as fh:
        data = tomllib.load(fh)
    out = {}
    for role, names in USED.items():
        section = data.get(SECTIONS[role], {})
        for name in names:
            if name not in section:
                raise ValueError(f"{path}: [{SECTIONS[role]}] has no {name}")
            out[f"{role}.{name}"] = section[name]
    out.update(EXTRA_DEFAULTS)
    return out


def resolve_parameters(point: TestPoint, hidden: dict | None, off_nominal: dict | None) -> dict:
    """Nominal values, the operating point, then ``off_nominal`` factors and ``hidden`` values."""
    p = nominal_parameters()
    p.update({"sade.peak_current": float(point.peak_current), "sade.step_rate": float(point.step_rate),
              "motor.temperature": float(point.temperature), "hd.load_inertia": float(point.dummy_inertia)})

    def check(key):
        if key in NOT_HERE:
            raise ValueError(f"{key!r} is set by {NOT_HERE[key]}, not by hidden/off_nominal")
        if key not in p:
            raise ValueError(f"unknown or unmodelled hardware parameter {key!r} (the emulator has: "
                             f"{', '.join(sorted(p))})")

    for key, factor in (off_nominal or {}).items():
        check(key)
        if key in INTEGER:
            raise ValueError(f"{key!r} is an integer: not an off-nominal factor")
        p[key] = float(p[key]) * float(factor)
    for key, value in (hidden or {}).items():
        check(key)
        p[key] = value if key in INTEGER else float(value)
    return p


def _dac(i: float, bits: int, fs: float, convention: str, rounding: str) -> float:
    if bits <= 0:
        return i
    lo, hi, base = -(2 ** (bits - 1)), 2 ** (bits - 1) - 1, 0.0
    lsb = 2.0 * fs / (2 ** bits if convention == "2^n" else 2 ** bits - 1)
    if convention == "offset_binary":
        lo, hi, base = 0, 2 ** bits - 1, -fs
    x = (i - base) / lsb
    code = math.floor(x + 0.5) if rounding == "round" else math.floor(x)
    return base + min(hi, max(lo, code)) * lsb


def _constants(point: TestPoint, p: dict, ch: ModellingChoices) -> dict:
    """Everything the step loop needs, as plain floats, ints, tuples and closures."""
    if point.mode not in ("microstep", "fullstep_current", "fullstep_voltage"):
        raise ValueError(f"TestPoint.mode {point.mode!r} is not microstep, fullstep_current or fullstep_voltage")
    if point.direction not in (1, -1):
        raise ValueError("TestPoint.direction must be +1 or -1")
    mu = int(point.microsteps) if point.mode == "microstep" else 1
    if not 1 <= mu <= 256:
        raise ValueError("TestPoint.microsteps must be in 1..256")
    vs = p["sade.supply_voltage"]
    table = []
    for r in range(4 * mu):
        cq, sq = [(1.0, 0.0), (0.0, 1.0), (-1.0, 0.0), (0.0, -1.0)][r // mu] if r % mu == 0 else \
            (math.cos(r * math.pi / (2 * mu)), math.sin(r * math.pi / (2 * mu)))
        if point.mode == "fullstep_voltage":
            vp = p["sade.peak_voltage"]
            table.append((min(vs, max(-vs, vp * cq)), min(vs, max(-vs, vp * sq))))
        else:
            ipk = p["sade.peak_current"]
            args = (int(p["sade.dac_bits"]), p["sade.dac_full_scale"], ch.dac_full_scale_convention, ch.dac_rounding)
            table.append((_dac(ipk * cq + p["sade.offset_coil1"], *args),
                          _dac((1.0 + p["sade.gain_error_coil2"]) * ipk * sq + p["sade.offset_coil2"], *args)))
    dtemp = p["motor.temperature"] - p["motor.reference_temperature"]
    r = p["motor.resistance"] * (1.0 + p["motor.resistance_tempco"] * dtemp)
    jr, jo = p["motor.rotor_inertia"], p["hd.output_inertia"] + p["hd.load_inertia"]
    for name, v in (("motor resistance at temperature", r), ("motor.inductance", p["motor.inductance"]),
                    ("motor.rotor_inertia", jr), ("output inertia", jo), ("hd.ratio", p["hd.ratio"])):
        if not v > 0.0:
            raise ValueError(f"{name} must be positive, got {v!r}")
    dt = 1.0 / ch.rate_hz
    # summed dry-friction levels of the two bodies; the Stribeck excess (mesh) only where the law has one
    fc_r = p["motor.hysteresis_torque"] + p["hd.input_bearing_coulomb"] + p["hd.mesh_coulomb"]
    fs_r = fc_r + max(0.0, p["hd.mesh_static"] - p["hd.mesh_coulomb"])
    if ch.friction_law in ("tanh", "linear_saturated"):
        fs_r = fc_r
    fc_o = p["hd.output_bearing_coulomb"] + p["slip_ring.coulomb"]
    fric = (ch.friction_law, 0.5 * dt)  # Strang splitting: two implicit half steps
    tail = (ch.friction_regularisation, p["hd.mesh_stribeck_velocity"], ch.stribeck_exponent)
    k, c = p["hd.stiffness"], p["hd.structural_damping"]
    harm = tuple((float(kk), p[f"motor.torque_harmonic_{kk}"], p[f"motor.torque_harmonic_{kk}_phase"])
                 for kk in (2, 3, 4) if p[f"motor.torque_harmonic_{kk}"] != 0.0)
    ke = (p["hd.kinematic_error_1x"], p["hd.kinematic_error_1x_phase"], p["hd.kinematic_error_2x"],
          p["hd.kinematic_error_2x_phase"])
    out = {
        "dt": dt, "m_ctrl": int(round(ch.rate_hz / ch.controller_rate_hz)), "controller_rate": ch.controller_rate_hz,
        "s0": p["sade.initial_electrical_angle"] / (0.5 * math.pi), "srd": p["sade.step_rate"] * point.direction,
        "mu": mu, "commands": tuple(table), "voltage_mode": point.mode == "fullstep_voltage",
        "pi_form": ch.pi_form, "kp": p["sade.kp"], "ki": p["sade.ki"], "supply_voltage": vs,
        "rotor_teeth": int(p["motor.rotor_teeth"]), "r": r, "inductance": p["motor.inductance"],
        "km": p["motor.torque_constant"] * (1.0 + p["motor.torque_constant_tempco"] * dtemp),
        "saturation_current": p["motor.saturation_current"], "detent_torque": p["motor.detent_torque"],
        "detent_phase": p["motor.detent_phase"], "harmonics": harm, "jr": jr, "jo": jo,
        "bm": p["motor.viscous_damping"], "b_in": p["hd.input_bearing_viscous"] + p["hd.mesh_viscous"],
        "b_out": p["hd.output_bearing_viscous"] + p["slip_ring.viscous"], "ratio": float(p["hd.ratio"]),
        "ke": any(v != 0.0 for v in ke[::2]), "ke_coeffs": ke, "ripple": p["hd.bearing_ripple"],
        "ripple_order": p["hd.bearing_ripple_order"], "ripple_phase": p["hd.bearing_ripple_phase"],
        "damping_law": ch.damping_law, "stiffness": k, "damping": c, "integrator": ch.integrator,
        "fric_rotor": emulator_core.implicit_friction(*fric, jr, fc_r, fs_r, *tail),
        "fric_output": emulator_core.implicit_friction(*fric, jo, fc_o, fc_o, *tail),
    }
    if ch.damping_law == "loss_factor":
        wr = math.sqrt(k / jo)
        k_par, elements, c_fast, _ = emulator_core.maxwell_design(c * wr / k, k, wr / (2.0 * math.pi), dt)
        out["maxwell"] = (k_par, elements, c_fast)
    return out


def brush_noise(rms: float, bandwidth: float, rate: float, n: int, seed: int) -> list | None:
    """``n`` samples of band-limited brush noise at ``rate`` (first-order low-pass, rms ``rms``)."""
    if rms <= 0.0:
        return None
    if not 0.0 < bandwidth < 0.5 * rate:
        raise ValueError(f"slip_ring.noise_bandwidth = {bandwidth} must be in (0, rate/2)")
    b, a = signal.butter(1, bandwidth, fs=rate)
    burn = int(20.0 * rate / (2.0 * math.pi * bandwidth)) + 1
    x = signal.lfilter(b, a, np.random.default_rng(seed).standard_normal(n + burn))[burn:]
    pole = -a[1]  # stationary variance of b0 (1 + z^-1) / (1 - pole z^-1) on unit white noise
    var = b[0] ** 2 * 2.0 * (1.0 + pole) / (1.0 - pole ** 2)
    return (x * (rms / math.sqrt(var))).tolist()


def emulate(point: TestPoint | None = None, hidden: dict | None = None, off_nominal: dict | None = None,
            choices: ModellingChoices | None = None, seed: int = 0, return_states: bool = False):
    """Run the emulator from rest to ``drive_time + duration + 0.05 s``: the housing torque before the facility.

    Parameters
    ----------
    point : TestPoint, optional
        Operating point (mode, microsteps, peak current A, full steps/s, direction, temperature degC,
        dummy inertia kg m^2) and timing (s).  Default ``TestPoint()``.
    hidden : dict, optional
        ``{"role.param": value}`` absolute values (SI), e.g. ``{"sade.offset_coil1": 0.008}``.  A
        hidden ``loads.mount_*`` is accepted but applied by :func:`emulate_record` (sensor side).
    off_nominal : dict, optional
        ``{"role.param": factor}`` on the nominal values, e.g. ``{"hd.stiffness": 0.9}``.
    choices : ModellingChoices, optional
        Modelling choices; default ``ModellingChoices()``.
    seed : int
        Seed of the brush noise (``slip_ring.noise_rms > 0``).
    return_states : bool
        Also return the states.

    Returns
    -------
    t : ndarray
        Drive time (s) at ``choices.rate_hz``, from 0.
    tz : ndarray
        Housing torque Tz (N.m) at ``t``.
    states : dict of ndarray, only with ``return_states``
        ``phi_rotor, w_rotor, phi_output, w_output`` (rad, rad/s), ``i1, i2`` (A), ``momentum``
        (``Jr w_r + J_o w_o``, N.m.s), ``friction_rotor, friction_output`` (dry friction, N.m).

    Raises
    ------
    ValueError
        An unknown or unmodelled parameter key (named), or invalid values.
    """
    point = point or TestPoint()
    choices = choices or ModellingChoices()
    p = resolve_parameters(point, hidden, off_nominal)
    c = _constants(point, p, choices)
    n_steps = int(math.ceil((point.drive_time + point.duration + MARGIN_S) * choices.rate_hz))
    brush = brush_noise(p["slip_ring.noise_rms"], p["slip_ring.noise_bandwidth"], choices.rate_hz,
                        n_steps + 1, seed)
    tz, states = emulator_core.simulate(c, n_steps, brush, return_states)
    t = np.arange(n_steps + 1) * c["dt"]
    tz = np.asarray(tz)
    if return_states:
        return t, tz, {k: np.asarray(v) for k, v in states.items()}
    return t, tz


def mount_filter(x: np.ndarray, rate: float, frequency: float, damping: float) -> np.ndarray:
    """``y'' + 2 zeta wn y' + wn^2 y = wn^2 u`` (exact ZOH at ``rate``), at rest on ``x[0]``."""
    wn = 2.0 * math.pi * frequency
    b, a, _ = signal.cont2discrete(([wn * wn], [1.0, 2.0 * damping * wn, wn * wn]), 1.0 / rate, method="zoh")
    b = np.ravel(b)
    y, _ = signal.lfilter(b, a, x, zi=signal.lfilter_zi(b, a) * x[0])
    return y


def emulate_record(stem, point: TestPoint | None = None, hidden: dict | None = None, off_nominal: dict | None = None,
                   facility: Facility | None = None, choices: ModellingChoices | None = None,
                   tones: tuple = (), seed: int = 0) -> Path:
    """Emulate, pass through the facility, write ``stem.csv`` + ``stem.toml``.

    Parameters
    ----------
    stem : str or Path
        Output path without suffix (folders are created).
    point, hidden, off_nominal, choices
        As :func:`emulate`.
    facility : Facility or EmulatedFacility, optional
        Sampling rate (Hz), white sensor noise rms (N.m), mount (Hz, damping ratio), anti-alias
        cut-off (Hz, 0: ``choices.anti_alias_fraction`` x sampling rate), sensor-noise seed.
    tones : tuple
        ``((frequency Hz, amplitude N.m, phase rad), ...)``, added to those of an
        :class:`EmulatedFacility`.
    seed : int
        The hardware's brush noise; the sensor noise is drawn from ``default_rng([seed, facility.seed])``.

    Returns
    -------
    Path
        The CSV path (``time,Tz``; the sidecar is that of ``make_record``).
    """
    point = point or TestPoint()
    facility = facility or Facility()
    choices = choices or ModellingChoices()
    stem = Path(stem)
    stem.parent.mkdir(parents=True, exist_ok=True)
    t, y = emulate(point, hidden, off_nominal, choices, seed)
    rate = choices.rate_hz
    mf, md = facility.mount_frequency, facility.mount_damping
    if not mf > 0.0:
        p = resolve_parameters(point, hidden, None)
        mf, md = p["loads.mount_frequency"], p["loads.mount_damping"]
    if mf > 0.0:
        y = mount_filter(y, rate, mf, md)
    for f, amp, ph in tuple(getattr(facility, "tones", ())) + tuple(tones):
        y = y + amp * np.sin(2.0 * math.pi * f * t + ph)
    fs = float(facility.sampling_rate)
    fc = facility.anti_alias_hz or choices.anti_alias_fraction * fs
    if not 0.0 < fc < 0.5 * rate:
        raise ValueError(f"anti-alias cut-off {fc} Hz must be below half the integration rate")
    sos = signal.butter(choices.anti_alias_order, fc, fs=rate, output="sos")
    y = signal.sosfilt(sos, y) if choices.anti_alias == "causal" else signal.sosfiltfilt(sos, y)
    n = int(round(point.duration * fs))
    tr = np.arange(n) / fs
    y = np.interp(point.drive_time + tr, t, y)
    y = y + np.random.default_rng([seed, facility.seed]).normal(0.0, facility.noise_rms, n)
    return write_record(stem, point, facility, tr, y)

