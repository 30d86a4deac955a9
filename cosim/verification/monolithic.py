"""Monolithic reference model of the breadboard chain (docs/verification.md).

SADE -> StepperMotor -> HarmonicDrive (output body + rigid dummy) -> SlipRing, no solar array,
written as ONE ordinary differential equation and solved with ``scipy.integrate.solve_ivp``
(stiff solver: LSODA by default, Radau on request; analytic Jacobian; rtol 1e-9) -- the
independent check of the co-simulation master.

The equations are those of the FMU sources (``fmus_src/``), with the "smooth friction" law
(``friction_model = 1`` in every unit that has it) so that the right-hand side is smooth:

Motor (``stepper_motor.py``, paper Eq. 1-2), x = Nr phi_r::

    Jr w_r'  = T_em - bm w_r - T_h - T_wg
    T_em     = Km [ie1 f1(x) + ie2 f2(x)] - Td sin(4 x + detent_phase)
    f1(x)    = -[sin x + sum_K h_K sin(K x + p_K)],   f2(x) = cos x - sum_K h_K sin(K (x - pi/2) + p_K)
    ie_j     = i_sat tanh(i_j / i_sat)                 (i_sat = 0: ie_j = i_j)
    T_h      = Tmh tanh(w_r / smooth_velocity)
    L i_j'   = v_j - R i_j - Km w_r f_j(x)
    R = R0 (1 + aR (T - Tref)),   Km = Km0 (1 + aK (T - Tref))

Harmonic Drive (``harmonic_drive.py``, linear stiffness, no backlash/hysteresis)::

    theta_k  = phi_r / N + theta_0 + A1 sin(phi_r + p1) + A2 sin(2 phi_r + p2)
    g        = 1/N + A1 cos(phi_r + p1) + 2 A2 cos(2 phi_r + p2)
    T_fs     = k (theta_k - phi_o) + c (g w_r - w_o)
    T_in     = S(w_r; Fib, Fib, 0) + S(w_r; Fmc, Fms, v_st) + (b_ib + b_m) w_r + A_r sin(n_r phi_r + p_r)
    T_wg     = T_fs g + T_in
    J_o w_o' = T_fs - T_ob - F_sr,    J_o = output_inertia + load_inertia
    T_ob     = F_ob tanh(w_o / smooth_velocity_output) + b_ob w_o
    S(v; Fc, Fs, vst) = [Fc + (Fs - Fc) exp(-(v/vst)^2)] tanh(v / smooth_velocity_input)

Slip ring (``slip_ring.py``, no brush noise)::

    F_sr     = Fc tanh(w_o / smooth_velocity) + b w_o

Housing reactions (the torques the units exert ON the housing, conventions rule 8)::

    motor:  -(T_em - bm w_r - T_h)      HD:  T_wg - T_fs + T_ob      slip ring:  F_sr
    Tz = sum = -(Jr w_r' + J_o w_o') = -dH/dt,   H = Jr w_r + J_o w_o

Each housing reaction is integrated as a quadrature state, so the reference returns the
*step average* over each communication interval [t_{j-1}, t_j] -- the quantity the FMUs
publish as ``housing_tz`` at t_j -- computed from the reference's own torques (and checked
against -(H(t_j) - H(t_{j-1})) / h).

SADE (``sade.py``): a discrete-time controller, modelled as one.  At each sample instant
t_k = k / controller_rate the coil currents of the plant are sampled and the voltage is
computed exactly as the Sade FMU does (quantised reference of Eq. 3, DAC, PI with
saturation and conditional-integration anti-windup; same float expressions).  The plant is
integrated with ``solve_ivp`` between breakpoints with the voltage held (zero-order hold).
``controller_delay`` = 0 reproduces Gauss-Seidel with the SADE first (the voltage of sample k
acts on [t_k, t_k+1)); ``controller_delay = h`` reproduces Jacobi (the co-simulation then
applies it one macro step later, on [t_k + h, t_k+1 + h)).
"""

from __future__ import annotations

import math
from collections import deque
from pathlib import Path
from typing import NamedTuple

import numpy as np
from scipy.integrate import solve_ivp

