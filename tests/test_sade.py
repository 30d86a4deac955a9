"""Unit tests of the SADE FMU (drive electronics, docs/physics/sade.md).

Most tests run the reference at 100 full steps/s with a 10 kHz controller and a macro step
equal to the sample period (h = 1e-4 s), so sample k (t_s = k/10000) is processed in step k and
the quantiser index is an exact integer expression: n_k = floor(mu * 100 * k / 10000).
"""

from __future__ import annotations

import math
import tomllib
import zipfile
from ctypes import byref
from pathlib import Path
from xml.etree import ElementTree as ET

import pytest
from fmpy import extract, read_model_description
from fmpy.fmi1 import FMICallException
from fmpy.fmi2 import (
    FMU2Slave,
    calloc,
    fmi2CallbackAllocateMemoryTYPE,
    fmi2CallbackFreeMemoryTYPE,
    fmi2CallbackFunctions,
    fmi2CallbackLoggerTYPE,
    free,
)
from fmpy.logging import addLoggerProxy
from fmpy.validation import validate_fmu
from unit_driver import UnitDriver

H = 1.0e-4  # s, macro step = controller period
RATE = 10000.0  # Hz
SR = 100  # full steps per second used by the staircase tests
OUT = ("coil1_v", "coil2_v", "coil1_i_ref", "coil2_i_ref", "electrical_angle", "microstep_count")
L_COIL, R_COIL = 0.02, 30.0  # H, Ohm (datasheet motor)
KP, KI, VS = 63.0, 9.4e4, 28.0
DATASHEET = Path(__file__).resolve().parents[1] / "scenarios" / "params" / "septa24_nominal.toml"  # datasheet


@pytest.fixture(scope="module")
def fmu(build_fmu):
    return build_fmu("Sade")


def run(fmu, params, n, h=H, inputs=None, start_time=0.0):
    """Take n steps of h with constant inputs; return one tuple of OUT per step (values at t+h)."""
    d = UnitDriver(fmu, params, start_time=start_time)
    try:
        vrs = [d.vars[name].valueReference for name in OUT]
        rows = []
        for _ in range(n):
            d.step(h, inputs)
            rows.append(tuple(d.fmu.getReal(vrs)))
        return rows
    finally:
        d.close()


def col(rows, name):
    j = OUT.index(name)
    return [r[j] for r in rows]


# --------------------------------------------------------------------------------------------
def test_builds_validates_and_declares_interface(fmu):
    assert validate_fmu(str(fmu)) == []
    with zipfile.ZipFile(fmu) as zf:
        root = ET.fromstring(zf.read("modelDescription.xml"))
    svs = root.find("ModelVariables").findall("ScalarVariable")
    by_name = {sv.get("name"): (i, sv) for i, sv in enumerate(svs, start=1)}
    for name in ("coil1_i", "coil2_i"):
        assert by_name[name][1].get("causality") == "input"
    units = {"coil1_v": "V", "coil2_v": "V", "coil1_i_ref": "A", "coil2_i_ref": "A",
             "electrical_angle": "rad", "microstep_count": "1"}
    for name, unit in units.items():
        sv = by_name[name][1]
        assert sv.get("causality") == "output"
        assert sv.find("Real").get("unit") == unit
    # All outputs are held states (depends_on = ()): no direct feed-through.
    for unknown in root.find("ModelStructure").find("Outputs").findall("Unknown"):
        assert unknown.get("dependencies") == ""


def test_datasheet_values_are_parameter_starts(fmu):
    sheet = tomllib.loads(DATASHEET.read_text())["sade"]
    with zipfile.ZipFile(fmu) as zf:
        root = ET.fromstring(zf.read("modelDescription.xml"))
    starts = {}
    for sv in root.find("ModelVariables").findall("ScalarVariable"):
        if sv.get("causality") == "parameter":
            typ = sv[0]
            starts[sv.get("name")] = (typ.tag, typ.get("start"))
    for key, value in sheet.items():
        tag, start = starts[key]
        # Exact: the start value is the datasheet literal (string/integer/float round trip).
        if isinstance(value, str):
            assert (tag, start) == ("String", value)
        elif isinstance(value, int):
            assert (tag, int(start)) == ("Integer", value)
        else:
            assert tag == "Real" and float(start) == value


