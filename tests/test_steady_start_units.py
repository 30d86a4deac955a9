"""Steady start of each unit (``initial_state = "steady"``, docs/physics/*.md "Steady start").

Each unit, started steady and driven by the inputs of its steady state, must hold that state: no
acceleration, no change of deflection, friction at its sliding level.  Datasheet values
(scenarios/params/septa24_nominal.toml) at the DoE operating point: 2.8 full steps/s (rotor
(pi/2) 2.8 / 50 = 0.088 rad/s, output 5.5e-4 rad/s), 0.4 A.
"""

from __future__ import annotations

import math
import tomllib
from pathlib import Path

import pytest
from unit_driver import UnitDriver

DATASHEET = tomllib.loads((Path(__file__).resolve().parents[1] / "scenarios" / "params"
                           / "septa24_nominal.toml").read_text())
MOTOR, HD, SR = DATASHEET["motor"], DATASHEET["harmonic_drive"], DATASHEET["slip_ring"]
N = HD["ratio"]
STEP_RATE, I_PEAK = 2.8, 0.4
W_ROTOR = 0.5 * math.pi * STEP_RATE / MOTOR["rotor_teeth"]  # rad/s (paper Eq. 3 over Nr)
W_OUT = W_ROTOR / N
H = 1.0e-4


def steps(d: UnitDriver, n: int, h: float, inputs) -> list[dict]:
    """``inputs(k)`` -> dict for step k; the outputs after every step."""
    out = []
    for k in range(n):
        d.step(h, inputs(k))
        out.append(d.outputs())
    return out


# --- SADE --------------------------------------------------------------------------------
def test_sade_steady_start_holds_the_reference(build_fmu):
    """The start sample is processed in initialisation with v = R i_ref (the coil's DC equilibrium).

    Closed around the exactly discretised RL coil of the datasheet started on the reference, the
    current stays on it to rounding until the first micro-step (5.6 ms), and follows each micro-step
    with the loop's first-order response; from rest it needs about 5 loop time constants (1.6 ms)."""
    r_coil, l_coil = MOTOR["resistance"], MOTOR["inductance"]
    a = math.exp(-r_coil * H / l_coil)
    d = UnitDriver(build_fmu("Sade"), {"initial_state": "steady", "step_rate": STEP_RATE,
                                       "peak_current": I_PEAK, "coil_resistance": r_coil})
    try:
        i_ref = d.get("coil1_i_ref")
        assert i_ref == pytest.approx(I_PEAK, abs=1e-3)  # 12-bit DAC: LSB 0.49 mA
        assert d.get("coil1_v") == pytest.approx(r_coil * i_ref, rel=1e-15)
        assert d.get("coil2_v") == 0.0
        i = i_ref
        for _ in range(50):  # 5 ms < first micro-step at 1 / (64 * 2.8) = 5.58 ms
            d.step(H, {"coil1_i": i, "coil2_i": 0.0})
            i = a * i + (1.0 - a) * d.get("coil1_v") / r_coil
            assert abs(i - i_ref) < 1e-12  # A: rounding of the exact recursion
    finally:
        d.close()


def test_sade_rejects_unknown_initial_state(build_fmu):
    import subprocess
    import sys

    code = (f"from unit_driver import UnitDriver\nfrom pathlib import Path\n"
            f"UnitDriver(Path({str(build_fmu('Sade'))!r}), {{'initial_state': 'moving'}})\n")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                       cwd=Path(__file__).parent, timeout=120)
    assert p.returncode != 0  # fresh interpreter: pythonfmu is unstable after a failed initialisation


# --- motor -------------------------------------------------------------------------------
@pytest.mark.parametrize("detent", [0.0, MOTOR["detent_torque"]])
def test_motor_steady_start_torque_balance(build_fmu, detent):
    """First step: currents from the held voltages (i = (v - e)/R), rotor at the load angle.

    Over a step of 1e-6 s the rotor turns w h = 8.8e-8 rad, which changes T_em by the holding
    stiffness Nr Km I times that (1.1e-6 N.m, 1.5e-4 of the torque): tolerance 1e-3 relative.
    The speed changes by (that torque error) h / Jr < 1e-7 rad/s."""
    tau = 5.0e-3  # N.m load at the wave generator
    v = MOTOR["resistance"] * I_PEAK
    d = UnitDriver(build_fmu("StepperMotor"), {"initial_state": "steady", "steady_speed": W_ROTOR,
                                               "detent_torque": detent})
    try:
        assert d.get("shaft_out_w") == W_ROTOR
        assert d.get("angular_momentum") == pytest.approx(MOTOR["rotor_inertia"] * W_ROTOR, rel=1e-15)
        h = 1.0e-6
        d.step(h, {"coil1_v": v, "coil2_v": 0.0, "shaft_out_tau": tau})
        t_need = tau + MOTOR["viscous_damping"] * W_ROTOR + MOTOR["hysteresis_torque"]  # Dahl sliding
        assert d.get("electromagnetic_torque") == pytest.approx(t_need, rel=1e-3)
        assert abs(d.get("shaft_out_w") - W_ROTOR) < 1e-7
        i1, i2 = d.get("coil1_i"), d.get("coil2_i")
        x = MOTOR["rotor_teeth"] * d.get("shaft_out_phi")
        km = MOTOR["torque_constant"]
        # coil DC equilibrium with the back-EMF of the turning rotor: e1 = -Km w sin x, e2 = Km w cos x
        assert i1 == pytest.approx((v + km * W_ROTOR * math.sin(x)) / MOTOR["resistance"], rel=1e-6)
        assert i2 == pytest.approx(-km * W_ROTOR * math.cos(x) / MOTOR["resistance"], rel=1e-3)
        if detent == 0.0:  # the rotor lags the current vector by asin(T / (Km |i_e|)) (saturation 2 A)
            i_sat = MOTOR["saturation_current"]
            i1e, i2e = i_sat * math.tanh(i1 / i_sat), i_sat * math.tanh(i2 / i_sat)
            lag = math.atan2(i2e, i1e) - x
            assert math.sin(lag) == pytest.approx(t_need / (km * math.hypot(i1e, i2e)), rel=1e-3)
    finally:
        d.close()