from cosim.verification.sade_controller import HALF_PI, MODES, SadeController

__all__ = ["HALF_PI", "MODES", "ReferenceResult", "SadeController", "BreadboardPlant", "params_from_scenario",
           "simulate_breadboard_reference", "reference_for_scenario", "nrmse", "default_atol"]

# Model class of each unit of the chain (scenario units are found by FMU model name).
# roles (cosim.model.roles) of the units this reference models
MODEL_ROLES = ("sade", "motor", "hd", "slip_ring", "loads")

STATE_NAMES = ("motor_phi", "motor_w", "coil1_i", "coil2_i", "hd_phi", "hd_w",
               "q_motor", "q_hd", "q_slip_ring")


class ReferenceResult(NamedTuple):
    """Reference run on the communication grid ``t_j = j h_out``.

    ``tz[j]`` (j >= 1) is the interface torque averaged over [t_{j-1}, t_j] (what the
    co-simulation records at t_j); ``tz[0] = 0`` like the FMUs' initial outputs.
    ``states``: plant states at t_j (``motor_phi``, ``motor_w``, ``coil1_i``, ``coil2_i``,
    ``hd_phi``, ``hd_w``), ``H`` total angular momentum, step averages of each housing
    reaction (``motor_tz``, ``hd_tz``, ``slip_ring_tz``), ``tz_from_H`` = -(dH)/h,
    ``tz_instant`` = Tz at t_j, ``coil1_v``/``coil2_v`` = voltage applied on [t_{j-1}, t_j)
    (at its start), plus ``nfev`` and ``segments`` (solver work).
    """

    t: np.ndarray
    tz: np.ndarray
    states: dict


# --------------------------------------------------------------------------------------------
# parameters
# --------------------------------------------------------------------------------------------
def params_from_scenario(scenario) -> dict:
    """Parameters of the chain as the co-simulation would set them.

    Start values of each FMU's modelDescription, overridden by the scenario's parameters:
    ``{"sade": {...}, "motor": {...}, "hd": {...}, "slip_ring": {...}, "loads": {...}}``.
    Units are recognised by their role (cosim.model.roles); a SolarArray is rejected (not in this model).
    """
    from cosim.fmi.description import nominal_values, read_description
    from cosim.model.roles import role_of

    out: dict[str, dict] = {}
    for name, spec in scenario.units.items():
        desc = read_description(spec.fmu)
        key = role_of(desc)
        if key not in MODEL_ROLES:
            raise ValueError(f"unit {name!r} ({desc.model_name}) is not part of the breadboard reference")
        if key in out:
            raise ValueError(f"two units of model {desc.model_name} in the scenario")
        out[key] = nominal_values(spec.parameters, desc, ("parameter",))
    for key in ("sade", "motor", "hd", "slip_ring"):
        if key not in out:
            raise ValueError(f"the scenario has no {key} unit")
    return out


def _check(p: dict) -> None:
    m, hd, sr = p["motor"], p["hd"], p["slip_ring"]
    bad = []
    for unit, q in (("motor", m), ("hd", hd), ("slip_ring", sr)):
        if int(q.get("friction_model", 0)) != 1:
            bad.append(f"{unit}.friction_model must be 1 (smooth law)")
    if int(hd.get("stiffness_model", 0)) != 0:
        bad.append("hd.stiffness_model must be 0 (linear)")
    for k in ("backlash", "stiffness_hysteresis"):
        if float(hd.get(k, 0.0)) != 0.0:
            bad.append(f"hd.{k} must be 0")
    if float(sr.get("noise_rms", 0.0)) != 0.0:
        bad.append("slip_ring.noise_rms must be 0")
    if float(p.get("loads", {}).get("mount_frequency", 0.0)) != 0.0:
        bad.append("loads.mount_frequency must be 0 (plain sum)")
    if bad:
        raise ValueError("not covered by the monolithic reference: " + "; ".join(bad))


