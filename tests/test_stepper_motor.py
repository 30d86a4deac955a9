"""StepperMotor FMU against analytic results (paper Eq. 1-2, docs/architecture.md section 4).

Every test drives the built FMU through fmpy (``UnitDriver``) and compares with a closed
form.  "Held rotor" means ``rotor_inertia = 1e6 kg.m2``: the rotor then moves by less than
1e-8 rad during the test window, and every test that uses it checks that it did not move and
evaluates the analytic reference at the angle the FMU reports, so the large inertia cannot
hide an error.  Each tolerance is justified where it is asserted.  Physics notes:
docs/physics/stepper_motor.md.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest
from fmpy import read_model_description
from unit_driver import UnitDriver

ROOT = Path(__file__).resolve().parents[1]
DATASHEET = ROOT / "scenarios" / "params" / "septa24_nominal.toml"  # datasheet

# Datasheet values (fmus_src/stepper_motor.py defaults; checked in test_defaults_are_datasheet).
NR = 50
KM = 0.6
R0 = 30.0
L0 = 0.020
JR = 1.0e-5
BM = 2.0e-4
TMH = 2.0e-3
SIGMA_H = 20.0
TD = 0.01
ISAT = 2.0
T_REF = 20.0
ALPHA_R = 0.00393
ALPHA_K = -0.0004
HELD = 1.0e6  # kg.m2: "held" rotor


@pytest.fixture(scope="module")
def fmu(build_fmu) -> Path:
    return build_fmu("StepperMotor")


@pytest.fixture
def motor(fmu):
    """``motor(**parameters) -> UnitDriver``; every instance is freed after the test."""
    drivers: list[UnitDriver] = []

    def make(**parameters) -> UnitDriver:
        d = UnitDriver(fmu, parameters, instance_name=f"motor{len(drivers)}")
        drivers.append(d)
        return d

    yield make
    for d in drivers:
        d.close()


def run(d: UnitDriver, h: float, n: int, inputs: dict | None = None,
        names=("shaft_out_phi", "shaft_out_w", "coil1_i", "coil2_i", "electromagnetic_torque",
               "housing_tz", "angular_momentum")) -> dict:
    """Take ``n`` steps of ``h`` with constant inputs; return time series (end of each step)."""
    out = {k: np.empty(n) for k in ("t",) + tuple(names)}
    for k in range(n):
        d.step(h, inputs if k == 0 else None)
        out["t"][k] = d.time
        for name in names:
            out[name][k] = d.get(name)
    return out


def held_rotor(motor, x: float, v1: float = 0.0, v2: float = 0.0, **params) -> UnitDriver:
    """Rotor held at electrical angle ``x`` (= Nr phi), coils settled at constant voltages.

    30 steps of 1 ms = 45 electrical time constants L/R: the current transient is down to
    e^-45, far below every tolerance here.
    """
    d = motor(rotor_inertia=HELD, initial_angle=x / NR, **params)
    for _ in range(30):
        d.step(1.0e-3, {"coil1_v": v1, "coil2_v": v2})
    # The rotor really is held: |T_em| <= 1.3 N.m on 1e6 kg.m2 for 30 ms moves it < 1e-9 rad.
    assert abs(d.get("shaft_out_phi") - x / NR) < 1.0e-8
    return d


def i_eff(i: float, isat: float) -> float:
    """Torque saturation law of docs/architecture.md section 4."""
    return isat * math.tanh(i / isat) if isat > 0.0 else i


def t_em_ref(phi, i1, i2, km=KM, isat=ISAT, td=TD, detent_phase=0.0):
    """Eq. of docs/architecture.md section 4 (no harmonics)."""
    x = NR * phi
    return (-km * i_eff(i1, isat) * math.sin(x) + km * i_eff(i2, isat) * math.cos(x)
            - td * math.sin(4.0 * x + detent_phase))


def test_defaults_are_datasheet(fmu):
    """Convention 2: every [motor] key of the datasheet is a parameter with the datasheet start."""
    sheet = tomllib.loads(DATASHEET.read_text())["motor"]
    md = {v.name: v for v in read_model_description(str(fmu)).modelVariables}
    for key, value in sheet.items():
        assert key in md and md[key].causality == "parameter", key
        # Exact: the start value is the datasheet number written out by repr.
        assert float(md[key].start) == float(value), key
    assert (sheet["rotor_teeth"], sheet["torque_constant"], sheet["resistance"]) == (NR, KM, R0)


# --- electromagnetic torque ---------------------------------------------------------
@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_holding_torque_is_km_times_i(motor, sign):
    """Coil 1 at I, detent off, no saturation: peak torque Km I at Nr phi = -/+ pi/2."""
    current = 0.5
    d = held_rotor(motor, -sign * math.pi / 2, v1=R0 * current, detent_torque=0.0,
                   saturation_current=0.0)
    # Steady current of a constant voltage: V/R (the RK4 fixed point of a linear ODE is the
    # exact equilibrium) less the back-EMF of the held rotor, which creeps at ~1e-8 rad/s:
    # ~6e-9 V = 4e-10 of V (measured 3.4e-10): 1e-9 relative.
    assert d.get("coil1_i") == pytest.approx(current, rel=1e-9)
    assert d.get("coil2_i") == pytest.approx(0.0, abs=1e-12)
    # Same current error; at the peak of sin the angle creep (< 5e-7 rad electrical) enters
    # squared: 1e-9.
    print(f"holding torque: {d.get('electromagnetic_torque') / (sign * KM * current) - 1:.1e}, "
          f"current {d.get('coil1_i') / current - 1:.1e}")
    assert d.get("electromagnetic_torque") == pytest.approx(sign * KM * current, rel=1e-9)


@pytest.mark.parametrize("i1, i2", [(0.5, 0.0), (0.0, 0.5), (0.4, -0.3), (1.5, 2.5)])
def test_static_torque_angle_curve(motor, i1, i2):
    """T_em = -Km i1e sin(Nr phi) + Km i2e cos(Nr phi) - Td sin(4 Nr phi), defaults (detent
    0.01 N.m, saturation 2 A), 12 angles over one electrical period."""
    worst = 0.0
    for k in range(12):
        x = -math.pi + (k + 0.25) * 2.0 * math.pi / 12
        d = held_rotor(motor, x, v1=R0 * i1, v2=R0 * i2)
        t_em = d.get("electromagnetic_torque")
        # Output consistency: T_em from the FMU's own reported angle and currents (pure
        # algebra, rounding only): 1e-12 of the torque scale Km * i_sat.
        ref_out = t_em_ref(d.get("shaft_out_phi"), d.get("coil1_i"), d.get("coil2_i"))
        assert t_em == pytest.approx(ref_out, abs=1e-12 * KM * ISAT)
        # Against the nominal currents V/R at the reported angle (the angle itself is checked
        # in held_rotor): currents settled to e^-45, off V/R by the creep back-EMF (4e-10, see
        # test_holding_torque_is_km_times_i): 1e-9 of the scale.
        ref = t_em_ref(d.get("shaft_out_phi"), i1, i2)
        worst = max(worst, abs(t_em - ref) / (KM * ISAT))
        assert t_em == pytest.approx(ref, abs=1e-9 * KM * ISAT)
    print(f"torque-angle curve ({i1}, {i2}) A: worst {worst:.1e} of Km i_sat")


@pytest.mark.parametrize("current", [0.5, 2.0, 4.0, 6.0])
def test_torque_saturation_law(motor, current):
    """Peak torque at high current follows Km i_sat tanh(i / i_sat) (i_sat = 2 A)."""
    d = held_rotor(motor, -math.pi / 2, v1=R0 * current, detent_torque=0.0)
    assert d.get("coil1_i") == pytest.approx(current, rel=1e-9)  # current itself not saturated
    expected = KM * ISAT * math.tanh(current / ISAT)
    print(f"saturation {current} A: {d.get('electromagnetic_torque') / expected - 1:.1e}")
    # Settled current and peak angle as in test_holding_torque_is_km_times_i: 1e-9.
    assert d.get("electromagnetic_torque") == pytest.approx(expected, rel=1e-9)
    if current >= 4.0:  # saturation really acts: at 6 A the torque is 3 times below Km I
        assert d.get("electromagnetic_torque") < 0.5 * KM * current


@pytest.mark.parametrize("delta_t", [50.0, -30.0])
def test_temperature_dependence(motor, delta_t):
    """R = R0 (1 + aR dT) sets the steady current V/R; Km = Km0 (1 + aK dT) the torque."""
    voltage = 15.0
    d = held_rotor(motor, -math.pi / 2, v1=voltage, detent_torque=0.0, saturation_current=0.0,
                   temperature=T_REF + delta_t)
    r_t = R0 * (1.0 + ALPHA_R * delta_t)
    km_t = KM * (1.0 + ALPHA_K * delta_t)
    i = d.get("coil1_i")
    # Same reasoning as the holding torque: 1e-9 relative.
    print(f"temperature {delta_t:+} K: current {i * r_t / voltage - 1:.1e}, "
          f"Km {d.get('electromagnetic_torque') / i / km_t - 1:.1e}")
    assert i == pytest.approx(voltage / r_t, rel=1e-9)
    assert d.get("electromagnetic_torque") / i == pytest.approx(km_t, rel=1e-9)
    # The effect is far larger than the tolerance (dT = 50 K: R +20 %, Km -2 %).
    assert abs(i - voltage / R0) > 0.05 * voltage / R0


# --- back-EMF -----------------------------------------------------------------------
@pytest.mark.parametrize("w0, temperature", [(2.0, 20.0), (-3.0, 20.0), (10.0, 20.0), (2.0, 70.0)])
def test_back_emf_constant(motor, w0, temperature):
    """Rotor coasting at w, coils shorted (v = 0): L di/dt + R i = -e, e1 = -Ke w sin(Nr phi).

    Steady state: i1 = (Ke w / |Z|) sin(x - d), i2 = -(Ke w / |Z|) cos(x - d) with x = Nr phi,
    |Z| = sqrt(R^2 + (Nr w L)^2), d = atan(Nr w L / R).  The speed is imposed by a 1e6 kg.m2
    rotor given its speed by one impulse of shaft_out_tau; a least-squares fit of the currents
    on sin x, cos x gives Ke (must equal Km(T)) and the phase lag d.
    """
    h = 2.0e-4
    d = motor(rotor_inertia=HELD, detent_torque=0.0, hysteresis_torque=0.0, viscous_damping=0.0,
              temperature=temperature)
    d.step(h, {"shaft_out_tau": -HELD * w0 / h})  # impulse: w = w0 at the end of this step
    s = run(d, h, 1500, {"shaft_out_tau": 0.0})
    m = s["t"] > 0.03  # 45 electrical time constants after the impulse: transient gone
    w = s["shaft_out_w"][m]
    assert np.ptp(w) < 1e-7 * abs(w0)  # the speed is constant (electrical drag / 1e6 kg.m2)
    w = float(w.mean())
    r_t = R0 * (1.0 + ALPHA_R * (temperature - T_REF))
    km_t = KM * (1.0 + ALPHA_K * (temperature - T_REF))
    omega_e = NR * w
    z = math.hypot(r_t, omega_e * L0)
    lag = math.atan(omega_e * L0 / r_t)
    x = NR * s["shaft_out_phi"][m]
    basis = np.column_stack([np.sin(x), np.cos(x)])
    c1, res1, *_ = np.linalg.lstsq(basis, s["coil1_i"][m], rcond=None)
    c2, res2, *_ = np.linalg.lstsq(basis, s["coil2_i"][m], rcond=None)
    c1 = c1 * z / w  # = Ke (cos d, -sin d)
    c2 = c2 * z / w  # = -Ke (sin d, cos d)
    ke1, lag1 = math.hypot(*c1), math.atan2(-c1[1], c1[0])
    ke2, lag2 = math.hypot(*c2), math.atan2(-c2[0], -c2[1])
    print(f"back-EMF w={w0} T={temperature}: Ke/Km-1 = {ke1 / km_t - 1:.2e}, {ke2 / km_t - 1:.2e}; "
          f"lag error {lag1 - lag:.1e} rad")
    # Brief: 0.5 %.  Observed <= 1e-5 (RK4 truncation of the forced response, dt R/L <= 0.5,
    # Nr w dt <= 0.1); 1e-4 keeps a factor 10.  Phase to 1e-4 rad for the same reason.
    assert ke1 == pytest.approx(km_t, rel=1e-4)
    assert ke2 == pytest.approx(km_t, rel=1e-4)
    assert lag1 == pytest.approx(lag, abs=1e-4)
    assert lag2 == pytest.approx(lag, abs=1e-4)
    # The currents are pure sinusoids of Nr phi (no harmonics, no offset): fit residual tiny.
    amp = km_t * abs(w) / z
    for res in (res1, res2):
        assert math.sqrt(float(res[0]) / m.sum()) < 1e-4 * amp


# --- coil current step response -----------------------------------------------------
@pytest.mark.parametrize("coil", [1, 2])
def test_current_step_response(motor, coil):
    """Held rotor at phi = 0, voltage step V: i(t) = V/R (1 - exp(-t R / L))."""
    voltage, h = 15.0, 1.0e-5
    d = motor(rotor_inertia=HELD)
    s = run(d, h, 700, {f"coil{coil}_v": voltage})
    t, i = s["t"], s[f"coil{coil}_i"]
    tau_ref = L0 / R0
    i_inf = voltage / R0
    # Whole curve against the closed form: RK4 with dt R/L = 0.015, local error ~ x^5/120
    # ~ 6e-12: 1e-8 of the final value.
    assert np.max(np.abs(i - i_inf * (1.0 - np.exp(-t / tau_ref)))) < 1e-8 * i_inf
    # Time constant from a log-linear fit over 0 .. 7 tau.
    y = 1.0 - i / i_inf
    m = y > 1e-3
    tau_fit = -1.0 / np.polyfit(t[m], np.log(y[m]), 1)[0]
    # 63.2 % crossing, linear interpolation between samples (h = tau / 67: the chord error of
    # the exponential is < (h/tau)^2 / 8 ~ 3e-5 of tau).
    k = int(np.argmax(i >= i_inf * (1.0 - math.exp(-1.0))))
    target = i_inf * (1.0 - math.exp(-1.0))
    t63 = t[k - 1] + (t[k] - t[k - 1]) * (target - i[k - 1]) / (i[k] - i[k - 1])
    print(f"coil {coil}: tau fit {tau_fit / tau_ref - 1:.1e}, 63 % crossing {t63 / tau_ref - 1:.1e}")
    # Brief: 1 %.  Fit: RK4 error 1e-11, 1e-6 is generous; crossing: chord error above, 1e-4.
    assert tau_fit == pytest.approx(tau_ref, rel=1e-6)
    assert t63 == pytest.approx(tau_ref, rel=1e-4)
    other = 2 if coil == 1 else 1
    assert np.max(np.abs(s[f"coil{other}_i"])) < 1e-12  # no cross-talk between the phases


# --- detent torque and torque-angle harmonics ---------------------------------------
def dft(samples: np.ndarray) -> np.ndarray:
    """c_K of samples g(x_k), x_k = 2 pi k / N, with g = sum A_K sin(K x + p_K):
    returns A_K exp(i p_K) for K = 0 .. N/2 - 1 (index K)."""
    n = len(samples)
    x = 2.0 * math.pi * np.arange(n) / n
    ks = np.arange(n // 2)
    c = (2.0 / n) * np.exp(-1j * np.outer(ks, x)) @ samples
    return 1j * c


@pytest.mark.parametrize("td, phase", [(TD, 0.0), (0.004, 0.7)])
def test_detent_torque_amplitude_and_phase(motor, td, phase):
    """Coils unpowered: T_em = -Td sin(4 Nr phi + detent_phase); 16 angles over one detent
    period 2 pi / (4 Nr), read from the initial outputs and after one step."""
    n = 16
    g = np.empty(n)
    for k in range(n):
        xd = 2.0 * math.pi * k / n  # detent angle 4 Nr phi
        d = motor(rotor_inertia=HELD, initial_angle=xd / (4 * NR), detent_torque=td,
                  detent_phase=phase)
        t0 = d.get("electromagnetic_torque")  # published by initialisation
        d.step(1.0e-3)
        # The held rotor creeps by ~5e-15 rad and induces ~1e-13 A: 1e-10 of Td.
        assert d.get("electromagnetic_torque") == pytest.approx(t0, abs=1e-10 * td)
        assert abs(d.get("coil1_i")) < 1e-12 and abs(d.get("coil2_i")) < 1e-12
        g[k] = -t0
    c = dft(g)
    print(f"detent: amplitude {abs(c[1]) / td - 1:.1e}, phase {np.angle(c[1]) - phase:.1e}")
    # Pure algebra on exact angles: rounding only, 1e-12.
    assert abs(c[1]) == pytest.approx(td, rel=1e-12)
    assert np.angle(c[1]) == pytest.approx(phase, abs=1e-12)
    assert np.max(np.abs(np.delete(c, 1))) < 1e-12 * td  # no other harmonic, no offset


def test_negative_detent_amplitude_is_a_phase_shift(motor):
    """Td < 0 is Td > 0 with detent_phase + pi: a free rotor with coils unpowered moves the same
    (bit-for-bit up to the rounding of sin(x + pi)).  (The sub-step rule took sqrt(4 Nr Td / Jr)
    and failed on the first step with Td < 0.)"""
    runs = []
    for td, phase in ((-TD, 0.3), (TD, 0.3 + math.pi)):
        d = motor(detent_torque=td, detent_phase=phase, initial_angle=0.2 / (4 * NR))
        runs.append(run(d, 1.0e-4, 200, names=("shaft_out_phi", "electromagnetic_torque")))
    for name in ("shaft_out_phi", "electromagnetic_torque"):
        scale = np.max(np.abs(runs[1][name]))
        assert scale > 0.0
        # Only the rounding of sin(x + pi) vs -sin(x) differs: 1e-12 of the signal.
        assert np.max(np.abs(runs[0][name] - runs[1][name])) < 1e-12 * scale


HARMONICS = {2: (0.05, 0.4), 3: (0.08, -1.1), 4: (0.03, 2.0)}


def test_torque_harmonics_shape_the_curve(motor):
    """Module docstring: T_em = Km [i1 f1(x) + i2 f2(x)], f1(x) = -[sin x + sum_K h_K
    sin(K x + p_K)], f2(x) = f1(x - pi/2); coil 1 alone, then coil 2 alone, 16 angles over
    one electrical period; a DFT recovers (h_K, p_K)."""
    current = 0.5
    params = dict(detent_torque=0.0, saturation_current=0.0)
    for k, (hk, pk) in HARMONICS.items():
        params[f"torque_harmonic_{k}"] = hk
        params[f"torque_harmonic_{k}_phase"] = pk
    n = 16
    t1 = np.empty(n)
    t2 = np.empty(n)
    for k in range(n):
        x = 2.0 * math.pi * k / n
        t1[k] = held_rotor(motor, x, v1=R0 * current, **params).get("electromagnetic_torque")
        t2[k] = held_rotor(motor, x, v2=R0 * current, **params).get("electromagnetic_torque")
    c = dft(-t1 / (KM * current))
    print(f"harmonics: |c1|-1 = {abs(c[1]) - 1:.1e}; " + ", ".join(
        f"h{k} {abs(c[k]) - hk:.1e} p{k} {np.angle(c[k]) - pk:.1e}" for k, (hk, pk) in HARMONICS.items())
        + f"; coil 2 shift {np.max(np.abs(t2 - np.roll(t1, 4))) / (KM * current):.1e}")
    # Tolerance: the current is settled (e^-45) and the rotor drift (< 1e-9 rad) times the
    # curve's slope Nr (1 + sum K h_K) ~ 70 gives < 1e-7 of the normalised torque: 1e-6.
    assert abs(c[1]) == pytest.approx(1.0, abs=1e-6)
    assert np.angle(c[1]) == pytest.approx(0.0, abs=1e-6)
    for k, (hk, pk) in HARMONICS.items():
        assert abs(c[k]) == pytest.approx(hk, abs=1e-6), k
        assert np.angle(c[k]) == pytest.approx(pk, abs=1e-6 / hk), k
    assert np.max(np.abs(c[5:])) < 1e-6 and abs(c[0]) < 1e-6
    # Coil 2's curve is coil 1's shifted by a full step (pi/2 = 4 grid points): same 1e-6.
    assert np.max(np.abs(t2 - np.roll(t1, 4))) < 1e-6 * KM * current


# --- hysteresis drag (Dahl element) -------------------------------------------------
def test_hysteresis_drag_sliding(motor):
    """Constant drive -shaft_out_tau = T against hysteresis + viscous drag (Km = 0, detent 0:
    the mechanical drags alone): steady speed w with T = Tmh sgn(w) + bm w."""
    bm = 2.0e-3
    points = []
    for drive in (3e-3, 5e-3, -3e-3, -5e-3):
        d = motor(torque_constant=0.0, detent_torque=0.0, viscous_damping=bm)
        s = run(d, 1.0e-3, 150, {"shaft_out_tau": -drive})  # 30 time constants J/bm
        w = s["shaft_out_w"][-1]
        assert np.ptp(s["shaft_out_w"][-20:]) < 1e-9 * abs(w)  # steady
        points.append((w, drive))
        # Steady state reached to e^-30; the Dahl bristle is at its sliding level Tmh/sigma:
        # drag balances the drive to 1e-9 of Tmh.
        print(f"sliding drive {drive}: drag error {(TMH * math.copysign(1.0, w) + bm * w - drive) / TMH:.1e} Tmh")
        assert TMH * math.copysign(1.0, w) + bm * w == pytest.approx(drive, abs=1e-9 * TMH)
    w = np.array([p[0] for p in points])
    drive = np.array([p[1] for p in points])
    slope, intercept = np.polyfit(w[w > 0], drive[w > 0], 1)
    assert slope == pytest.approx(bm, rel=1e-6) and intercept == pytest.approx(TMH, rel=1e-6)


def test_drag_with_electrical_damping(motor):
    """Default motor, coils shorted, detent 0: the back-EMF currents add the two-phase drag
    Km^2 w R / (R^2 + (Nr w L)^2) (constant in steady state) to Tmh sgn(w) + bm w."""
    for drive in (5e-3, -8e-3):
        d = motor(detent_torque=0.0, saturation_current=0.0)
        s = run(d, 1.0e-3, 100, {"shaft_out_tau": -drive})  # mechanical tau ~ 0.8 ms
        w = s["shaft_out_w"][-1]
        drag = (TMH * math.copysign(1.0, w) + BM * w
                + KM**2 * w * R0 / (R0**2 + (NR * w * L0) ** 2))
        # Steady state to e^-100; RK4 error of the slow (Nr w = 25 rad/s) current ripple
        # < 1e-9: 1e-7 relative.
        print(f"electrical drag drive {drive}: w = {w:.4f} rad/s, error {drag / drive - 1:.1e}")
        assert drag == pytest.approx(drive, rel=1e-7)
        assert abs(w) > 0.2  # really sliding


def test_hysteresis_presliding_dahl_curve(motor):
    """Drive below Tmh applied slowly (raised cosine over 0.5 s) from rest: the rotor sticks at
    the Dahl presliding angle phi = -(Tmh/sigma) ln(1 - T/Tmh); no chatter, smooth torque."""
    h, t_ramp = 1.0e-4, 0.5
    for frac in (0.5, -0.8):
        drive = frac * TMH
        d = motor(torque_constant=0.0, detent_torque=0.0)
        n = int(round((t_ramp + 0.1) / h))
        w = np.empty(n)
        htz = np.empty(n)
        phis = np.empty(n)
        for k in range(n):
            ramp = 0.5 - 0.5 * math.cos(math.pi * min(d.time / t_ramp, 1.0))
            d.step(h, {"shaft_out_tau": -drive * ramp})
            w[k] = d.get("shaft_out_w")
            htz[k] = d.get("housing_tz")
            phis[k] = d.get("shaft_out_phi")
        phi = d.get("shaft_out_phi")
        phi_ref = -math.copysign(TMH / SIGMA_H, frac) * math.log(1.0 - abs(frac))
        print(f"presliding {frac}: phi/phi_ref - 1 = {phi / phi_ref - 1:.1e}")
        # Quasi-static error, measured to fall as 1/t_ramp^2 (inertia and small-loop ratcheting
        # of the Dahl element): 5e-4 (T = 0.5 Tmh) and 2.2e-3 (0.8 Tmh) at 0.5 s: 5e-3.
        assert phi == pytest.approx(phi_ref, rel=5e-3)
        late = slice(n - 1000, n)  # the 0.1 s hold
        # Stuck: over the hold the angle changes by < 1 % of phi_ref (a rotor sliding at only
        # 1e-3 rad/s would move 1.4 phi_ref); the residual ringing is ~1e-5 rad/s.
        assert np.ptp(phis[late]) < 1e-2 * abs(phi_ref)
        # Smooth reaction: housing torque = drive to 1e-3 Tmh, no step-to-step sign flips of w.
        assert np.max(np.abs(htz[late] - drive)) < 1e-3 * TMH
        flips = np.flatnonzero(np.diff(np.sign(w[late])) != 0)
        assert np.all(np.diff(flips) > 10) if len(flips) > 1 else True


def test_hysteresis_standstill_step_load_no_chatter(motor):
    """Step drive below Tmh: the rotor overshoots into presliding, then rings down to rest
    (bounded angle, exponentially decaying ringing, no step-to-step velocity reversal)."""
    h = 1.0e-4
    for frac in (0.5, -0.8):
        drive = frac * TMH
        d = motor(torque_constant=0.0, detent_torque=0.0)
        s = run(d, h, 6000, {"shaft_out_tau": -drive})
        w, phi, htz = s["shaft_out_w"], s["shaft_out_phi"], s["housing_tz"]
        # Bounded: the bristle deflection never exceeds Tmh/sigma = 1e-4 rad; the rotor's angle
        # stays within 20 of it (measured: 4.9 and 10.4 for the overshoot of a step load).
        assert np.max(np.abs(phi)) < 20.0 * TMH / SIGMA_H
        # Rings down: the viscous term alone removes energy at bm/(2 Jr) = 10 1/s, the Dahl
        # loops only add loss, so the speed amplitude falls by at least e^-1 = 0.37 per 0.1 s
        # window (measured 0.36); a limit cycle or chatter would hold it up.  0.4 allows for
        # the window sampling of the peak.
        amp = [np.max(np.abs(w[k:k + 1000])) for k in range(1000, 6000, 1000)]
        print(f"step load {frac}: ringing amplitude per 0.1 s " + " ".join(f"{a:.1e}" for a in amp))
        assert all(b < 0.4 * a for a, b in zip(amp, amp[1:], strict=False))
        # Housing reaction bounded by drive + Tmh at all times, = drive at the end (1e-3 Tmh).
        assert np.max(np.abs(htz)) < abs(drive) + TMH
        assert np.max(np.abs(htz[5000:] - drive)) < 1e-3 * TMH
        # Chatter would reverse w every step or two; the stick ringing reverses it every half
        # period (>= 1.5 ms = 15 steps, reversal stiffness up to 2 sigma).
        flips = np.flatnonzero(np.diff(np.sign(w)) != 0)
        assert len(flips) > 0 and np.min(np.diff(flips)) > 10


def test_smooth_friction_model_creeps_without_limit_cycle(motor):
    """friction_model = 1 (tanh law, for monolithic references): below Tmh the rotor creeps at
    the w solving T = Tmh tanh(w / v_s) + bm w, steadily.  (Before the sub-step rule included
    the slope Tmh / (v_s Jr) of this law, RK4 ran unstable here and settled in a limit cycle
    between 3e-3 and 4e-2 rad/s.)"""
    vs = 1.0e-3
    for frac in (0.5, -0.8):
        drive = frac * TMH
        d = motor(torque_constant=0.0, detent_torque=0.0, friction_model=1, smooth_velocity=vs)
        s = run(d, 1.0e-3, 300, {"shaft_out_tau": -drive})
        # Newton on T = Tmh tanh(w/vs) + bm w.
        w_ref = vs * math.atanh(frac)
        for _ in range(50):
            f = TMH * math.tanh(w_ref / vs) + BM * w_ref - drive
            w_ref -= f / (TMH / vs / math.cosh(w_ref / vs) ** 2 + BM)
        # Steady state to exp(-300 ms * bm/J ... ) ~ e^-60; RK4 at its fixed point: 1e-8.
        print(f"smooth creep {frac}: w = {s['shaft_out_w'][-1]:.4e}, error {s['shaft_out_w'][-1] / w_ref - 1:.1e}")
        assert s["shaft_out_w"][-1] == pytest.approx(w_ref, rel=1e-8)
        assert np.ptp(s["shaft_out_w"][-100:]) < 1e-9 * abs(w_ref)


def test_smooth_friction_through_velocity_reversals(motor):
    """friction_model = 1, rotor released high in a detent well (Km = 0, Td = 0.01 N.m, detent
    angle 1.5 rad, Tmh = 5e-4 N.m): it swings through w = 0 six times (peak 2.8 rad/s), where
    the tanh law is stiff (Tmh / (v_s Jr) = 5e4 1/s).  Macro steps 1e-4 and 1e-3 s against a
    1e-6 s reference: the sub-step rule must see the reversal coming (it bounds the speeds
    reachable within the step; with the slope taken at the start-of-step speed only, the error
    was 5e-4 - 1.4e-3 of the swing)."""
    params = dict(torque_constant=0.0, friction_model=1, hysteresis_torque=5e-4,
                  initial_angle=1.5 / (4 * NR))
    names = ("shaft_out_phi", "shaft_out_w")
    ref = run(motor(**params), 1.0e-6, 50000, names=names)
    assert np.count_nonzero(np.diff(np.sign(ref["shaft_out_w"])) != 0) >= 5
    swing = np.ptp(ref["shaft_out_phi"])
    w_peak = np.max(np.abs(ref["shaft_out_w"]))
    for h in (1.0e-4, 1.0e-3):
        s = run(motor(**params), h, int(round(0.05 / h)), names=names)
        stride = int(round(h / 1.0e-6))
        phi_err = np.max(np.abs(s["shaft_out_phi"] - ref["shaft_out_phi"][stride - 1::stride]))
        w_err = np.max(np.abs(s["shaft_out_w"] - ref["shaft_out_w"][stride - 1::stride]))
        print(f"smooth reversals h={h}: phi error {phi_err / swing:.1e} of swing, "
              f"w error {w_err / w_peak:.1e} of peak")
        # Measured 1.7e-5 - 1.9e-5 (angle) and 3.1e-5 - 3.7e-5 (speed): tolerances 2e-4 and
        # 3e-4, below what the start-of-step slope alone gives (5.5e-4, 1.2e-3).
        assert phi_err < 2e-4 * swing
        assert w_err < 3e-4 * w_peak


# --- rotor dynamics -----------------------------------------------------------------
def crossing_frequency(t: np.ndarray, y: np.ndarray) -> float:
    """Angular frequency from the upward zero crossings of y (linear interpolation, then a
    least-squares line through the crossing times)."""
    k = np.flatnonzero((y[:-1] <= 0.0) & (y[1:] > 0.0))
    tc = t[k] + (t[k + 1] - t[k]) * (-y[k]) / (y[k + 1] - y[k])
    assert len(tc) >= 5
    return 2.0 * math.pi / np.polyfit(np.arange(len(tc)), tc, 1)[0]


@pytest.mark.parametrize("isat", [0.0, ISAT])
def test_free_rotor_oscillates_at_mechanical_frequency(motor, isat):
    """Coil 1 at I = 1 A, rotor released at Nr phi = 0.01 rad: omega = sqrt(Nr Km i_e / Jr).

    Detent, hysteresis and viscous damping off.  The back-EMF loop through coil 2 stiffens
    and damps the motion by ~Km^2/L; to measure the mechanical frequency alone, R, L and V are
    scaled by 1e4 (same L/R, same I): coupling ~ Km^2 / (2 L Nr Km I) = 3e-5.
    """
    current = 1.0
    scale = 1.0e4
    d = motor(resistance=R0 * scale, inductance=L0 * scale, detent_torque=0.0,
              hysteresis_torque=0.0, viscous_damping=0.0, saturation_current=isat,
              initial_angle=0.01 / NR)
    s = run(d, 2.0e-5, 6000, {"coil1_v": R0 * scale * current}, names=("shaft_out_phi",))
    m = s["t"] > 0.02  # 30 L/R: coil current established
    omega = crossing_frequency(s["t"][m], s["shaft_out_phi"][m])
    omega_ref = math.sqrt(NR * KM * i_eff(current, isat) / JR)
    print(f"free rotor isat={isat}: omega/omega_ref - 1 = {omega / omega_ref - 1:.1e}")
    # Brief: 1 %.  Coupling 3e-5, amplitude effect (x0^2/16 ~ 6e-6), RK4 phase error at
    # omega dt = 0.035 (~1e-9 per step), crossing interpolation ~1e-6: 2e-4.
    assert omega == pytest.approx(omega_ref, rel=2e-4)


def test_free_rotor_with_back_emf_loop_matches_linearised_model(motor):
    """Same release with the datasheet coil (R = 30 Ohm, L = 20 mH): the back-EMF loop of coil 2
    (L di2/dt = -R i2 - Km w, torque Km i2) stiffens the rotor from 1732 to 2066 rad/s and damps
    it.  Reference: the oscillatory eigenvalue of the linearised (phi, w, i2) system."""
    current = 1.0
    d = motor(detent_torque=0.0, hysteresis_torque=0.0, viscous_damping=0.0,
              saturation_current=0.0, initial_angle=0.01 / NR)
    s = run(d, 1.0e-5, 3000, {"coil1_v": R0 * current}, names=("shaft_out_phi",))
    m = s["t"] > 0.01  # coil-1 current and the real pole (-1041 1/s) settled
    omega = crossing_frequency(s["t"][m], s["shaft_out_phi"][m])
    k = NR * KM * current
    a = np.array([[0.0, 1.0, 0.0], [-k / JR, 0.0, KM / JR], [0.0, -KM / L0, -R0 / L0]])
    omega_ref = float(np.max(np.linalg.eigvals(a).imag))
    print(f"coupled rotor: omega {omega:.3f}, eigenvalue {omega_ref:.3f}, "
          f"mechanical {math.sqrt(k / JR):.3f}")
    # RK4 at omega dt = 0.02 and amplitude 6e-4 rad (linearisation ~1e-7): 1e-5.
    assert omega == pytest.approx(omega_ref, rel=1e-5)
    assert omega > 1.15 * math.sqrt(k / JR)  # the coupling is really there


def test_substep_rule_small_rotor_inertia(motor):
    """Sub-step rule: a light rotor (Jr = 1e-7, electromechanical coupling Km/sqrt(L Jr) =
    1.3e4 1/s) at macro steps 1e-4 and 1e-3 s matches a 1e-6 s reference.  (Without the
    coupling term in ``_rate`` the 1e-3 s run was unstable: speed error 15 rad/s.)"""
    params = dict(rotor_inertia=1.0e-7, initial_angle=0.2 / NR, detent_torque=0.0,
                  hysteresis_torque=0.0)
    inputs = {"coil1_v": 15.0}
    ref = run(motor(**params), 1.0e-6, 10000, inputs, names=("shaft_out_phi", "shaft_out_w"))
    swing = np.ptp(ref["shaft_out_phi"])
    w_peak = np.max(np.abs(ref["shaft_out_w"]))
    for h in (1.0e-4, 1.0e-3):
        n = int(round(0.01 / h))
        s = run(motor(**params), h, n, inputs, names=("shaft_out_phi", "shaft_out_w"))
        stride = int(round(h / 1.0e-6))
        phi_err = np.max(np.abs(s["shaft_out_phi"] - ref["shaft_out_phi"][stride - 1::stride]))
        w_err = np.max(np.abs(s["shaft_out_w"] - ref["shaft_out_w"][stride - 1::stride]))
        print(f"substeps h={h}: phi error {phi_err / swing:.1e} of swing, "
              f"w error {w_err / w_peak:.1e} of peak")
        # RK4 at rate dt <= 0.5 over a strongly damped transient: measured 3e-4 and 2e-3;
        # tolerances 2e-3 (angle) and 1 % (speed).  An unstable run is off by > 100 %.
        assert phi_err < 2e-3 * swing
        assert w_err < 1e-2 * w_peak


# --- momentum bookkeeping -----------------------------------------------------------
def sade_like_inputs(t: float) -> dict:
    theta = 2.0 * math.pi * 40.0 * t
    return {"coil1_v": 18.0 * math.cos(theta), "coil2_v": 18.0 * math.sin(theta),
            "shaft_out_tau": 3e-3 * math.sin(2.0 * math.pi * 55.0 * t) + 1e-3}


def test_momentum_bookkeeping(motor):
    """sum_k housing_tz_k h = -(H_end - H_0) - sum_k shaft_out_tau_k h (convention 8), with
    every effect on (defaults: detent, hysteresis, saturation) and a rotating drive."""
    h = 1.0e-4
    d = motor()
    h0 = d.get("angular_momentum")
    assert h0 == 0.0 and d.get("housing_tz") == 0.0
    sum_tz = sum_tau = scale = 0.0
    for _ in range(2000):
        inputs = sade_like_inputs(d.time)
        d.step(h, inputs)
        sum_tz += d.get("housing_tz") * h
        sum_tau += inputs["shaft_out_tau"] * h
        scale += abs(d.get("housing_tz") * h) + abs(inputs["shaft_out_tau"] * h)
    dh = d.get("angular_momentum") - h0
    print(f"momentum: rotor turned {d.get('shaft_out_phi'):.3f} rad, residual "
          f"{abs(sum_tz + dh + sum_tau) / scale:.1e} of the gross impulse")
    assert abs(d.get("shaft_out_phi")) > 0.5  # the rotor really turned (about 32 full steps)
    # Exact by construction up to rounding: 2000 steps x 1e-16: 1e-12 of the gross impulse.
    assert abs(sum_tz + dh + sum_tau) < 1e-12 * scale


def test_housing_torque_is_stator_reaction(motor):
    """housing_tz (step average) = -(T_em - bm w) averaged over the step (no hysteresis):
    trapezoid of the published T_em and w, h = 1e-5 s."""
    h = 1.0e-5
    d = motor(hysteresis_torque=0.0)
    t_prev, w_prev = d.get("electromagnetic_torque"), d.get("shaft_out_w")
    err = peak = 0.0
    for _ in range(5000):
        d.step(h, sade_like_inputs(d.time))
        t_em, w = d.get("electromagnetic_torque"), d.get("shaft_out_w")
        ref = -0.5 * ((t_em - BM * w) + (t_prev - BM * w_prev))
        err = max(err, abs(d.get("housing_tz") - ref))
        peak = max(peak, abs(ref))
        t_prev, w_prev = t_em, w
    # Trapezoid error ~ h^2/12 |T''| ~ (omega h)^2/12 T with omega ~ 2e3 1/s: 3e-5 of the peak;
    # the torque reverses within steps as the rotor rings: 1e-3 of the peak.
    print(f"housing_tz vs -(T_em - bm w): max error {err / peak:.1e} of the peak {peak:.3f} N.m")
    assert peak > 0.02
    assert err < 1e-3 * peak


# --- parameter validation -----------------------------------------------------------
@pytest.mark.parametrize("params", [
    {"inductance": 0.0},
    {"inductance": -0.02},
    {"rotor_inertia": 0.0},
    {"rotor_inertia": float("nan")},
    {"resistance": 0.0},
    {"temperature": -300.0},  # R(T) = R0 (1 + aR dT) < 0
    {"rotor_teeth": 0},
    {"friction_model": 2},
    {"saturation_current": -1.0},
    {"viscous_damping": -1e-4},
    {"hysteresis_torque": -1e-3},
    {"hysteresis_stiffness": 0.0},
    {"friction_model": 1, "smooth_velocity": 0.0},
])
def test_bad_parameters_fail_initialisation(fmu, params, tmp_path):
    """initialize() validates: exitInitializationMode returns an error status.

    Each case runs in a fresh interpreter: pythonfmu 0.7.0 leaves the embedded interpreter in
    a broken state after an exception in exitInitializationMode (the GIL state taken for the
    call is not released on the error path), and two such failures in one pytest process make
    the next garbage collection segfault.
    """
    proc = subprocess.run([sys.executable, "-c", _INIT_PROBE, str(fmu), json.dumps(params),
                           str(tmp_path)],
                          capture_output=True, text=True, timeout=60)
    lines = [x for x in proc.stdout.splitlines() if x.startswith("RESULT ")]
    assert lines, f"probe died: rc={proc.returncode}\n{proc.stdout}\n{proc.stderr}"
    result = lines[-1][len("RESULT "):]
    assert result.startswith("raised") and "ExitInitializationMode" in result, result
    # The unit's error message (FMU log, printed by fmpy) names the offending parameter.
    log = [x for x in proc.stdout.splitlines() if x.startswith("[ERROR] StepperMotor:")]
    assert log and any(name in log[0] for name in params), proc.stdout


_INIT_PROBE = """
import json, os, sys
from fmpy import extract, read_model_description
from fmpy.fmi2 import FMU2Slave
fmu, params, tmp = sys.argv[1], json.loads(sys.argv[2]), sys.argv[3]
md = read_model_description(fmu)
refs = {v.name: v for v in md.modelVariables}
extract(fmu, tmp)
slave = FMU2Slave(guid=md.guid, unzipDirectory=tmp,
                  modelIdentifier=md.coSimulation.modelIdentifier, instanceName="bad")
slave.instantiate(loggingOn=True)  # fmpy prints the FMU log on stdout
slave.setupExperiment(startTime=0.0)
slave.enterInitializationMode()
for name, value in params.items():
    v = refs[name]
    if v.type == "Integer":
        slave.setInteger([v.valueReference], [int(value)])
    else:
        slave.setReal([v.valueReference], [float(value)])
try:
    slave.exitInitializationMode()
    result = "accepted"
except Exception as exc:
    result = "raised " + str(exc)
print("RESULT " + result, flush=True)
os._exit(0)  # the interpreter may be broken now (see the test); pytest removes tmp
"""


def test_valid_edge_parameters_accepted(motor):
    """Effects switched off (amplitude 0) are valid, including the stiffness of an absent
    hysteresis and the velocity scale of an unused smooth law."""
    d = motor(hysteresis_torque=0.0, hysteresis_stiffness=0.0, saturation_current=0.0,
              detent_torque=0.0, torque_constant=0.0, smooth_velocity=0.0, viscous_damping=0.0)
    d.step(1e-4, {"coil1_v": 1.0})
    assert d.get("coil1_i") > 0.0
