"""HarmonicDrive unit: physics against analytic results (docs/physics/harmonic_drive.md).

Every tolerance is justified next to its assertion.  Datasheet values (CSF-17 class, 1:160):
K = 1.4e4 N.m/rad, c = 5 N.m.s/rad, J_o = 2e-3 kg.m2, so the output mode is at
sqrt(K/J_o) = 2646 rad/s with decay rate c/(2 J_o) = 1250 1/s: after 0.05 s a transient has
decayed by exp(-62), far below any tolerance used here.
"""

from __future__ import annotations

import math
import tomllib
from pathlib import Path

import pytest
from fmpy import read_model_description
from fmpy.fmi1 import FMICallException
from unit_driver import UnitDriver

DATASHEET = Path(__file__).resolve().parents[1] / "scenarios" / "params" / "septa24_nominal.toml"  # datasheet
HD = tomllib.loads(DATASHEET.read_text())["harmonic_drive"]
N = HD["ratio"]
K = HD["stiffness"]
C = HD["structural_damping"]
J = HD["output_inertia"]

NO_FRICTION = {"input_bearing_coulomb": 0.0, "input_bearing_viscous": 0.0, "mesh_static": 0.0,
               "mesh_coulomb": 0.0, "mesh_viscous": 0.0, "output_bearing_coulomb": 0.0,
               "output_bearing_viscous": 0.0}
INPUTS = ("shaft_in_phi", "shaft_in_w", "shaft_out_tau")
OUTPUTS = ("shaft_in_tau", "shaft_out_phi", "shaft_out_w", "housing_tz", "flexspline_torque",
           "deflection", "angular_momentum")
TAU_IN, PHI_O, W_O, HOUSING, T_FS, DEFL, MOMENTUM = range(7)


@pytest.fixture(scope="module")
def fmu(build_fmu):
    return build_fmu("HarmonicDrive")


class Run:
    """Fast stepping through fmpy's raw calls: inputs (phi, w, tau) in, all outputs out."""

    def __init__(self, fmu_path, parameters=None, **start_inputs):
        self.d = UnitDriver(fmu_path, {**(parameters or {}), **start_inputs})
        self.f = self.d.fmu
        self.in_vr = [self.d.vars[n].valueReference for n in INPUTS]
        self.out_vr = [self.d.vars[n].valueReference for n in OUTPUTS]
        self.t = 0.0

    def out(self):
        return self.f.getReal(self.out_vr)

    def step(self, h, phi, w, tau):
        self.f.setReal(self.in_vr, [phi, w, tau])
        self.f.doStep(currentCommunicationPoint=self.t, communicationStepSize=h)
        self.t += h
        return self.f.getReal(self.out_vr)

    def hold(self, h, n, phi, w, tau):
        """n steps at constant WG speed w from angle phi (phi advanced exactly); last outputs."""
        y = None
        for _ in range(n):
            y = self.step(h, phi, w, tau)
            phi += w * h
        return y, phi

    def close(self):
        self.d.close()


def piecewise_deflection(torque: float) -> float:
    """Analytic inverse of the odd piecewise K1/K2/K3 curve (datasheet values)."""
    k1, k2, k3 = HD["stiffness_k1"], HD["stiffness_k2"], HD["stiffness_k3"]
    t1, t2 = HD["torque_t1"], HD["torque_t2"]
    a = abs(torque)
    if a <= t1:
        d = a / k1
    elif a <= t2:
        d = t1 / k1 + (a - t1) / k2
    else:
        d = t1 / k1 + (t2 - t1) / k2 + (a - t2) / k3
    return math.copysign(d, torque)