# --------------------------------------------------------------------------------------------
# the continuous plant: one ODE
# --------------------------------------------------------------------------------------------
def _stribeck(v, fc, fs, vst):
    """Stribeck level g(v) and dg/dv (sada_physics.stribeck_level)."""
    if vst > 0.0 and fs != fc:
        r = v / vst
        e = (fs - fc) * math.exp(-r * r)
        return fc + e, -2.0 * r / vst * e
    return fc, 0.0


def _smooth(v, fc, fs, vst, vsm):
    """sada_physics.smooth_friction and its derivative."""
    if vsm <= 0.0:
        return 0.0, 0.0
    g, dg = _stribeck(v, fc, fs, vst)
    th = math.tanh(v / vsm)
    return g * th, dg * th + g * (1.0 - th * th) / vsm


class BreadboardPlant:
    """Right-hand side and Jacobian of the continuous plant; coil voltages set from outside."""

    def __init__(self, p: dict):
        _check(p)
        m, hd, sr = p["motor"], p["hd"], p["slip_ring"]
        dT = float(m["temperature"]) - float(m["reference_temperature"])
        self.R = float(m["resistance"]) * (1.0 + float(m["resistance_tempco"]) * dT)
        self.Km = float(m["torque_constant"]) * (1.0 + float(m["torque_constant_tempco"]) * dT)
        self.L = float(m["inductance"])
        self.Jr = float(m["rotor_inertia"])
        self.Nr = int(m["rotor_teeth"])
        self.bm = float(m["viscous_damping"])
        self.tmh = float(m["hysteresis_torque"])
        self.vs_m = float(m["smooth_velocity"])
        self.Td = float(m["detent_torque"])
        self.pd = float(m["detent_phase"])
        self.isat = float(m["saturation_current"])
        self.harm = tuple((k, float(m[f"torque_harmonic_{k}"]), float(m[f"torque_harmonic_{k}_phase"]))
                          for k in (2, 3, 4) if float(m[f"torque_harmonic_{k}"]) != 0.0)
        self.phi0 = float(m["initial_angle"])
        self.N = float(int(hd["ratio"]))
        self.theta0 = float(hd["initial_output_angle"])
        self.a1 = float(hd["kinematic_error_1x"])
        self.p1 = float(hd["kinematic_error_1x_phase"])
        self.a2 = float(hd["kinematic_error_2x"])
        self.p2 = float(hd["kinematic_error_2x_phase"])
        self.k = float(hd["stiffness"])
        self.c = float(hd["structural_damping"])
        self.Jo = float(hd["output_inertia"]) + float(hd["load_inertia"])
        self.f_ib = float(hd["input_bearing_coulomb"])
        self.ms = float(hd["mesh_static"])
        self.mc = float(hd["mesh_coulomb"])
        self.mv = float(hd["mesh_stribeck_velocity"])
        self.b_in = float(hd["input_bearing_viscous"]) + float(hd["mesh_viscous"])
        self.f_ob = float(hd["output_bearing_coulomb"])
        self.b_ob = float(hd["output_bearing_viscous"])
        self.vsi = float(hd["smooth_velocity_input"])
        self.vso = float(hd["smooth_velocity_output"])
        self.rip = float(hd["bearing_ripple"])
        self.rip_n = float(hd["bearing_ripple_order"])
        self.rip_p = float(hd["bearing_ripple_phase"])
        self.f_sr = float(sr["coulomb"])
        self.b_sr = float(sr["viscous"])
        self.vs_sr = float(sr["smooth_velocity"])
        self.v1 = 0.0
        self.v2 = 0.0
        self.nfev = 0

    def initial_state(self) -> np.ndarray:
        """Rest, zero currents, zero Harmonic Drive deflection at the motor's initial angle.

        (The HD FMU starts at zero deflection at its *input start value* 0, i.e. at the motor's
        angle only when ``initial_angle = 0``; the breadboard and flight scenarios use 0.)
        """
        tk, _, _ = self._gear(self.phi0)
        return np.array([self.phi0, 0.0, 0.0, 0.0, tk, 0.0, 0.0, 0.0, 0.0])

    def _gear(self, phi):
        """theta_k, g = d theta_k / d phi, dg/dphi at WG angle phi."""
        tk = phi / self.N + self.theta0
        g = 1.0 / self.N
        dg = 0.0
        if self.a1 != 0.0 or self.a2 != 0.0:
            x1 = phi + self.p1
            x2 = 2.0 * phi + self.p2
            tk += self.a1 * math.sin(x1) + self.a2 * math.sin(x2)
            g += self.a1 * math.cos(x1) + 2.0 * self.a2 * math.cos(x2)
            dg = -self.a1 * math.sin(x1) - 4.0 * self.a2 * math.sin(x2)
        return tk, g, dg

    def _shape(self, x):
        """f1, f2 and their derivatives with respect to the electrical angle x."""
        s, c = math.sin(x), math.cos(x)
        f1, f2, d1, d2 = -s, c, -c, -s
        for kk, h, p in self.harm:
            f1 -= h * math.sin(kk * x + p)
            d1 -= h * kk * math.cos(kk * x + p)
            y = kk * (x - HALF_PI) + p
            f2 -= h * math.sin(y)
            d2 -= h * kk * math.cos(y)
        return f1, f2, d1, d2

    def _sat(self, i):
        s = self.isat
        if s > 0.0:
            th = math.tanh(i / s)
            return s * th, 1.0 - th * th
        return i, 1.0

    def torques(self, y):
        """Every torque of the plant at state y (dict of floats) -- also the basis of rhs/jac."""
        phi, w, i1, i2, po, wo = np.asarray(y, dtype=float).tolist()[:6]
        nr = self.Nr
        x = nr * phi
        f1, f2, d1, d2 = self._shape(x)
        e1, de1 = self._sat(i1)
        e2, de2 = self._sat(i2)
        cd = math.cos(4.0 * x + self.pd)
        t_em = self.Km * (e1 * f1 + e2 * f2) - self.Td * math.sin(4.0 * x + self.pd)
        if self.tmh > 0.0:
            th = math.tanh(w / self.vs_m)
            t_h, dt_h = self.tmh * th, self.tmh * (1.0 - th * th) / self.vs_m
        else:
            t_h = dt_h = 0.0
        tk, g, dg = self._gear(phi)
        t_fs = self.k * (tk - po) + self.c * (g * w - wo)
        s1, ds1 = _smooth(w, self.f_ib, self.f_ib, 0.0, self.vsi)
        s2, ds2 = _smooth(w, self.mc, self.ms, self.mv, self.vsi)
        t_in = s1 + s2 + self.b_in * w
        dt_in_w = ds1 + ds2 + self.b_in
        dt_in_phi = 0.0
        if self.rip != 0.0:
            arg = self.rip_n * phi + self.rip_p
            t_in += self.rip * math.sin(arg)
            dt_in_phi = self.rip * self.rip_n * math.cos(arg)
        t_wg = t_fs * g + t_in
        tob = math.tanh(wo / self.vso) if self.f_ob > 0.0 else 0.0
        t_ob = self.f_ob * tob + self.b_ob * wo
        dt_ob = self.f_ob * (1.0 - tob * tob) / self.vso + self.b_ob if self.f_ob > 0.0 else self.b_ob
        tsr = math.tanh(wo / self.vs_sr) if self.f_sr > 0.0 else 0.0
        f_sr = self.f_sr * tsr + self.b_sr * wo
        df_sr = self.f_sr * (1.0 - tsr * tsr) / self.vs_sr + self.b_sr if self.f_sr > 0.0 else self.b_sr
        return dict(phi=phi, w=w, i1=i1, i2=i2, wo=wo, x=x, f1=f1, f2=f2, d1=d1, d2=d2, e1=e1, e2=e2,
                    de1=de1, de2=de2, cd=cd, t_em=t_em, t_h=t_h, dt_h=dt_h, g=g, dg=dg, t_fs=t_fs,
                    t_in=t_in, dt_in_w=dt_in_w, dt_in_phi=dt_in_phi, t_wg=t_wg, t_ob=t_ob, dt_ob=dt_ob,
                    f_sr=f_sr, df_sr=df_sr)

    def housing(self, y):
        """Housing reactions (motor, HD, slip ring) at state y."""
        q = self.torques(y)
        return (-(q["t_em"] - self.bm * q["w"] - q["t_h"]), q["t_wg"] - q["t_fs"] + q["t_ob"], q["f_sr"])

    def rhs(self, t, y):
        """dy/dt (lean version of :meth:`torques`, no derivatives; same expressions)."""
        self.nfev += 1
        phi, w, i1, i2, po, wo = y.tolist()[:6]
        x = self.Nr * phi
        sin, cos, tanh = math.sin, math.cos, math.tanh
        f1 = -sin(x)
        f2 = cos(x)
        for kk, h, p in self.harm:
            f1 -= h * sin(kk * x + p)
            f2 -= h * sin(kk * (x - HALF_PI) + p)
        s = self.isat
        if s > 0.0:
            e1, e2 = s * tanh(i1 / s), s * tanh(i2 / s)
        else:
            e1, e2 = i1, i2
        t_rotor = self.Km * (e1 * f1 + e2 * f2) - self.Td * sin(4.0 * x + self.pd) - self.bm * w
        if self.tmh > 0.0:
            t_rotor -= self.tmh * tanh(w / self.vs_m)
        if self.a1 != 0.0 or self.a2 != 0.0:
            tk, g, _ = self._gear(phi)
        else:
            tk, g = phi / self.N + self.theta0, 1.0 / self.N
        t_fs = self.k * (tk - po) + self.c * (g * w - wo)
        vsi = self.vsi
        tw = tanh(w / vsi)
        t_in = self.f_ib * tw + self.b_in * w
        if self.mv > 0.0 and self.ms != self.mc:
            r = w / self.mv
            t_in += (self.mc + (self.ms - self.mc) * math.exp(-r * r)) * tw
        else:
            t_in += self.mc * tw
        if self.rip != 0.0:
            t_in += self.rip * sin(self.rip_n * phi + self.rip_p)
        t_wg = t_fs * g + t_in
        t_ob = self.f_ob * tanh(wo / self.vso) + self.b_ob * wo if self.f_ob > 0.0 else self.b_ob * wo
        f_sr = self.f_sr * tanh(wo / self.vs_sr) + self.b_sr * wo if self.f_sr > 0.0 else self.b_sr * wo
        inv_l = 1.0 / self.L
        km_w = self.Km * w
        return np.array([
            w,
            (t_rotor - t_wg) / self.Jr,
            (self.v1 - self.R * i1 - km_w * f1) * inv_l,
            (self.v2 - self.R * i2 - km_w * f2) * inv_l,
            wo,
            (t_fs - t_ob - f_sr) / self.Jo,
            -t_rotor,
            t_wg - t_fs + t_ob,
            f_sr,
        ])

    def rhs_reference(self, t, y):
        """dy/dt from :meth:`torques` (the readable form; ``rhs`` must agree with it)."""
        q = self.torques(y)
        w, wo = q["w"], q["wo"]
        t_rotor = q["t_em"] - self.bm * w - q["t_h"]
        inv_l = 1.0 / self.L
        km_w = self.Km * w
        return np.array([
            w,
            (t_rotor - q["t_wg"]) / self.Jr,
            (self.v1 - self.R * q["i1"] - km_w * q["f1"]) * inv_l,
            (self.v2 - self.R * q["i2"] - km_w * q["f2"]) * inv_l,
            wo,
            (q["t_fs"] - q["t_ob"] - q["f_sr"]) / self.Jo,
            -t_rotor,
            q["t_wg"] - q["t_fs"] + q["t_ob"],
            q["f_sr"],
        ])

    def jac(self, t, y):
        q = self.torques(y)
        nr, km, k, c = self.Nr, self.Km, self.k, self.c
        w, g, dg = q["w"], q["g"], q["dg"]
        # partial derivatives of the torques
        dtem_phi = km * nr * (q["e1"] * q["d1"] + q["e2"] * q["d2"]) - 4.0 * nr * self.Td * q["cd"]
        dtem_i1 = km * q["de1"] * q["f1"]
        dtem_i2 = km * q["de2"] * q["f2"]
        dfs_phi = k * g + c * w * dg
        dfs_w = c * g
        dwg_phi = dfs_phi * g + q["t_fs"] * dg + q["dt_in_phi"]
        dwg_w = dfs_w * g + q["dt_in_w"]
        dwg_po = -k * g
        dwg_wo = -c * g
        drot_w = -self.bm - q["dt_h"]
        J = np.zeros((9, 9))
        J[0, 1] = 1.0
        J[1, 0] = (dtem_phi - dwg_phi) / self.Jr
        J[1, 1] = (drot_w - dwg_w) / self.Jr
        J[1, 2] = dtem_i1 / self.Jr
        J[1, 3] = dtem_i2 / self.Jr
        J[1, 4] = -dwg_po / self.Jr
        J[1, 5] = -dwg_wo / self.Jr
        inv_l = 1.0 / self.L
        J[2, 0] = -km * w * q["d1"] * nr * inv_l
        J[2, 1] = -km * q["f1"] * inv_l
        J[2, 2] = -self.R * inv_l
        J[3, 0] = -km * w * q["d2"] * nr * inv_l
        J[3, 1] = -km * q["f2"] * inv_l
        J[3, 3] = -self.R * inv_l
        J[4, 5] = 1.0
        J[5, 0] = dfs_phi / self.Jo
        J[5, 1] = dfs_w / self.Jo
        J[5, 4] = -k / self.Jo
        J[5, 5] = (-c - q["dt_ob"] - q["df_sr"]) / self.Jo
        J[6, 0] = -dtem_phi
        J[6, 1] = -drot_w
        J[6, 2] = -dtem_i1
        J[6, 3] = -dtem_i2
        J[7, 0] = dwg_phi - dfs_phi
        J[7, 1] = dwg_w - dfs_w
        J[7, 4] = dwg_po + k
        J[7, 5] = dwg_wo + c + q["dt_ob"]
        J[8, 5] = q["df_sr"]
        return J

    def momentum(self, y) -> float:
        return self.Jr * float(y[1]) + self.Jo * float(y[5])


