"""Physics of the breadboard hardware emulator (cosim.testbench.emulator).

The emulator is a monolithic model written independently of the FMUs; these tests check it
against conservation laws, kinematics, analytic resonances and the facility chain, that every
modelling choice is well-posed in the three drive modes, and that it is the same physical system
as the FMU model without being the same model.
"""

from __future__ import annotations

import ast
import math
import tomllib
from pathlib import Path

import numpy as np
import pytest
from scipy.optimize import least_squares

from cosim.analysis.records import read_record
from cosim.analysis.spectra import amplitude_spectrum, band_rms, noise_floor, power_spectral_density
from cosim.testbench import (
    EmulatedFacility,
    Facility,
    ModellingChoices,
    TestPoint,
    emulate,
    emulate_record,
    make_record,
)
from cosim.testbench import emulator as emu
from cosim.testbench.emulator_core import maxwell_design

NR, RATIO = 50, 160
PARAMS = tomllib.loads(emu.PARAMS_FILE.read_text())


def _line(f, a, f0, half=3):
    """Largest flat-top bin within +-half bins of f0 (a line's amplitude wherever it falls)."""
    i = int(np.argmin(np.abs(f - f0)))
    return float(a[i - half:i + half + 1].max())


def _spectrum(path):
    rec = read_record(path, require_sidecar=True)  # the measured format, validated
    return amplitude_spectrum(rec.channels["Tz"], rec.fs)


def _output_speed(point, choices=None):
    """Mean output speed (rad/s) after settling: output-angle slope over whole electrical periods."""
    t, _, st = emulate(point, choices=choices, return_states=True)
    i0 = int(round(point.drive_time / (t[1] - t[0])))
    i1 = i0 + int(round(point.duration / (t[1] - t[0])))
    return (st["phi_output"][i1] - st["phi_output"][i0]) / (t[i1] - t[i0])


# --- conservation and kinematics ----------------------------------------------------------
@pytest.mark.parametrize("integrator, tol, min_ratio", [("rk4", 1e-4, 3.0), ("rk2", 5e-3, 3.0),
                                                        ("semi_implicit_euler", 0.1, 1.7)])
def test_momentum_balance(integrator, tol, min_ratio):
    """integral Tz dt = -(H_end - H_0), H = Jr w_r + J_o w_o, over 0.5 s from rest.

    Tz is the point sum of the reactions at each state (not a momentum difference), so the balance
    holds to the accuracy of the trapezoidal quadrature of the samples and of the scheme: second
    order for rk4 / rk2 (the error must fall by >= 3 when the step is halved; measured 3.9 and 4.2),
    first order for the symplectic Euler (>= 1.7; measured 2.0).  Measured relative errors at
    20 kHz: rk4 2.4e-5, rk2 1.1e-3, semi-implicit Euler 3.5e-2 (tolerances about 4x above).
    """
    errs = []
    for rate in (20000.0, 40000.0):
        t, tz, st = emulate(TestPoint(drive_time=0.0, duration=0.45),
                            choices=ModellingChoices(integrator=integrator, rate_hz=rate), return_states=True)
        h = st["momentum"]
        errs.append(abs(np.trapezoid(tz, t) + h[-1] - h[0]) / abs(h[-1] - h[0]))
    assert errs[0] < tol, errs
    assert errs[0] / errs[1] > min_ratio, errs


def test_momentum_balance_with_every_effect():
    """The balance does not depend on the physics: every hidden effect, brush noise, Karnopp
    friction and the loss-factor damping on, at 120 full steps/s, 8 microsteps.  Measured 4.6e-4 of
    the momentum change, against 3.9e-4 for the nominal hardware at the same point (the trapezoidal
    quadrature of the 960 Hz microstep content, second order in the step): the effects add nothing
    beyond the quadrature error."""
    hidden = {"sade.offset_coil1": 0.01, "sade.gain_error_coil2": 0.05, "motor.torque_harmonic_3": 0.03,
              "hd.kinematic_error_1x": 1e-4, "hd.kinematic_error_2x": 1e-4, "hd.bearing_ripple": 3e-3,
              "slip_ring.noise_rms": 0.02, "slip_ring.noise_bandwidth": 80.0}
    t, tz, st = emulate(TestPoint(step_rate=120.0, microsteps=8, drive_time=0.0, duration=0.45), hidden=hidden,
                        choices=ModellingChoices(friction_law="karnopp", damping_law="loss_factor"),
                        return_states=True, seed=3)
    h = st["momentum"]
    assert abs(np.trapezoid(tz, t) + h[-1] - h[0]) < 1.5e-3 * abs(h[-1] - h[0])