# --- interface -----------------------------------------------------------------------------
def test_interface_and_datasheet_parameters(fmu):
    md = read_model_description(str(fmu))
    v = {x.name: x for x in md.modelVariables}
    for name, value in HD.items():
        assert v[name].causality == "parameter", name
        # Exact: the start value is the datasheet literal (integer/float round trip).
        if isinstance(value, int):
            assert v[name].type == "Integer" and int(v[name].start) == value, name
        else:
            assert v[name].type == "Real" and float(v[name].start) == value, name
    assert {v[n].causality for n in INPUTS} == {"input"}
    assert {v[n].causality for n in OUTPUTS} == {"output"}
    assert v["stiffness_model"].type == v["friction_model"].type == "Integer"
    # No direct feed-through: every output depends on states only.
    assert all(not o.dependencies for o in md.outputs)
    assert v["housing_tz"].unit == "N.m" and v["angular_momentum"].unit == "N.m.s"


# --- compliance ----------------------------------------------------------------------------
@pytest.mark.parametrize("torque", [5.0, -3.0])
def test_static_linear_stiffness(fmu, torque):
    r = Run(fmu, NO_FRICTION)
    y, _ = r.hold(1e-4, 500, 0.0, 0.0, torque)  # 0.05 s: transient down by exp(-62)
    r.close()
    k_meas = torque / y[DEFL]
    # The settled RK4 equilibrium is the exact static solution T = K delta (a fixed point of the
    # integrator): only rounding and the exp(-62) transient remain.  1e-6 is 5000x stricter than
    # the 0.5 % specification and still far above rounding (1e-16 relative).
    assert abs(k_meas - K) / K < 1e-6
    assert abs(y[T_FS] - torque) < 1e-6 * abs(torque)
    # The torque reflected to the wave generator is T/N; the circular spline reacts the rest.
    assert abs(y[TAU_IN] - torque / N) < 1e-6 * abs(torque / N)
    assert abs(y[HOUSING] - (torque / N - torque)) < 1e-6 * abs(torque)
    assert abs(y[PHI_O] + torque / K) < 1e-6 * abs(torque / K)


def test_piecewise_stiffness_curve(fmu):
    r = Run(fmu, {**NO_FRICTION, "stiffness_model": 1})
    results = []
    for torque in (2.0, 8.0, 20.0, -2.0, -8.0, -20.0):  # below t1, between, above t2, both signs
        y, _ = r.hold(1e-4, 500, 0.0, 0.0, torque)  # path-independent (no friction, no hysteresis)
        results.append((torque, y[DEFL]))
    r.close()
    for torque, defl in results:
        # Same argument as the linear case: settled equilibrium = analytic curve to rounding
        # (the slowest transient, on K1, decays as exp(-62) over 0.05 s).
        assert abs(defl - piecewise_deflection(torque)) < 1e-6 * abs(piecewise_deflection(torque))


@pytest.mark.parametrize("torque", [5.0, -5.0])
def test_backlash_adds_half_width_to_deflection(fmu, torque):
    b = 1.0e-4
    r = Run(fmu, {**NO_FRICTION, "backlash": b})
    y, _ = r.hold(1e-4, 500, 0.0, 0.0, torque)
    r.close()
    # Dead zone of total width b: in contact delta = sign(T) (b/2 + |T|/K); settled, exact.
    expected = math.copysign(0.5 * b + abs(torque) / K, torque)
    assert abs(y[DEFL] - expected) < 1e-6 * abs(expected)


# --- kinematics and steady torque balance --------------------------------------------------
@pytest.mark.parametrize("ratio", [160, 50])
def test_speed_ratio(fmu, ratio):
    w_wg = 10.0
    r = Run(fmu, {**NO_FRICTION, "ratio": ratio})
    y, phi = r.hold(1e-4, 500, 0.0, w_wg, 0.0)
    r.close()
    # Without friction or load the steady flexspline torque is 0, so w_o = w/N exactly once the
    # start transient (exp(-62) after 0.05 s) is gone; 1e-6 relative is the specification.
    assert abs(y[W_O] - w_wg / ratio) < 1e-6 * w_wg / ratio
    assert abs(y[DEFL]) < 1e-6 * w_wg / ratio * 0.05  # no steady deflection (1e-6 of the travel)
    assert abs(y[PHI_O] - phi / ratio) < 1e-9