def test_outputs_zero_at_start_and_first_sample_in_first_step(fmu):
    d = UnitDriver(fmu, {"dac_bits": 0, "step_rate": 0.0})
    try:
        # No sample in initialisation: everything 0 at t0 (exact).
        assert all(v == 0.0 for v in d.outputs().values())
        d.step(H, {"coil1_i": 0.0, "coil2_i": 0.0})
        # Sample t_s = 0 processed in [0, h): v = kp * Ipeak (x = 0 before the first update).
        assert d.get("coil1_i_ref") == 0.19
        assert d.get("coil1_v") == pytest.approx(KP * 0.19, rel=1e-15)
        assert d.get("coil2_v") == 0.0
    finally:
        d.close()


# --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("dac_bits", [0, 12])
@pytest.mark.parametrize("mu", [1, 4, 64])
def test_microstep_staircase(fmu, mu, dac_bits):
    ipk = 0.19
    n_steps = 500  # 5 full steps = 1.25 electrical revolutions
    rows = run(fmu, {"microsteps": mu, "step_rate": float(SR), "dac_bits": dac_bits,
                     "peak_current": ipk}, n_steps)
    lsb = 2.0 / 2**dac_bits if dac_bits else 0.0
    # dac_bits = 0: FMU (cos table over one revolution) and analytic cos(n pi/(2 mu)) differ only by
    # the rounding of an angle <= 8 rad (a few ulp, ~1e-15): 1e-13 A. With the DAC, round to
    # nearest: error <= LSB/2 (plus the same float margin).
    tol = 0.5 * lsb + 1e-13
    for k, r in enumerate(rows):
        n = (mu * SR * k) // int(RATE)  # exact integer quantiser index of sample k
        theta = n * math.pi / (2 * mu)
        assert r[OUT.index("microstep_count")] == n
        assert r[OUT.index("electrical_angle")] == pytest.approx(theta, rel=1e-15, abs=1e-15)
        assert abs(r[OUT.index("coil1_i_ref")] - ipk * math.cos(theta)) <= tol
        assert abs(r[OUT.index("coil2_i_ref")] - ipk * math.sin(theta)) <= tol
    # The staircase really has mu levels per full step (index advances mu*5 over the run).
    assert rows[-1][OUT.index("microstep_count")] == (mu * SR * (n_steps - 1)) // int(RATE)