@pytest.mark.parametrize("mode, step_rate, microsteps, current, direction", [
    ("microstep", 50.0, 16, 0.4, 1), ("microstep", 20.0, 64, 0.2, 1), ("microstep", 200.0, 4, 0.5, -1),
    ("fullstep_current", 20.0, 1, 0.2, 1), ("fullstep_current", 200.0, 1, 0.5, 1),
    ("fullstep_voltage", 50.0, 1, 0.4, -1), ("fullstep_voltage", 200.0, 1, 0.4, 1)])
def test_output_speed_is_commanded(mode, step_rate, microsteps, current, direction):
    """Mean output speed = direction step_rate (pi/2) / Nr / ratio after 0.6 s, within 0.5 %
    (measured at most 7.9e-4: the start-up ringing of the output body, tau = 0.2 s)."""
    period = 4.0 / step_rate
    point = TestPoint(mode=mode, step_rate=step_rate, microsteps=microsteps, peak_current=current,
                      direction=direction, drive_time=0.6, duration=period * max(1, int(0.4 / period)))
    target = direction * step_rate * (math.pi / 2) / NR / RATIO
    assert _output_speed(point) == pytest.approx(target, rel=5e-3)


def _damped_frequency(t, tz, f0, fe=12.5, t0=0.15, t1=0.9):
    """Frequency (Hz) of the start-up ringing: Tz = sum of f_e harmonics + A exp(-s t) sin(2 pi f t + p)."""
    sel = (t >= t0) & (t < t1)
    t, y = t[sel][::5], tz[sel][::5]
    lines = np.column_stack([np.ones_like(t)]
                            + [g(2 * np.pi * n * fe * t) for n in range(1, 41) for g in (np.cos, np.sin)])

    def residual(p):
        env = np.exp(-p[1] * (t - t0))
        d = np.column_stack([lines, env * np.cos(2 * np.pi * p[0] * t), env * np.sin(2 * np.pi * p[0] * t)])
        return d @ np.linalg.lstsq(d, y, rcond=None)[0] - y

    return least_squares(residual, [f0, 5.0], bounds=([0.8 * f0, 0.1], [1.2 * f0, 50.0])).x[0]


@pytest.mark.parametrize("stiffness_factor, damping_law", [(1.0, "viscous"), (0.9, "viscous"), (1.0, "loss_factor")])
def test_output_body_resonance(stiffness_factor, damping_law):
    """The start-up ringing of the output body is at sqrt(K_eff / J_o) / (2 pi): the flexspline K in
    series with the rotor's magnetic stiffness reflected through the gear, N^2 Nr Km i_e (i_e the
    saturated 0.4 A); 25.98 Hz nominal (26.58 Hz for K alone).  Within 0.5 % (measured -0.03 %,
    -0.17 % at 0.9 K, +0.02 % with the loss factor);
    the loss-factor law keeps the frequency (dynamic stiffness K at resonance)."""
    k = PARAMS["harmonic_drive"]["stiffness"] * stiffness_factor
    m = PARAMS["motor"]
    k_mag = NR * m["torque_constant"] * m["saturation_current"] * math.tanh(0.4 / m["saturation_current"])
    k_eff = 1.0 / (1.0 / k + 1.0 / (RATIO ** 2 * k_mag))
    f_expected = math.sqrt(k_eff / (PARAMS["harmonic_drive"]["output_inertia"] + 0.5)) / (2.0 * math.pi)
    t, tz = emulate(TestPoint(drive_time=0.0, duration=0.9), off_nominal={"hd.stiffness": stiffness_factor},
                    choices=ModellingChoices(damping_law=damping_law))
    assert _damped_frequency(t, tz, f_expected) == pytest.approx(f_expected, rel=5e-3)


