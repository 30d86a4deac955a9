"""Sade: Solar Array Drive Electronics (paper "Drive Electronics" and Eq. 3, docs/architecture.md section 4).

Three control modes, all evaluated at the controller sample instants t_s = k / controller_rate
(integer k, no accumulated float drift):

    full steps  s(t_s) = initial_electrical_angle / (pi/2) + step_rate * direction * t_s
    index       n = floor(mu * s + 1e-9),    theta_q = n * pi / (2 mu)         (Eq. 3, f_m = step_rate)

- ``microstep``:        mu = microsteps,
                        I1 = Ipeak cos(theta_q) + offset_coil1,
                        I2 = (1 + gain_error_coil2) Ipeak sin(theta_q) + offset_coil2,
                        then DAC quantisation; PI current loop.
- ``fullstep_current``: mu = 1 (one-phase-on wave drive (+I,0), (0,+I), (-I,0), (0,-I)); the phase
                        is energised during the first ``width`` fraction of each full step
                        (reference 0 afterwards); offsets, gain error, DAC and PI as above.
- ``fullstep_voltage``: open loop look-up table, v_j = peak_voltage * pattern_j (same wave drive and
                        width rule), clipped to +-supply_voltage; the i_ref outputs are 0.

PI current loop per coil (current modes), at each sample with the held measured current i:

    e = i_ref - i,   v_u = kp e + x,   v = clip(v_u, +-supply_voltage)
    x <- clip(x + ki e / controller_rate, +-supply_voltage)   only if |v_u| <= Vs or v_u e < 0

(conditional-integration anti-windup).  ``advance(t, h)`` processes every sample with
t <= t_s < t + h and publishes the values of the latest one (zero-order hold).  No sample is
processed in ``initialize``: all outputs are 0 at the start time.  See docs/physics/sade.md.
"""

import math
from math import ceil, floor

from sada_physics import SadaSlave

HALF_PI = 0.5 * math.pi
MODES = ("microstep", "fullstep_current", "fullstep_voltage")
# Tolerance (in sample periods, resp. quantiser steps) that absorbs float round-off of times.
SAMPLE_TOL = 1.0e-9
# Relative float resolution margin added to SAMPLE_TOL for large sample indices (a few ulp).
INDEX_ULP = 1.0e-15