@pytest.mark.parametrize("friction_model", [0, 1])
def test_steady_torque_balance_with_friction(fmu, friction_model):
    w_wg, tau = 10.0, 1.0
    r = Run(fmu, {"friction_model": friction_model})
    y, _ = r.hold(1e-4, 1000, 0.0, w_wg, tau)
    r.close()
    w_o = w_wg / N
    t_fs = tau + HD["output_bearing_coulomb"] + HD["output_bearing_viscous"] * w_o
    # At w = 10 rad/s the Stribeck term is exp(-(10/0.02)^2) = 0 and tanh(w/v_smooth) = 1 to
    # double precision, so both friction laws slide at the Coulomb + viscous levels.
    t_in = (t_fs / N + HD["input_bearing_coulomb"] + HD["mesh_coulomb"]
            + (HD["input_bearing_viscous"] + HD["mesh_viscous"]) * w_wg)
    # Settled steady sliding is a fixed point of RK4 (output bristle) and of the exact bristle
    # update (input): 1e-9 relative is rounding plus the exp(-125) transient, with margin.
    assert abs(y[W_O] - w_o) < 1e-9 * w_o
    assert abs(y[T_FS] - t_fs) < 1e-9 * t_fs
    assert abs(y[DEFL] - t_fs / K) < 1e-9 * t_fs / K
    assert abs(y[TAU_IN] - t_in) < 1e-9 * t_in
    # Steady state: the housing takes what comes in minus what goes out.
    assert abs(y[HOUSING] - (t_in - tau)) < 1e-9 * tau


# --- friction ------------------------------------------------------------------------------
def test_input_friction_breakaway_and_sliding_levels(fmu):
    # Spring and damper off: T_fs = 0, so shaft_in_tau is the input-side friction alone.
    p = {"stiffness": 0.0, "structural_damping": 0.0, "output_bearing_coulomb": 0.0,
         "output_bearing_viscous": 0.0}
    r = Run(fmu, p)
    h, phi, w, peak = 1e-3, 0.0, 0.0, 0.0
    for _ in range(10000):  # 10 s ramp at 1e-3 rad/s2 from rest: 0 -> 0.01 rad/s
        w += 1e-3 * h
        y = r.step(h, phi, w, 0.0)
        phi += w * h
        peak = max(peak, y[TAU_IN])
    levels = {}
    for v in (0.2, 20.0, -0.2, -20.0):  # hold long enough for >= 400 presliding displacements
        y, phi = r.hold(h, 500, phi, v, 0.0)
        levels[v] = y[TAU_IN]
    r.close()
    f_static = HD["input_bearing_coulomb"] + HD["mesh_static"]
    # Quasi-static ramp: the peak is g(v) at the speed where the bristles have crossed ~8
    # presliding lengths (v ~ 2e-3 rad/s, exp(-(v/vs)^2) = 0.99): about 0.2 % below the static
    # level.  2 % is the specification and excludes a missing bearing (20 %) or Coulomb-only
    # mesh (20 %).
    assert abs(peak - f_static) < 0.02 * f_static
    assert peak <= f_static * (1.0 + 1e-12)  # LuGre without bristle damping never overshoots
    for v, level in levels.items():
        g = (HD["mesh_coulomb"] + (HD["mesh_static"] - HD["mesh_coulomb"])
             * math.exp(-(v / HD["mesh_stribeck_velocity"]) ** 2))
        expected = math.copysign(HD["input_bearing_coulomb"] + g, v) \
            + (HD["input_bearing_viscous"] + HD["mesh_viscous"]) * v
        # Exact bristle update at constant speed: the steady level is reached to exp(-400).
        assert abs(level - expected) < 1e-9 * abs(expected), v


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_output_bearing_breakaway(fmu, sign):
    fc, pre = HD["output_bearing_coulomb"], 1.0e-5
    p = {"stiffness": 0.0, "structural_damping": 0.0, "output_presliding": pre}
    r = Run(fmu, p)
    h, rate = 1e-3, 3e-3  # load ramp 3e-3 N.m/s: quasi-static (J/b = 0.01 s, bristle period 5 ms)
    tau, slip_tau, phi_at_90 = 0.0, None, None
    for _ in range(12000):  # up to 1.2 Fc
        tau += rate * h
        y = r.step(h, 0.0, 0.0, -sign * tau)  # the load drags the free output in +sign
        if phi_at_90 is None and tau >= 0.9 * fc:
            phi_at_90 = sign * y[PHI_O]
        if slip_tau is None and sign * y[PHI_O] > 10.0 * pre:
            slip_tau = tau
            break
    r.close()
    # Stick: at 0.9 Fc the presliding displacement is pre ln(10) = 2.3 pre (LuGre, no Stribeck).
    assert 0.0 < phi_at_90 < 3.0 * pre
    # Slip: 10 presliding lengths are passed just above Fc (viscous creep adds ~1 % of Fc at
    # this ramp rate); 5 % is the specification.
    assert slip_tau is not None and abs(slip_tau - fc) < 0.05 * fc