def test_offsets_and_gain_error_exact(fmu):
    ipk, o1, o2, g = 0.19, 0.013, -0.007, 0.05
    rows = run(fmu, {"step_rate": float(SR), "dac_bits": 0, "offset_coil1": o1,
                     "offset_coil2": o2, "gain_error_coil2": g}, 200)
    for k, r in enumerate(rows):
        theta = ((64 * SR * k) // int(RATE)) * math.pi / 128
        # Same algebra as the FMU, only the cos/sin rounding differs: 1e-13 A.
        assert abs(r[OUT.index("coil1_i_ref")] - (ipk * math.cos(theta) + o1)) <= 1e-13
        assert abs(r[OUT.index("coil2_i_ref")] - ((1 + g) * ipk * math.sin(theta) + o2)) <= 1e-13
    # At theta = 0 the table is exact: the offsets appear bit-exactly.
    assert rows[0][OUT.index("coil1_i_ref")] == ipk + o1
    assert rows[0][OUT.index("coil2_i_ref")] == o2
    # Quarter revolution (n = 64 at k = 100): coil 2 carries exactly (1+g) Ipeak + offset.
    assert rows[100][OUT.index("coil2_i_ref")] == (1 + g) * ipk + o2
    assert rows[100][OUT.index("coil1_i_ref")] == o1


def test_dac_levels_and_clamp(fmu):
    bits, fs = 6, 1.0
    lsb = 2 * fs / 2**bits  # 1/32, a power of two: ref / lsb is exact in floats
    rows = run(fmu, {"step_rate": float(SR), "dac_bits": bits, "dac_full_scale": fs}, 400)
    levels = set()
    for k, r in enumerate(rows):
        theta = ((64 * SR * k) // int(RATE)) * math.pi / 128
        for name, exact in (("coil1_i_ref", 0.19 * math.cos(theta)),
                            ("coil2_i_ref", 0.19 * math.sin(theta))):
            q = r[OUT.index(name)] / lsb
            assert q == round(q)  # exact multiple of the LSB
            assert abs(r[OUT.index(name)] - exact) <= 0.5 * lsb + 1e-15  # round to nearest
            levels.add(q)
    assert levels == set(range(-6, 7))  # 0.19 A spans +-6.08 LSB: codes -6..6 all used
    # Clamp: 2^bits codes from -2^(bits-1) to 2^(bits-1)-1, i.e. [-FS, FS - LSB].
    bits, lsb = 4, 2.0 / 16
    rows = run(fmu, {"step_rate": float(SR), "dac_bits": bits, "peak_current": 1.5}, 400)
    i1 = col(rows, "coil1_i_ref")
    assert max(i1) == 1.0 - lsb
    assert min(i1) == -1.0


# --------------------------------------------------------------------------------------------
def closed_loop(ref, n, kp=KP, ki=KI, vs=VS, anti_windup=True):
    """Independent recursion: PI (FMU law) + exactly discretised RL coil, Gauss-Seidel order."""
    a = math.exp(-R_COIL * H / L_COIL)
    kit = ki / RATE
    i = x = 0.0
    vs_, is_ = [], []
    for _ in range(n):
        e = ref - i
        vu = kp * e + x
        if vu > vs:
            v, integ = vs, e < 0.0
        elif vu < -vs:
            v, integ = -vs, e > 0.0
        else:
            v, integ = vu, True
        if not anti_windup:  # plain PI with output saturation only
            x += kit * e
        elif integ:
            x = min(vs, max(-vs, x + kit * e))
        vs_.append(v)
        is_.append(i)
        i = a * i + (1.0 - a) * v / R_COIL
    is_.append(i)
    return vs_, is_


def fmu_loop(fmu, ref, n, params=None):
    """Close the loop around the FMU with the same RL coil (SADE stepped before the coil)."""
    a = math.exp(-R_COIL * H / L_COIL)
    p = {"step_rate": 0.0, "dac_bits": 0, "peak_current": ref}
    p.update(params or {})
    d = UnitDriver(fmu, p)
    try:
        vrs = [d.vars["coil1_v"].valueReference, d.vars["coil2_v"].valueReference]
        i = 0.0
        vs_, is_, v2 = [], [], []
        for _ in range(n):
            d.step(H, {"coil1_i": i})
            v, w = d.fmu.getReal(vrs)
            vs_.append(v)
            v2.append(w)
            is_.append(i)
            i = a * i + (1.0 - a) * v / R_COIL
        is_.append(i)
        return vs_, is_, v2
    finally:
        d.close()


def test_pi_step_response(fmu):
    ref, n = 0.19, 200
    v_f, i_f, v2 = fmu_loop(fmu, ref, n)
    v_r, i_r = closed_loop(ref, n)
    # Same arithmetic in the same order: agreement to 1e-12 relative (in practice bit-exact).
    for a, b in zip(v_f, v_r, strict=True):
        assert a == pytest.approx(b, rel=1e-12, abs=1e-15)
    for a, b in zip(i_f, i_r, strict=True):
        assert a == pytest.approx(b, rel=1e-12, abs=1e-15)
    assert max(abs(v) for v in v2) == 0.0  # coil 2: zero reference, zero current, zero voltage
    # Physics: the PI zero (ki/kp = 1492 1/s) sits on the coil pole (R/L = 1500 1/s), so the loop
    # is first order with time constant L/kp = 0.317 ms (bandwidth kp/L = 3150 rad/s, 500 Hz).
    tau = L_COIL / KP
    k5 = math.ceil(5 * tau / H)  # 16 samples
    assert max(abs(i / ref - 1.0) for i in i_f[k5:]) < 0.01  # within 1 % after 5 tau (0.44 %)
    # Small residual pole/zero mismatch and the sampling give a slight overshoot: bound 1 %
    # (obtained 0.45 %); no saturation for this step (kp * 0.19 = 12 V < 28 V).
    assert max(i_f) / ref - 1.0 < 0.01
    assert max(abs(v) for v in v_f) < VS
    assert i_f[-1] == pytest.approx(ref, rel=1e-6)  # integral action: zero steady-state error


def test_saturation_and_anti_windup(fmu):
    ref, n = 0.8, 400  # needs 24 V in steady state; kp * 0.8 = 50 V > 28 V: saturates
    v_f, i_f, _ = fmu_loop(fmu, ref, n)
    v_r, i_r = closed_loop(ref, n)
    for a, b in zip(v_f, v_r, strict=True):  # same arithmetic: 1e-12 relative
        assert a == pytest.approx(b, rel=1e-12, abs=1e-15)
    assert v_f[0] == VS  # saturated at the supply voltage exactly
    n_sat = sum(1 for v in v_f if v == VS)
    assert n_sat >= 3
    assert max(abs(v) for v in v_f) == VS  # never beyond the supply
    over_aw = max(i_f) / ref - 1.0
    _, i_plain = closed_loop(ref, n, anti_windup=False)
    over_plain = max(i_plain) / ref - 1.0
    # Conditional integration: the integrator does not charge while saturated, so there is no
    # overshoot when the loop leaves saturation (obtained ~0); bound 0.5 %.  The plain PI winds up
    # and overshoots by ~12 %: require at least 5 %, i.e. 10x the anti-windup bound.
    assert over_aw < 0.005
    assert over_plain > 0.05
    assert abs(i_f[-1] / ref - 1.0) < 1e-6  # settles on the reference


# --------------------------------------------------------------------------------------------
def wave(n):
    """One-phase-on wave drive pattern of full-step index n: (+1,0),(0,+1),(-1,0),(0,-1)."""
    return ((1.0, 0.0), (0.0, 1.0), (-1.0, 0.0), (0.0, -1.0))[n % 4]


def test_fullstep_voltage_pattern_and_width(fmu):
    rows = run(fmu, {"mode": "fullstep_voltage", "step_rate": float(SR), "width": 0.5,
                     "peak_voltage": 8.0}, 800)
    for k, r in enumerate(rows):
        n, phase = divmod(k, 100)  # 100 samples per full step
        on = phase < 50  # first half of each full step
        p1, p2 = wave(n)
        # Exact: v = peak_voltage * {-1, 0, 1}, no feedback.
        assert (r[0], r[1]) == ((8.0 * p1, 8.0 * p2) if on else (0.0, 0.0))
        assert r[2] == 0.0 and r[3] == 0.0  # no current reference in voltage mode
        assert r[OUT.index("microstep_count")] == n
    # Clip to the supply; width 1 energises the whole step.
    rows = run(fmu, {"mode": "fullstep_voltage", "step_rate": float(SR), "peak_voltage": 40.0}, 400)
    assert [(r[0], r[1]) for r in rows[::100]] == [(28.0, 0.0), (0.0, 28.0), (-28.0, 0.0), (0.0, -28.0)]
    assert all(abs(r[0]) + abs(r[1]) == 28.0 for r in rows)


def test_fullstep_current_width(fmu):
    rows = run(fmu, {"mode": "fullstep_current", "step_rate": float(SR), "width": 0.3,
                     "dac_bits": 0, "microsteps": 64}, 400)
    for k, r in enumerate(rows):
        n, phase = divmod(k, 100)
        p1, p2 = wave(n) if phase < 30 else (0.0, 0.0)
        # Exact table values: reference = Ipeak * {-1, 0, 1} (microsteps ignored: mu = 1).
        assert (r[2], r[3]) == (0.19 * p1, 0.19 * p2)
        assert r[OUT.index("microstep_count")] == n
        assert r[OUT.index("electrical_angle")] == n * math.pi / 2


def test_direction_reverses_sequence(fmu):
    # Full-step current mode: (+I,0) -> (0,-I) -> (-I,0) -> (0,+I).  With the floor quantiser
    # n = floor(theta / (pi/2) + 1e-9), the reverse index of sample k is -ceil(k/100).
    rows = run(fmu, {"mode": "fullstep_current", "step_rate": float(SR), "direction": -1,
                     "dac_bits": 0}, 401)
    for k, r in enumerate(rows):
        n = -((k + 99) // 100)
        assert r[OUT.index("microstep_count")] == n
        p1, p2 = wave(n)
        assert (r[2], r[3]) == (0.19 * p1, 0.19 * p2)  # exact table values
    seq = [(r[2], r[3]) for r in rows[::100]]
    assert seq == [(0.19, 0.0), (0.0, -0.19), (-0.19, 0.0), (0.0, 0.19), (0.19, 0.0)]
    # Micro-step mode: reference angle mirrored (same staircase, index -ceil(4k/100) for mu = 4).
    rows = run(fmu, {"microsteps": 4, "step_rate": float(SR), "direction": -1, "dac_bits": 0}, 300)
    for k, r in enumerate(rows):
        n = -((4 * k + 99) // 100)
        theta = n * math.pi / 8
        assert r[OUT.index("microstep_count")] == n
        assert abs(r[2] - 0.19 * math.cos(theta)) <= 1e-13  # rounding of cos only
        assert abs(r[3] - 0.19 * math.sin(theta)) <= 1e-13
    # Width in reverse: the energised part is the first `width` of each step in time: the step of
    # index -m holds samples k = 100(m-1)+1 .. 100m; the first 50 of them are energised.
    rows = run(fmu, {"mode": "fullstep_voltage", "step_rate": float(SR), "direction": -1,
                     "width": 0.5}, 400)
    for k, r in enumerate(rows[1:], start=1):
        m = (k + 99) // 100
        elapsed = k - 100 * (m - 1)
        p1, p2 = wave(-m) if elapsed <= 50 else (0.0, 0.0)
        assert (r[0], r[1]) == (8.0 * p1, 8.0 * p2)


# --------------------------------------------------------------------------------------------
def sample_counter_params():
    # kp = 0 and ki/rate = 1 V/A with a 1 A reference and zero current: the integrator gains exactly
    # 1 V per sample, and v of the last sample = (number of samples processed - 1), in exact floats.
    return {"kp": 0.0, "ki": RATE, "peak_current": 1.0, "step_rate": 0.0, "dac_bits": 0,
            "supply_voltage": 1.0e6}


def test_sample_timing_any_macro_step(fmu):
    # Macro step of 2.5 periods: samples at k/rate with t <= t_s < t + h.
    rows = run(fmu, sample_counter_params(), 8, h=2.5 * H)
    for j, r in enumerate(rows):
        processed = math.ceil((j + 1) * 2.5)  # samples 0 .. ceil((j+1) 2.5) - 1
        assert r[0] == processed - 1  # exact integer count
    # Half a period: a sample every other step, outputs held in between.
    rows = run(fmu, sample_counter_params(), 8, h=0.5 * H)
    assert col(rows, "coil1_v") == [0.0, 0.0, 1.0, 1.0, 2.0, 2.0, 3.0, 3.0]


def test_integrator_clamped_to_supply(fmu):
    # Pure integrator (kp = 0, 1 V per sample per A of error) with a 5 V supply: x climbs to 5 V and
    # is clamped there, so when the error reverses the voltage leaves the limit at once: 5, 4, 3...
    # (an unclamped integrator would sit at 6 V and give 5, 5, 4). Exact integer volts.
    p = sample_counter_params()
    p["supply_voltage"] = 5.0
    d = UnitDriver(fmu, p)
    try:
        up = []
        for _ in range(9):
            d.step(H, {"coil1_i": 0.0})
            up.append(d.get("coil1_v"))
        down = []
        for _ in range(4):
            d.step(H, {"coil1_i": 2.0})  # e = -1 A
            down.append(d.get("coil1_v"))
    finally:
        d.close()
    assert up == [0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 5.0, 5.0, 5.0]
    assert down == [5.0, 4.0, 3.0, 2.0]


def test_no_sample_glitch_at_long_times(fmu):
    # One day into a run (t ~ 86400 s, ulp(t) * rate ~ 1.5e-7 sample periods) with communication
    # points t0 + j h as fmpy computes them: exactly one sample per step, none lost or doubled.
    t0 = 86400.0
    d = UnitDriver(fmu, sample_counter_params(), start_time=t0)
    try:
        for j in range(300):
            d.time = t0 + j * H
            d.step(H, {"coil1_i": 0.0})
            assert d.get("coil1_v") == j  # exact count of processed samples - 1
    finally:
        d.close()
    # The reference uses absolute time: at t0 = 1000 s, 0.37037 steps/s, 64 micro-steps,
    # index = floor(64 * 0.37037 * 1000 + 1e-9) = 23703.
    rows = run(fmu, {"dac_bits": 0}, 1, start_time=1000.0)
    assert rows[0][OUT.index("microstep_count")] == math.floor(64 * 0.37037 * 1000.0 + 1e-9)


def test_get_set_state_rollback(fmu):
    a = math.exp(-R_COIL * H / L_COIL)
    d = UnitDriver(fmu, {"step_rate": float(SR)})
    try:
        i = 0.0
        for _ in range(37):
            d.step(H, {"coil1_i": i, "coil2_i": 0.5 * i})
            i = a * i + (1 - a) * d.get("coil1_v") / R_COIL
        state = d.get_state()
        first = []
        for _ in range(20):
            d.step(H, {"coil1_i": i, "coil2_i": -i})
            first.append(d.outputs())
        d.set_state(state)
        second = []
        for _ in range(20):
            d.step(H, {"coil1_i": i, "coil2_i": -i})
            second.append(d.outputs())
        assert first == second  # exact: the whole controller state (integrators, counter) restored
    finally:
        d.close()


def test_bad_mode_message_lists_valid_modes(fmu, tmp_path):
    # Drive fmpy directly to capture the FMU's log (UnitDriver uses fmpy's default printer).
    md = read_model_description(str(fmu))
    extract(str(fmu), str(tmp_path))
    messages = []
    callbacks = fmi2CallbackFunctions()
    callbacks.logger = fmi2CallbackLoggerTYPE(lambda c, i, st, cat, msg: messages.append(msg.decode()))
    callbacks.allocateMemory = fmi2CallbackAllocateMemoryTYPE(calloc)
    callbacks.freeMemory = fmi2CallbackFreeMemoryTYPE(free)
    addLoggerProxy(byref(callbacks))
    slave = FMU2Slave(guid=md.guid, unzipDirectory=str(tmp_path),
                      modelIdentifier=md.coSimulation.modelIdentifier, instanceName="bad")
    slave.instantiate(callbacks=callbacks, loggingOn=True)
    slave.setupExperiment(startTime=0.0)
    slave.enterInitializationMode()
    vr = {v.name: v.valueReference for v in md.modelVariables}
    slave.setString([vr["mode"]], ["foo"])
    with pytest.raises(FMICallException):
        slave.exitInitializationMode()
    assert any("'foo'" in m and "microstep, fullstep_current, fullstep_voltage" in m for m in messages)


@pytest.mark.parametrize("bad", [
    {"mode": "foo"}, {"microsteps": 0}, {"microsteps": 257}, {"controller_rate": 0.0},
    {"supply_voltage": 0.0}, {"direction": 0}, {"width": 0.0}, {"width": 1.5}, {"dac_bits": 25},
])
def test_bad_parameters_fail_initialisation(fmu, bad):
    with pytest.raises(FMICallException, match="ExitInitializationMode"):
        UnitDriver(fmu, bad)