# --- Harmonic Drive ------------------------------------------------------------------------
@pytest.mark.parametrize("params", [{}, {"stiffness_model": 1, "stiffness_hysteresis": 0.02, "backlash": 1e-6}])
def test_harmonic_drive_steady_start_holds(build_fmu, params):
    """Output co-rotating at w_wg / N, flexspline carrying the sliding output-bearing friction and the
    load; WG torque T_fs / N + sliding input friction.  Held for 200 steps: the body does not
    accelerate (a state that is not the equilibrium would ring the 420 Hz output mode, 1e-3 of it
    per step); tolerances 1e-9 relative (rounding over the steps)."""
    tau = 0.05  # N.m downstream (the slip ring's friction)
    d = UnitDriver(build_fmu("HarmonicDrive"), {"initial_state": "steady", "steady_speed": W_ROTOR,
                                                "load_inertia": 2.0, "input_time_reference": 1.0, **params})
    try:
        assert d.get("shaft_out_w") == pytest.approx(W_OUT, rel=1e-15)
        rows = steps(d, 200, H, lambda k: {"shaft_in_phi": W_ROTOR * (k + 1) * H, "shaft_in_w": W_ROTOR,
                                           "shaft_out_tau": tau})
        t_fs = HD["output_bearing_coulomb"] + HD["output_bearing_viscous"] * W_OUT + tau
        g_mesh = HD["mesh_coulomb"] + (HD["mesh_static"] - HD["mesh_coulomb"]) * math.exp(
            -(W_ROTOR / HD["mesh_stribeck_velocity"]) ** 2)
        t_wg = t_fs / N + HD["input_bearing_coulomb"] + g_mesh + (
            HD["input_bearing_viscous"] + HD["mesh_viscous"]) * W_ROTOR
        for r in (rows[0], rows[-1]):
            assert r["shaft_out_w"] == pytest.approx(W_OUT, rel=1e-9)
            assert r["flexspline_torque"] == pytest.approx(t_fs, rel=1e-9)
            assert r["shaft_in_tau"] == pytest.approx(t_wg, rel=1e-9)
        if not params:
            assert rows[-1]["deflection"] == pytest.approx(t_fs / HD["stiffness"], rel=1e-9)
        assert rows[-1]["deflection"] == pytest.approx(rows[0]["deflection"], rel=1e-9)
    finally:
        d.close()


# --- slip ring and array -------------------------------------------------------------------
def test_slip_ring_steady_start_slides(build_fmu):
    """Published at initialisation (what the Harmonic Drive is charged in the first step): the
    sliding level Fc sgn(w) + b w, and it stays there (exact LuGre step at the held speed)."""
    d = UnitDriver(build_fmu("SlipRing"), {"initial_state": "steady", "steady_speed": W_OUT})
    try:
        f = SR["coulomb"] + SR["viscous"] * W_OUT
        assert d.get("friction_torque") == pytest.approx(f, rel=1e-12)
        rows = steps(d, 100, H, lambda k: {"shaft_in_w": W_OUT})
        assert rows[-1]["friction_torque"] == pytest.approx(f, rel=1e-12)
    finally:
        d.close()


@pytest.mark.parametrize("itr", [0.0, 1.0])
def test_solar_array_steady_start_co_rotates(build_fmu, itr):
    """Modal body at the root speed on the root angle: the root torque stays 0 (k * 1e-15 rad of
    rounding: below 1e-9 N.m) and the modal speed equals the root speed.  From rest the damper
    alone would take c w = 2.6e-3 N.m in the first step and ring the mode."""
    d = UnitDriver(build_fmu("SolarArray"), {"initial_state": "steady", "steady_speed": W_OUT,
                                             "input_time_reference": itr})
    try:
        assert d.get("modal_speed") == W_OUT and d.get("shaft_in_tau") == 0.0
        phi0 = 0.37  # rad: the root angle the chain reaches, unknown to the array at initialisation
        rows = steps(d, 2000, H, lambda k: {"shaft_in_phi": phi0 + W_OUT * (k + itr) * H, "shaft_in_w": W_OUT})
        assert max(abs(r["shaft_in_tau"]) for r in rows) < 1e-9
        assert rows[-1]["modal_speed"] == pytest.approx(W_OUT, rel=1e-9)
    finally:
        d.close()