@pytest.mark.parametrize("w_amp", [0.0, 1e-3])
def test_no_chatter_at_standstill(fmu, w_amp):
    # h = 1e-4, datasheet friction (LuGre), output load 0.01 N.m at 5 Hz (below the 0.03 N.m
    # breakaway); optionally a WG dither of 1e-3 rad/s that reverses 10 times per second.
    r = Run(fmu)
    h, amp, om = 1e-4, 0.01, 2.0 * math.pi * 5.0
    phi, hist = 0.0, []
    for k in range(4000):
        t = k * h
        w = w_amp * math.cos(om * t)
        hist.append(r.step(h, phi, w, amp * math.sin(om * (t + h))))
        phi += w * h
    r.close()
    tail = hist[500:]  # after 0.05 s: the start transient is below exp(-62)
    share = max(abs(y[T_FS]) for y in tail) / amp
    if w_amp == 0.0:
        # Bounded: the flexspline and the output bearing bristle (presliding, sigma0 = Fc/1e-5 =
        # 3000 N.m/rad) share the load as parallel springs, the flexspline taking K/(K + sigma0)
        # = 82 %; 2 % covers the quasi-static approximation (5 Hz << 420 Hz mode) and the small
        # bristle nonlinearity at 1/3 of the breakaway load.
        assert abs(share - K / (K + HD["output_bearing_coulomb"] / 1e-5)) < 0.02
    else:
        # The dither adds K x (1e-3/om)/N = 2.8e-3 N.m of imposed deflection at most.
        assert share < 1.0 + K * w_amp / om / N / amp
    assert max(abs(y[TAU_IN]) for y in tail) <= amp / N + 2.5e-3 + 1e-12  # + input static level
    for idx in (T_FS, TAU_IN, HOUSING):
        d2 = max(abs(tail[i + 1][idx] - 2.0 * tail[i][idx] + tail[i - 1][idx])
                 for i in range(1, len(tail) - 1))
        # A smooth 5 Hz response has second differences <= amp (om h)^2 = 1e-7 N.m; chatter would
        # jump by friction levels (5e-4..3e-2 N.m) from step to step.  1e-6 N.m separates them.
        assert d2 < 1e-6, (OUTPUTS[idx], d2)