def test_loss_factor_law():
    """Generalized Maxwell elements: loss factor eta flat over the band (<= 5 %, measured 3.2 %),
    equal to the viscous law at the resonance, eta K / w elsewhere (1/3 of c at 3 w_r); dynamic
    stiffness K at the resonance."""
    k, c, j = 1.4e4, 5.0, 0.502
    wr = math.sqrt(k / j)
    eta = c * wr / k
    k_par, elements, c_fast, ripple = maxwell_design(eta, k, wr / (2 * math.pi), 5e-5)
    assert ripple < 0.05

    def loss(w):  # imaginary part of the dynamic stiffness
        return sum(km * w * wm / (w * w + wm * wm) for km, wm in elements) + c_fast * w

    storage = k_par + sum(km * wr * wr / (wr * wr + wm * wm) for km, wm in elements)
    assert storage == pytest.approx(k, rel=1e-12)
    assert loss(wr) / wr == pytest.approx(c, rel=0.05)
    assert loss(3 * wr) / (3 * wr) == pytest.approx(c / 3, rel=0.05)


# --- hidden effects and facility -----------------------------------------------------------
def test_offset_line_is_linear_and_absent_without_offset(tmp_path):
    """sade.offset_coil1 puts a line at f_e = step_rate / 4 in Tz, proportional to the offset
    (8 and 16 mA: ratio 2 within 10 %, measured 2.011; 670 noise-floor amplitudes at 8 mA); without
    it the bin is at the floor (measured 0.9 floor amplitudes; limit 3)."""
    point = TestPoint(drive_time=1.0, duration=2.0)
    fe = point.step_rate / 4.0
    amp = {}
    for off in (0.0, 0.008, 0.016):
        f, a = _spectrum(emulate_record(tmp_path / f"off{off}", point, hidden={"sade.offset_coil1": off}))
        amp[off] = (_line(f, a, fe), float(noise_floor(a)[np.argmin(np.abs(f - fe))]))
    assert amp[0.016][0] / amp[0.008][0] == pytest.approx(2.0, rel=0.1)
    assert amp[0.008][0] > 100.0 * amp[0.008][1]
    assert amp[0.0][0] < 3.0 * amp[0.0][1]


def test_facility_tones_and_mount(tmp_path):
    """Tones of a pump on the floor appear at their frequency with their amplitude (flat-top,
    5 %; measured 0.2 %), from the facility and the argument alike; a 300 Hz mount (zeta 0.05)
    multiplies the full-step line by |H(4 f_e)| = 1.0284 (within 1 %; measured 1e-5)."""
    point = TestPoint(drive_time=1.0, duration=2.0)
    fac = EmulatedFacility(tones=((31.0, 5e-4, 0.3),))
    f, a = _spectrum(emulate_record(tmp_path / "tone", point, facility=fac, tones=((211.3, 2e-3, 1.0),)))
    assert _line(f, a, 31.0) == pytest.approx(5e-4, rel=0.05)
    assert _line(f, a, 211.3) == pytest.approx(2e-3, rel=0.05)
    f, a0 = _spectrum(emulate_record(tmp_path / "rigid", point, facility=Facility(noise_rms=0.0)))
    f, a1 = _spectrum(emulate_record(tmp_path / "mount", point,
                                     facility=Facility(noise_rms=0.0, mount_frequency=300.0, mount_damping=0.05)))
    r = 50.0 / 300.0
    gain = 1.0 / abs(complex(1.0 - r * r, 2.0 * 0.05 * r))
    assert _line(f, a1, 50.0) / _line(f, a0, 50.0) == pytest.approx(gain, rel=0.01)