# --------------------------------------------------------------------------------------------
# the sampled-data simulation
# --------------------------------------------------------------------------------------------
def default_atol(rtol: float) -> np.ndarray:
    """Absolute tolerances per state: rtol times a small fraction of its typical magnitude.

    Scales (breadboard): rotor angle 1 rad, speed 1 rad/s, currents 0.4 A, output angle
    0.01 rad, output speed 0.01 rad/s, momentum-like quadratures 0.005 N.m.s.
    """
    scale = np.array([1e-2, 1e-2, 1e-3, 1e-3, 1e-4, 1e-4, 1e-5, 1e-5, 1e-5])
    return rtol * scale


def simulate_breadboard_reference(params: dict, t_end: float, h_out: float = 1.0e-4, *,
                                  controller_delay: float = 0.0, method: str = "LSODA",
                                  rtol: float = 1.0e-9, atol=None) -> ReferenceResult:
    """Simulate the monolithic breadboard model from rest over [0, t_end].

    ``params``: ``{"sade": {...}, "motor": {...}, "hd": {...}, "slip_ring": {...}}`` with every
    parameter of those FMUs (``params_from_scenario`` builds it); the reference needs the
    smooth friction law (``friction_model = 1``) in motor, Harmonic Drive and slip ring.
    ``h_out``: communication step of the co-simulation to compare with; outputs at
    ``t_j = j h_out`` (``t_end`` is rounded to a whole number of steps).
    ``controller_delay``: 0 for Gauss-Seidel (SADE first), ``h_out`` for Jacobi.
    The plant is integrated with ``solve_ivp(method, rtol, atol)`` between consecutive
    breakpoints (sample instants, voltage switches, communication points), restarting the
    solver at each one so no breakpoint is crossed inside an integration step.
    """
    plant = BreadboardPlant(params)
    ctrl = SadeController(params["sade"])
    rate = ctrl.rate
    T = 1.0 / rate
    n_out = int(round(t_end / h_out))
    if n_out < 1:
        raise ValueError("t_end must be at least one communication step")
    if not 0.0 <= controller_delay <= T * (1.0 + 1e-9):
        raise ValueError("controller_delay must be in [0, 1/controller_rate]")
    t_last = n_out * h_out
    tol = 1.0e-9 * min(T, h_out)
    if atol is None:
        atol = default_atol(rtol)

    y = plant.initial_state()
    ts = np.arange(n_out + 1) * h_out
    ys = np.empty((n_out + 1, y.size))
    ys[0] = y
    v_rec = np.zeros((n_out + 1, 2))
    tz_inst = np.zeros(n_out + 1)
    tz_inst[0] = sum(plant.housing(y))
    pending: deque = deque()  # (switch time, v1, v2)
    k_next = 0                 # next sample index
    j_next = 1                 # next communication point
    t = 0.0
    segments = 0
    v_at_out_start = (0.0, 0.0)
    while True:
        # --- events at t: sample, voltage switch, communication point -----------------
        if abs(k_next / rate - t) <= tol:
            v1, v2 = ctrl.sample(k_next, float(y[2]), float(y[3]))
            pending.append((k_next / rate + controller_delay, v1, v2))
            k_next += 1
        while pending and pending[0][0] <= t + tol:
            _, plant.v1, plant.v2 = pending.popleft()
        if j_next <= n_out and abs(j_next * h_out - t) <= tol:
            ys[j_next] = y
            tz_inst[j_next] = sum(plant.housing(y))
            v_rec[j_next] = v_at_out_start
            j_next += 1
        if j_next > n_out:
            break
        if abs((j_next - 1) * h_out - t) <= tol:
            v_at_out_start = (plant.v1, plant.v2)
        # --- next breakpoint ---------------------------------------------------------------
        t_next = min(k_next / rate, j_next * h_out, pending[0][0] if pending else math.inf)
        if t_next - t <= tol:  # cannot happen: every event at t was consumed above
            raise RuntimeError(f"reference: breakpoint loop stalled at t = {t}")
        sol = solve_ivp(plant.rhs, (t, t_next), y, method=method, rtol=rtol, atol=atol,
                        jac=plant.jac if method in ("Radau", "BDF", "LSODA") else None)
        if not sol.success:
            raise RuntimeError(f"reference: solve_ivp failed on [{t}, {t_next}]: {sol.message}")
        y = sol.y[:, -1].copy()
        t = t_next
        segments += 1
    if abs(t - t_last) > tol:
        raise RuntimeError("reference: did not end on the last communication point")

    H = plant.Jr * ys[:, 1] + plant.Jo * ys[:, 5]
    q = ys[:, 6:9]
    avg = np.zeros_like(q)
    avg[1:] = np.diff(q, axis=0) / h_out
    tz = avg.sum(axis=1)
    tz_from_h = np.zeros(n_out + 1)
    tz_from_h[1:] = -np.diff(H) / h_out
    states = {name: ys[:, i].copy() for i, name in enumerate(STATE_NAMES[:6])}
    states.update(H=H, motor_tz=avg[:, 0], hd_tz=avg[:, 1], slip_ring_tz=avg[:, 2],
                  tz_from_H=tz_from_h, tz_instant=tz_inst, coil1_v=v_rec[:, 0], coil2_v=v_rec[:, 1],
                  nfev=plant.nfev, segments=segments)
    return ReferenceResult(ts, tz, states)


def nrmse(x: np.ndarray, ref: np.ndarray) -> float:
    """RMS(x - ref) / RMS(ref - mean(ref)): error (bias included) over the reference's ripple."""
    x = np.asarray(x, dtype=float)
    ref = np.asarray(ref, dtype=float)
    return float(np.sqrt(np.mean((x - ref) ** 2)) / np.std(ref))


def reference_for_scenario(path: str | Path, t_end: float, h_out: float | None = None,
                           overrides: dict | None = None, **kw) -> ReferenceResult:
    """Convenience: load a scenario (with overrides) and run the reference on its grid."""
    from cosim.model.scenario import load_scenario

    sc = load_scenario(path, overrides)
    return simulate_breadboard_reference(params_from_scenario(sc), t_end,
                                         h_out if h_out is not None else sc.experiment.step, **kw)