# --- momentum bookkeeping (conventions rule 8) ---------------------------------------------
def test_exact_momentum_bookkeeping(fmu):
    p = {"kinematic_error_1x": 5e-5, "kinematic_error_2x": 1e-4, "kinematic_error_1x_phase": 0.4,
         "stiffness_hysteresis": 0.2, "backlash": 2e-5, "load_inertia": 0.5, "bearing_ripple": 1e-3,
         "stiffness_model": 1}
    r = Run(fmu, p)
    steps = (1e-4, 2.5e-4, 5e-4)  # variable communication step
    t, phi = 0.0, 0.0
    received_minus_delivered, housing = 0.0, 0.0
    y = r.out()
    h0 = y[MOMENTUM]
    scale = 0.0
    for k in range(2000):
        h = steps[k % 3]
        w = 30.0 * math.sin(2.0 * math.pi * 3.0 * t)  # reversing WG motion
        tau = 0.5 + 2.0 * math.sin(2.0 * math.pi * 7.0 * t)
        received = y[TAU_IN]  # own shaft_in_tau at step start = what the motor applies
        y = r.step(h, phi, w, tau)
        received_minus_delivered += (received - tau) * h
        housing += y[HOUSING] * h
        scale += abs(y[HOUSING] * h) + abs(received * h) + abs(tau * h)
        phi += w * h
        t += h
        # The published momentum belongs to the whole output body (flexspline + load).
        assert abs(y[MOMENTUM] - (J + 0.5) * y[W_O]) <= 1e-15 * abs(y[MOMENTUM])
    r.close()
    dH = y[MOMENTUM] - h0
    # Rule 8: integral of housing_tz = received - delivered - dH, exact by construction up to
    # rounding of 2000 sums (~1e-16 each relative to the summed magnitudes): 1e-12 of the scale.
    assert abs(housing - (received_minus_delivered - dH)) < 1e-12 * scale
    assert abs(dH) > 1e-3 * scale  # the check is not vacuous: the body really gained momentum


# --- kinematic error -----------------------------------------------------------------------
def test_kinematic_error_tracking_and_torque_reflection(fmu):
    a1, p1, a2, p2 = 5e-5, 0.3, 1e-4, 1.1
    theta0, phi0, w_wg = 0.01, 0.7, 5.0
    p = {**NO_FRICTION, "kinematic_error_1x": a1, "kinematic_error_1x_phase": p1,
         "kinematic_error_2x": a2, "kinematic_error_2x_phase": p2, "initial_output_angle": theta0}

    def theta_k(x):
        return x / N + theta0 + a1 * math.sin(x + p1) + a2 * math.sin(2.0 * x + p2)

    def gear(x):
        return 1.0 / N + a1 * math.cos(x + p1) + 2.0 * a2 * math.cos(2.0 * x + p2)

    h = 1e-3
    for tau in (0.0, 2.0):
        r = Run(fmu, p, shaft_in_phi=phi0)
        y0 = r.out()
        # Starts on the kinematic curve: zero deflection, output at theta_k(phi_wg(0)).
        assert y0[DEFL] == 0.0 and abs(y0[PHI_O] - theta_k(phi0)) < 1e-15
        phi, err, refl, t_in = phi0, 0.0, 0.0, []
        for k in range(2000):  # 2 s, phi_wg sweeps 10 rad (1.6 WG turns)
            y = r.step(h, phi, w_wg, tau)
            phi += w_wg * h
            if k >= 50:
                err = max(err, abs(y[PHI_O] - (theta_k(phi) - tau / K)))
                t_in.append(y[TAU_IN])
            refl = max(refl, abs(y[TAU_IN] - y[T_FS] * gear(phi)))
        r.close()
        # Output follows theta_k - T/K with a quasi-static lag J theta_k''/K <= 2e-9 rad (theta_k''
        # <= w^2 (a1 + 4 a2) = 0.011 rad/s2); 1e-7 rad is 0.1 % of a2 and 50x the lag, while a
        # model without KE would be off by a2 = 1e-4.
        assert err < 1e-7, err
        # Energy-consistent reflection T_wg = T_fs d(theta_k)/d(phi_wg) (friction off): exact.
        assert refl < 1e-12 * max(tau, 1e-3) / N
    # Under 2 N.m the reflected torque T/N is modulated by N (a1 cos + 2 a2 cos): peak-to-peak
    # up to 2 N (a1 + 2 a2) = 8 % over 1.6 WG turns; at least 4 % must show.
    assert (max(t_in) - min(t_in)) / (2.0 / N) > 0.04