def test_brush_noise_rms_and_corner():
    """First-order band-limited noise: rms within 3 % (measured 0.05 %; 1 % over seeds 0-5) and the
    -3 dB corner of a first-order fit of the Welch PSD over 1..1000 Hz within 6 % (measured 1.2 %;
    at most 2.3 % over seeds 0-5)."""
    rate, bw = 20000.0, 50.0
    x = np.asarray(emu.brush_noise(0.01, bw, rate, 1_000_000, seed=4))
    assert x.std() == pytest.approx(0.01, rel=0.03)
    f, p = power_spectral_density(x, rate, resolution=1.0)
    s = (f >= 1.0) & (f <= 1000.0)
    fit = least_squares(lambda q: np.log(p[s]) - q[0] + np.log1p((f[s] / q[1]) ** 2), [np.log(p[s][0]), 30.0])
    assert fit.x[1] == pytest.approx(bw, rel=0.06)


# --- the modelling choices -----------------------------------------------------------------
CHOICES = [("friction_law", v) for v in emu.LAWS] + [
    ("friction_regularisation", 1e-4), ("dac_full_scale_convention", "2^n"),
    ("dac_full_scale_convention", "offset_binary"), ("dac_rounding", "truncate"), ("damping_law", "loss_factor"),
    ("integrator", "rk2"), ("integrator", "semi_implicit_euler"), ("rate_hz", 40000.0), ("rate_hz", 10000.0),
    ("controller_rate_hz", 5000.0), ("pi_form", "positional"), ("stribeck_exponent", 2.0),
    ("anti_alias", "zero_phase"), ("anti_alias_order", 8), ("anti_alias_fraction", 0.25)]


@pytest.mark.parametrize("mode", ["microstep", "fullstep_current", "fullstep_voltage"])
@pytest.mark.parametrize("field, value", CHOICES)
def test_every_choice_runs(tmp_path, mode, field, value):
    """Each choice at 50 full steps/s in each mode: a finite, bounded record and the commanded
    output speed (5 %: short settling; measured at most 0.66 %)."""
    choices = ModellingChoices(**{field: value})
    point = TestPoint(mode=mode, drive_time=0.3, duration=0.16, microsteps=16)
    x = read_record(emulate_record(tmp_path / "r", point, choices=choices)).channels["Tz"]
    assert np.all(np.isfinite(x)) and np.max(np.abs(x)) < 20.0
    target = point.step_rate * (math.pi / 2) / NR / RATIO
    assert _output_speed(point, choices) == pytest.approx(target, rel=0.05)


@pytest.mark.parametrize("law", ["karnopp", "linear_saturated", "stribeck_exp"])
@pytest.mark.parametrize("mode", ["fullstep_current", "fullstep_voltage"])
def test_stick_laws_do_not_chatter(law, mode):
    """Full steps at 20 /s: rotor and output body reverse at every step.  The dry friction changes
    sign only with the velocity (one flip per reversal, none on its own: chatter would flip it at
    consecutive steps), and Tz carries no energy near the Nyquist rate of the fixed step."""
    point = TestPoint(mode=mode, step_rate=20.0, peak_current=0.2, drive_time=0.0, duration=0.5)
    t, tz, st = emulate(point, choices=ModellingChoices(friction_law=law), return_states=True)
    for w, fr in ((st["w_rotor"], st["friction_rotor"]), (st["w_output"], st["friction_output"])):
        sf = np.sign(np.where(np.abs(fr) < 1e-12, 0.0, fr))
        flips = np.flatnonzero(sf[1:] * sf[:-1] < 0)
        sw = np.sign(w)
        assert len(flips) <= np.sum(sw[1:] != sw[:-1]) + 1
        assert np.sum(np.diff(flips) == 1) <= 2
    f, p = power_spectral_density(tz, 1.0 / (t[1] - t[0]))
    assert p[f > 7000.0].sum() < 1e-5 * p.sum()