class Sade(SadaSlave):
    description = "Drive electronics: micro/full-step references, DAC, discrete PI current loop"

    # FMI min/max of the parameters with a physical range (build_fmus.py declares them in the
    # modelDescription; the master refuses a value outside before the run)
    LIMITS = {
        "supply_voltage": (0.0, None), "microsteps": (1, 256), "peak_current": (0.0, None),
        "peak_voltage": (0.0, None), "step_rate": (0.0, None), "direction": (-1, 1), "controller_rate": (0.0, None),
        "kp": (0.0, None), "ki": (0.0, None), "dac_bits": (0, 32), "dac_full_scale": (0.0, None),
        "gain_error_coil2": (-1.0, None), "width": (0.0, 1.0), "coil_resistance": (0.0, None),
    }
    PARAMETERS = (
        ("supply_voltage", 28.0, "V", "Supply (bus) voltage: output saturation +-supply_voltage"),
        ("mode", "microstep", "", "Control mode: microstep | fullstep_current | fullstep_voltage"),
        ("microsteps", 64, "", "Micro-steps per full step mu (1..256, microstep mode)"),
        ("peak_current", 0.19, "A", "Peak phase current reference Ipeak (current modes)"),
        ("peak_voltage", 8.0, "V", "Phase voltage of the voltage full-step mode"),
        ("step_rate", 0.37037, "1/s", "Full steps per second f_m (electrical angle rate pi/2 f_m)"),
        ("direction", 1, "", "Direction of rotation: +1 or -1"),
        ("controller_rate", 10000.0, "Hz", "Sample rate of the reference and current loop"),
        ("kp", 63.0, "V/A", "Proportional gain of the PI current loop"),
        ("ki", 9.4e4, "V/(A.s)", "Integral gain of the PI current loop"),
        ("dac_bits", 12, "", "Current-reference DAC resolution in bits (0: no quantisation)"),
        ("offset_coil1", 0.0, "A", "Offset added to the coil-1 current reference"),
        ("offset_coil2", 0.0, "A", "Offset added to the coil-2 current reference"),
        ("gain_error_coil2", 0.0, "1", "Relative gain error of coil 2: I2 = (1+g) Ipeak sin(theta)"),
        ("dac_full_scale", 1.0, "A", "DAC range +-dac_full_scale (LSB = 2 full_scale / 2^bits)"),
        ("width", 1.0, "1", "Energised fraction of each full step in the full-step modes (0..1]"),
        ("initial_electrical_angle", 0.0, "rad", "Electrical angle theta at t = 0"),
        ("initial_state", "rest", "", "Start: rest (outputs 0, PI integrators 0) or steady (the sample at the "
         "start time processed in initialisation with the coil current on its reference and the PI "
         "integrators at coil_resistance x reference)"),
        ("motion_command", "parameter", "", "Source of the commanded rate: parameter (step_rate, direction, "
         "fixed) or input (step_rate_command, direction_command; the electrical angle integrates them)"),
        ("coil_resistance", 30.0, "Ohm", "Coil resistance R of the steady start: PI integrator x = R i_ref, "
         "the voltage that holds the reference current in the coil (L di/dt = 0)"),
    )
    INPUTS = (
        ("coil1_i", 0.0, "A", "Measured coil 1 current (from the motor)"),
        ("coil2_i", 0.0, "A", "Measured coil 2 current (from the motor)"),
        ("step_rate_command", 0.0, "1/s", "Commanded full steps per second (motion_command = input)"),
        ("direction_command", 1.0, "1", "Commanded direction (motion_command = input): >= 0 forward, < 0 reverse"),
    )
    OUTPUTS = (
        ("coil1_v", "V", "Coil 1 voltage command, held until the next controller sample", ()),
        ("coil2_v", "V", "Coil 2 voltage command, held until the next controller sample", ()),
        ("coil1_i_ref", "A", "Coil 1 current reference of the last sample (offset, DAC applied)", ()),
        ("coil2_i_ref", "A", "Coil 2 current reference of the last sample (gain, offset, DAC)", ()),
        ("electrical_angle", "rad", "Quantised electrical angle theta_q of the last sample", ()),
        ("microstep_count", "1", "Quantiser index n of the last sample (theta_q = n pi/(2 mu))", ()),
    )

    def initialize(self):
        mode = self.mode
        if mode not in MODES:
            self.fail(f"mode {mode!r} is not valid; choose one of: {', '.join(MODES)}")
        if not 1 <= self.microsteps <= 256:
            self.fail(f"microsteps = {self.microsteps} must be in 1..256")
        if not self.controller_rate > 0.0:
            self.fail(f"controller_rate = {self.controller_rate} must be positive")
        if not self.supply_voltage > 0.0:
            self.fail(f"supply_voltage = {self.supply_voltage} must be positive")
        if self.direction not in (1, -1):
            self.fail(f"direction = {self.direction} must be +1 or -1")
        if not 0.0 < self.width <= 1.0:
            self.fail(f"width = {self.width} must satisfy 0 < width <= 1")
        if not 0 <= self.dac_bits <= 24:
            self.fail(f"dac_bits = {self.dac_bits} must be in 0..24")
        if self.dac_bits > 0 and not self.dac_full_scale > 0.0:
            self.fail(f"dac_full_scale = {self.dac_full_scale} must be positive when dac_bits > 0")

        # --- precomputed constants (immutable: floats, ints, tuples) ---------------------
        mode_id = MODES.index(mode)  # 0 microstep, 1 fullstep_current, 2 fullstep_voltage
        mu = self.microsteps if mode_id == 0 else 1
        dtheta = HALF_PI / mu
        # cos/sin of r pi/(2 mu), r = 0..4mu-1, exact at the quadrant points.
        exact = ((1.0, 0.0), (0.0, 1.0), (-1.0, 0.0), (0.0, -1.0))
        phases = []
        for r in range(4 * mu):
            if r % mu == 0:
                phases.append(exact[r // mu])
            else:
                phases.append((math.cos(r * dtheta), math.sin(r * dtheta)))
        # What a sample commands depends on the table index r = n mod 4mu only (and on the width
        # gate, which sets both phases to 0): the current references after gain, offset and DAC, or
        # in the voltage mode the clipped phase voltages.  Tabulated once, same operations.
        vs = self.supply_voltage
        if mode_id == 2:
            vpk = self.peak_voltage

            def command(p1, p2):
                v1 = vpk * p1
                v2 = vpk * p2
                return (vs if v1 > vs else (-vs if v1 < -vs else v1),
                        vs if v2 > vs else (-vs if v2 < -vs else v2))
        else:
            amp1 = self.peak_current
            amp2 = (1.0 + self.gain_error_coil2) * self.peak_current
            off1 = self.offset_coil1
            off2 = self.offset_coil2
            bits = self.dac_bits
            lsb = 2.0 * self.dac_full_scale / (1 << bits) if bits > 0 else 0.0
            code_min = -(1 << (bits - 1)) if bits > 0 else 0
            code_max = (1 << (bits - 1)) - 1 if bits > 0 else 0

            def dac(i):
                if lsb == 0.0:
                    return i
                code = floor(i / lsb + 0.5)
                return (code_max if code > code_max else (code_min if code < code_min else code)) * lsb

            def command(p1, p2):
                return dac(amp1 * p1 + off1), dac(amp2 * p2 + off2)

        self._rate = float(self.controller_rate)
        # Full-step position s(t) = _s0 + _srd t and the direction flag: attributes of their own,
        # the composite SADA FMU (cosim/interop/composite.py) changes them at run time.
        self._s0 = self.initial_electrical_angle / HALF_PI  # full steps
        self._srd = self.step_rate * self.direction  # full steps per second, signed
        self._fwd = self.direction > 0
        if self.motion_command not in ("parameter", "input"):
            self.fail(f"motion_command {self.motion_command!r} is not valid; choose parameter or input")
        self._cmd = self.motion_command == "input"
        # Everything else advance() needs, in one tuple (one load per step).
        self._consts = (
            mode_id == 2, mu, 4 * mu, tuple(command(c, s) for c, s in phases), command(0.0, 0.0),
            mode_id != 0 and self.width < 1.0, self.width, vs, -vs, self.kp, self.ki / self._rate, dtheta,
        )

        # --- states ----------------------------------------------------------------------
        self._k = 0  # index of the next sample not yet processed (t_s = k / controller_rate)
        self._x1 = 0.0  # PI integrator states (V)
        self._x2 = 0.0
        self.coil1_v = 0.0
        self.coil2_v = 0.0
        self.coil1_i_ref = 0.0
        self.coil2_i_ref = 0.0
        self.electrical_angle = 0.0
        self.microstep_count = 0.0
        if self.initial_state == "steady":
            self._steady_start()
        elif self.initial_state != "rest":
            self.fail(f"initial_state {self.initial_state!r} is not valid; choose rest or steady")

    def setup_experiment(self, start_time, stop_time, tolerance):
        self._t0 = float(start_time)  # the steady start processes the sample at the start time

    def _steady_start(self) -> None:
        """Process the sample at the start time t0 as the steady drive does (docs/physics/sade.md).

        In the steady state the measured current is on its reference (e = 0) and the PI integrator
        holds the voltage of the coil's DC equilibrium, x = R i_ref (L di/dt = 0; the back-EMF
        Km w f(theta) of the turning rotor, below 1 % of R i_ref at the flight speeds, is left to the
        integrator).  A first pass of ``advance`` over one sample period gives the reference i_ref,
        the second pass, from x = R i_ref and i = i_ref, publishes v = x.  The sample is then done:
        the first step starts with the next one.
        """
        t0 = getattr(self, "_t0", 0.0)
        period = 1.0 / self._rate
        cmd = self._cmd
        self._cmd = False  # the start sample is at the step_rate the loader derived the chain's speeds from
        self.advance(t0, period)  # pass 1: the reference of sample k0 (its integrator update is discarded)
        r1, r2 = self.coil1_i_ref, self.coil2_i_ref
        vs = self.supply_voltage
        r = self.coil_resistance
        self._k -= 1  # sample k0 again
        self._x1 = min(max(r * r1, -vs), vs)
        self._x2 = min(max(r * r2, -vs), vs)
        self.coil1_i = r1  # measured = reference: e = 0, the integrator keeps x
        self.coil2_i = r2
        self.advance(t0, period)
        self._cmd = cmd

    def _command(self, t_k: float) -> None:
        """Take the held commanded rate from the first sample t_k of this step (motion_command = input).

        The position in full steps is s(t) = s0 + srd t on each interval of constant command; a new
        rate srd' keeps it continuous at t_k: s0' = s0 + (srd - srd') t_k.  So s(t_k) = s(t_j) + srd
        (t_k - t_j): the electrical angle (pi/2) s integrates the command, zero-order held from the
        first sample of the step in which it is received.
        """
        fwd = self.direction_command >= 0.0
        srd = self.step_rate_command if fwd else -self.step_rate_command
        if srd != self._srd:
            self._s0 += (self._srd - srd) * t_k
            self._srd = srd
        self._fwd = fwd

    def advance(self, t, h):
        rate = self._rate
        # Sample window t <= k/rate < t + h, in index units with a round-off tolerance.
        hi = (t + h) * rate
        tol = SAMPLE_TOL + INDEX_ULP * abs(hi)
        k = self._k
        k_first = ceil(t * rate - tol)
        if k < k_first:  # start time > 0 or a master that skipped time: no sample before t
            k = k_first
        end = hi - tol
        if k >= end:
            return  # no sample in this step: outputs hold (zero-order hold)
        voltage_mode, mu, n4, commands, gated_off, gate, width, vs, nvs, kp, kiT, dtheta = self._consts
        if self._cmd:
            self._command(k / rate)
        s0 = self._s0
        srd = self._srd
        i1 = self.coil1_i
        i2 = self.coil2_i
        x1 = self._x1
        x2 = self._x2
        while True:
            # --- reference: quantised electrical angle at t_s = k / rate ------------------
            xs = (s0 + srd * (k / rate)) * mu
            n = floor(xs + SAMPLE_TOL)
            r1, r2 = commands[n % n4]
            if gate:
                frac = xs - n  # position inside the full step (mu = 1), in [-tol, 1)
                if self._fwd:
                    on = frac + SAMPLE_TOL < width
                else:  # time runs from frac = 1 down to 0: elapsed fraction is 1 - frac
                    on = 1.0 - frac <= width + SAMPLE_TOL
                if not on:
                    r1, r2 = gated_off
            if voltage_mode:  # open-loop voltage full step: the table holds the phase voltages
                v1 = r1
                v2 = r2
                r1 = r2 = 0.0
            else:
                # --- PI coil 1 -------------------------------------------------------------
                e = r1 - i1
                vu = kp * e + x1
                if vu > vs:
                    v1 = vs
                    integ = e < 0.0
                elif vu < nvs:
                    v1 = nvs
                    integ = e > 0.0
                else:
                    v1 = vu
                    integ = True
                if integ:
                    x1 += kiT * e
                    if x1 > vs:
                        x1 = vs
                    elif x1 < nvs:
                        x1 = nvs
                # --- PI coil 2 -------------------------------------------------------------
                e = r2 - i2
                vu = kp * e + x2
                if vu > vs:
                    v2 = vs
                    integ = e < 0.0
                elif vu < nvs:
                    v2 = nvs
                    integ = e > 0.0
                else:
                    v2 = vu
                    integ = True
                if integ:
                    x2 += kiT * e
                    if x2 > vs:
                        x2 = vs
                    elif x2 < nvs:
                        x2 = nvs
            k += 1
            if not k < end:  # the loop condition `k < end` (true on entry, checked above)
                break
        self._k = k
        self._x1 = x1
        self._x2 = x2
        self.coil1_v = v1
        self.coil2_v = v2
        self.coil1_i_ref = r1
        self.coil2_i_ref = r2
        self.electrical_angle = n * dtheta
        self.microstep_count = float(n)