# --- hysteresis ----------------------------------------------------------------------------
def _loop_width(fmu, t_hyst):
    """Torque width of the T_fs(delta) loop at delta = 0 under a triangular load (10 N.m, 4 s).

    The load is held over each step (a staircase of 5e-3 N.m steps at h = 5e-4 s).  Each stair
    rings the lightly damped output mode; with coarser stairs (0.02 N.m at h = 2e-3 s) the ringing
    reverses the deflection and the rate-independent Dahl element no longer saturates (a true
    property of the staircase excitation, documented in docs/physics/harmonic_drive.md).
    """
    r = Run(fmu, {**NO_FRICTION, "stiffness_hysteresis": t_hyst})
    h, amp, period = 5e-4, 10.0, 4.0
    n = int(round(1.1 * period / h))  # virgin load to +amp, down crossing, -amp, up crossing
    prev, up, down = None, [], []
    for k in range(n):
        t = (k + 1) * h
        x = (t / period) % 1.0
        tau = amp * (4.0 * x if x < 0.25 else 2.0 - 4.0 * x if x < 0.75 else 4.0 * x - 4.0)
        y = r.step(h, 0.0, 0.0, tau)
        if prev is not None and t > 0.3 * period and prev[DEFL] * y[DEFL] < 0.0:
            s = prev[DEFL] / (prev[DEFL] - y[DEFL])  # linear interpolation to delta = 0
            torque = prev[T_FS] + s * (y[T_FS] - prev[T_FS])
            (up if y[DEFL] > prev[DEFL] else down).append(torque)
        prev = y
    r.close()
    assert len(up) == 1 and len(down) == 1
    return up[0] - down[0]


def test_hysteresis_loop_width(fmu):
    t_hyst = 0.5
    w_on = _loop_width(fmu, t_hyst)
    w_off = _loop_width(fmu, 0.0)
    # Without hysteresis the loop is only the damping c ddelta/dt ~ c (dT/dt)/K = 3.6e-3 N.m per
    # branch (sampled on the stairs): a small fraction of the hysteresis width.
    assert abs(w_off) < 0.02 * 2.0 * t_hyst
    # At delta = 0 the Dahl element is saturated (exp(-k_h 6.8e-4/T_hyst) = exp(-19) after the
    # reversal), where the dynamics are those of the plain spring shifted by +-T_hyst, so the
    # difference of the two loops is 2 T_hyst whatever the damping and stairs contribute.
    # 0.5 % covers the interpolation across one step and the residual saturation term.
    assert abs((w_on - w_off) - 2.0 * t_hyst) < 0.005 * 2.0 * t_hyst


# --- FMU state and parameter checks --------------------------------------------------------
def test_state_rollback_replays_exactly(fmu):
    p = {"kinematic_error_2x": 1e-4, "stiffness_hysteresis": 0.2, "bearing_ripple": 1e-3}
    r = Run(fmu, p)
    r.hold(1e-4, 200, 0.0, 2.0, 0.3)
    state, t_saved = r.f.getFMUstate(), r.t
    first, _ = r.hold(1e-4, 200, 0.04, -3.0, -0.1)
    r.hold(1e-4, 50, 1.0, 7.0, 0.5)  # wander off
    r.f.setFMUstate(state)
    r.t = t_saved
    again, _ = r.hold(1e-4, 200, 0.04, -3.0, -0.1)
    r.f.freeFMUstate(state)
    r.close()
    assert again == first  # bitwise: every internal state (bristles, hysteresis) is restored


@pytest.mark.parametrize("bad", [{"output_inertia": 0.0}, {"ratio": 0}, {"stiffness_model": 2},
                                 {"friction_model": 3}, {"input_presliding": 0.0},
                                 {"stiffness_model": 1, "torque_t1": 20.0}, {"stiffness": -1.0}])
def test_invalid_parameters_fail_initialisation(fmu, bad):
    # initialize() calls self.fail(): fmi2ExitInitializationMode returns fmi2Error.  The failed
    # instance is deliberately not freed (unloading the pythonfmu library while the exception
    # still references the slave crashes the interpreter at garbage collection).
    with pytest.raises(FMICallException, match="ExitInitializationMode"):
        UnitDriver(fmu, bad)