# --- parameters and independence ----------------------------------------------------------
def test_parameters_from_the_toml_and_key_errors():
    """Nominal values from scenarios/params, factors multiply them, hidden values set them, unknown
    or unmodelled keys are rejected by name."""
    p = emu.resolve_parameters(TestPoint(), {"hd.kinematic_error_2x": 1e-4},
                               {"hd.stiffness": 0.9, "motor.detent_torque": 1.15, "sade.peak_current": 1.02})
    assert p["hd.stiffness"] == pytest.approx(0.9 * PARAMS["harmonic_drive"]["stiffness"])
    assert p["motor.detent_torque"] == pytest.approx(1.15 * PARAMS["motor"]["detent_torque"])
    assert p["sade.peak_current"] == pytest.approx(1.02 * TestPoint().peak_current)
    assert p["hd.kinematic_error_2x"] == 1e-4 and p["slip_ring.coulomb"] == PARAMS["slip_ring"]["coulomb"]
    for hidden, off in (({"hd.backlash": 1e-4}, None), ({"motor.detent_torq": 0.01}, None),
                        (None, {"sade.mode": 2.0}), (None, {"hd.ratio": 1.1}), ({"plant.x": 1.0}, None)):
        key = next(iter(hidden or off))
        with pytest.raises(ValueError, match=key.replace(".", r"\.")):
            emu.resolve_parameters(TestPoint(), hidden, off)
    with pytest.raises(ValueError, match="friction_law"):
        ModellingChoices(friction_law="lugre")


def test_emulator_does_not_import_the_fmu_stack():
    """The emulator's own modules, and the record format they write through, import none of fmus_src,
    pythonfmu, fmpy, cosim.engine.master (nor the FMU-based generator)."""
    here = Path(emu.__file__).parent
    for name in ("emulator.py", "emulator_core.py", "record_io.py"):
        tree = ast.parse((here / name).read_text())
        mods = {a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
        mods |= {("." * n.level) + (n.module or "") for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)}
        bad = {m for m in mods if any(s in m for s in ("fmus_src", "pythonfmu", "fmpy", "master", "sada_physics",
                                                      "model_records"))}
        assert not bad, (name, bad)


def test_same_physical_system_as_the_fmu_model(tmp_path, all_fmus):
    """Emulator vs FMU model (make_record) at TestPoint(), no effect, no sensor noise.

    Same system: the band rms [0.2, 500] Hz and the full-step line 4 f_e agree within a factor 2.
    Different model: the records are not identical (nrmse of the time series > 0.3 %).  The sidecars
    are the same text.  Measured (emulator / FMU): rms 1.0007 (7.047e-2 / 7.043e-2 N.m), 4 f_e 1.0007
    (9.915e-2 / 9.908e-2 N.m), 2 f_e 1.088 (2.67e-5 / 2.46e-5 N.m), 1 f_e 1.06 (6e-8 N.m, the
    numerical floor: no line), nrmse 1.37 %; output-body resonance 25.98 Hz in both.
    """
    fac = Facility(noise_rms=0.0)
    p_fmu = make_record(tmp_path / "fmu", TestPoint(), facility=fac, fmu_dir=all_fmus)
    p_emu = emulate_record(tmp_path / "emu", TestPoint(), facility=fac)
    assert p_emu.with_suffix(".toml").read_text() == p_fmu.with_suffix(".toml").read_text()
    x_fmu = read_record(p_fmu).channels["Tz"]
    x_emu = read_record(p_emu).channels["Tz"]
    fs = fac.sampling_rate
    (f, a_emu), (_, a_fmu) = amplitude_spectrum(x_emu, fs), amplitude_spectrum(x_fmu, fs)
    (fp, p_emu), (_, p_fmu) = power_spectral_density(x_emu, fs), power_spectral_density(x_fmu, fs)
    rms_ratio = band_rms(fp, p_emu, 0.2, 500.0) / band_rms(fp, p_fmu, 0.2, 500.0)
    full_step_ratio = _line(f, a_emu, 50.0) / _line(f, a_fmu, 50.0)
    assert 0.5 < rms_ratio < 2.0
    assert 0.5 < full_step_ratio < 2.0
    assert np.sqrt(np.mean((x_emu - x_fmu) ** 2)) > 3e-3 * np.std(x_fmu)
