"""StepperMotor: 2-phase hybrid stepper (paper Eq. 1-2, docs/architecture.md section 4).

    Jr w' = T_em - bm w - T_h - tau_load                        (Eq. 1)
    T_em  = Km [ i1e f1(Nr phi) + i2e f2(Nr phi) ] - Td sin(4 Nr phi + detent_phase)
    f1(x) = -[ sin x + sum_K h_K sin(K x + p_K) ],   f2(x) = f1(x - pi/2)
    L di_j/dt = v_j - R i_j - e_j,   e_j = Km w f_j(Nr phi)         (Eq. 2)
    i_je = i_sat tanh(i_j / i_sat)                                (torque saturation)
    R(T) = R0 (1 + aR (T - Tref)),  Km(T) = Km0 (1 + aK (T - Tref))

T_h is the magnetic hysteresis drag Tmh sgn(w), as a Dahl element (LuGre without
Stribeck) so that it holds at standstill without chattering.  The stator reaction (every
torque between rotor and stator) is ``housing_tz``, the step average computed from the
rotor's momentum change so that momentum is conserved exactly
(docs/physics/stepper_motor.md).
"""

import math
from math import cos, sin, tanh

from sada_physics import SadaSlave, substeps

HALF_PI = 0.5 * math.pi
TWO_PI = 2.0 * math.pi


class StepperMotor(SadaSlave):
    description = "2-phase hybrid stepper motor, paper Eq. 1-2 with detent, harmonics, saturation"

    # FMI min/max of the parameters with a physical range (build_fmus.py declares them in the
    # modelDescription; the master refuses a value outside before the run)
    LIMITS = {
        "rotor_teeth": (1, None), "torque_constant": (0.0, None), "resistance": (0.0, None),
        "inductance": (0.0, None), "rotor_inertia": (0.0, None), "viscous_damping": (0.0, None),
        "hysteresis_torque": (0.0, None), "hysteresis_stiffness": (0.0, None), "saturation_current": (0.0, None),
        "reference_temperature": (-273.15, None), "temperature": (-273.15, None), "smooth_velocity": (0.0, None),
    }
    PARAMETERS = (
        ("rotor_teeth", 50, "", "Number of rotor teeth Nr (full step = pi/(2 Nr))"),
        ("torque_constant", 0.6, "N.m/A", "Torque constant Km at reference temperature (= back-EMF V.s/rad)"),
        ("resistance", 30.0, "Ohm", "Phase resistance at reference temperature"),
        ("inductance", 0.020, "H", "Phase inductance"),
        ("rotor_inertia", 1.0e-5, "kg.m2", "Rotor + wave generator inertia Jr"),
        ("viscous_damping", 2.0e-4, "N.m.s/rad", "Mechanical and electrical damping bm"),
        ("hysteresis_torque", 2.0e-3, "N.m", "Magnetic hysteresis drag Tmh"),
        ("hysteresis_stiffness", 20.0, "N.m/rad", "Dahl stiffness of the hysteresis drag (stick slope)"),
        ("detent_torque", 0.01, "N.m", "Detent torque amplitude Td of -Td sin(4 Nr phi + phase)"),
        ("detent_phase", 0.0, "rad", "Phase of the detent torque"),
        ("torque_harmonic_2", 0.0, "1", "Torque-angle harmonic 2 amplitude relative to the fundamental"),
        ("torque_harmonic_2_phase", 0.0, "rad", "Phase of torque-angle harmonic 2"),
        ("torque_harmonic_3", 0.0, "1", "Torque-angle harmonic 3 amplitude relative to the fundamental"),
        ("torque_harmonic_3_phase", 0.0, "rad", "Phase of torque-angle harmonic 3"),
        ("torque_harmonic_4", 0.0, "1", "Torque-angle harmonic 4 amplitude relative to the fundamental"),
        ("torque_harmonic_4_phase", 0.0, "rad", "Phase of torque-angle harmonic 4"),
        ("saturation_current", 2.0, "A", "Torque saturation current i_sat (0: no saturation)"),
        ("reference_temperature", 20.0, "degC", "Reference temperature of resistance and Km"),
        ("resistance_tempco", 0.00393, "1/K", "Temperature coefficient of the phase resistance"),
        ("torque_constant_tempco", -0.0004, "1/K", "Temperature coefficient of Km"),
        ("temperature", 20.0, "degC", "Winding and magnet temperature"),
        ("friction_model", 0, "", "Hysteresis drag law: 0 Dahl (stick-slip), 1 smooth tanh (references)"),
        ("smooth_velocity", 1.0e-3, "rad/s", "Velocity scale of the smooth law (friction_model = 1)"),
        ("initial_angle", 0.0, "rad", "Rotor angle at start"),
        ("initial_state", "rest", "", "Start: rest (w = i = 0) or steady (rotor at steady_speed, currents and "
         "load angle set from the first step's coil voltages and load torque)"),
        ("steady_speed", 0.0, "rad/s", "Rotor speed of the steady start: the commanded speed "
         "(pi/2) step_rate direction / rotor_teeth"),
    )
    INPUTS = (
        ("coil1_v", 0.0, "V", "Coil 1 terminal voltage from the SADE"),
        ("coil2_v", 0.0, "V", "Coil 2 terminal voltage from the SADE"),
        ("shaft_out_tau", 0.0, "N.m", "Load torque taken by the Harmonic Drive wave generator"),
    )
    OUTPUTS = (
        ("shaft_out_phi", "rad", "Rotor (wave generator) angle", ()),
        ("shaft_out_w", "rad/s", "Rotor (wave generator) speed", ()),
        ("coil1_i", "A", "Coil 1 current", ()),
        ("coil2_i", "A", "Coil 2 current", ()),
        ("housing_tz", "N.m", "Stator reaction torque on the housing about z (step average)", ()),
        ("electromagnetic_torque", "N.m", "Electromagnetic torque T_em incl. detent", ()),
        ("angular_momentum", "N.m.s", "Rotor angular momentum Jr w", ()),
    )

    def initialize(self):
        dT = self.temperature - self.reference_temperature
        self._R = self.resistance * (1.0 + self.resistance_tempco * dT)
        self._Km = self.torque_constant * (1.0 + self.torque_constant_tempco * dT)
        for name in ("inductance", "rotor_inertia", "resistance"):
            if not getattr(self, name) > 0.0:
                self.fail(f"{name} must be positive, got {getattr(self, name)!r}")
        if not self._R > 0.0:
            self.fail(f"resistance at temperature {self.temperature!r} degC is {self._R!r} Ohm "
                      f"(resistance_tempco {self.resistance_tempco!r} 1/K): must be positive")
        if self.rotor_teeth < 1:
            self.fail(f"rotor_teeth must be at least 1, got {self.rotor_teeth!r}")
        if self.friction_model not in (0, 1):
            self.fail(f"friction_model must be 0 (Dahl) or 1 (smooth), got {self.friction_model!r}")
        for name in ("saturation_current", "viscous_damping", "hysteresis_torque"):
            if not getattr(self, name) >= 0.0:
                self.fail(f"{name} must not be negative, got {getattr(self, name)!r}")
        if self.hysteresis_torque > 0.0:
            if self.friction_model == 0 and not self.hysteresis_stiffness > 0.0:
                self.fail(f"hysteresis_stiffness must be positive when hysteresis_torque > 0, "
                          f"got {self.hysteresis_stiffness!r}")
            if self.friction_model == 1 and not self.smooth_velocity > 0.0:
                self.fail(f"smooth_velocity must be positive when friction_model = 1, "
                          f"got {self.smooth_velocity!r}")
        self._harm = tuple(
            (k, h, p)
            for k, h, p in ((2, self.torque_harmonic_2, self.torque_harmonic_2_phase),
                            (3, self.torque_harmonic_3, self.torque_harmonic_3_phase),
                            (4, self.torque_harmonic_4, self.torque_harmonic_4_phase))
            if h != 0.0
        )
        self._consts = self._constants()
        phi = self.initial_angle
        f1, f2, t_em = self._torque(phi, 0.0, 0.0)
        # State (phi, w, i1, i2, zh), zh the Dahl bristle deflection of the hysteresis drag (rad),
        # followed by f1, f2 and T_em at that state (advance() starts its first RK4 stage from them).
        w = 0.0
        zh = 0.0
        self._steady_pending = False
        if self.initial_state == "steady":
            w, zh = self._steady_speed_state()
            self._steady_pending = True  # currents and load angle: at the first step (_steady_start)
        elif self.initial_state != "rest":
            self.fail(f"initial_state {self.initial_state!r} is not valid; choose rest or steady")
        self._state = (phi, w, 0.0, 0.0, zh, f1, f2, t_em)
        self.shaft_out_phi = phi
        self.shaft_out_w = w
        self.coil1_i = 0.0
        self.coil2_i = 0.0
        self.housing_tz = 0.0
        self.electromagnetic_torque = t_em
        self.angular_momentum = self.rotor_inertia * w  # Jr w

    def _constants(self) -> tuple:
        """Everything advance() needs that is fixed during a run, in one tuple (one load per step).

        Each value is formed with the same float operations, in the same order, as when it was
        evaluated inline, so the results do not change by a bit.
        """
        nr = self.rotor_teeth
        j = self.rotor_inertia
        tmh = self.hysteresis_torque
        vs = self.smooth_velocity
        sig = self.hysteresis_stiffness
        # Hysteresis drag law: Dahl element, smooth T_h = Tmh tanh(w / v_s) (0 for v_s <= 0, as
        # sada_physics.smooth_friction), or none (T_h = 0).
        dahl = self.friction_model == 0 and tmh > 0.0
        smooth = self.friction_model == 1 and not vs <= 0.0
        # Sub-step rule (see advance): the terms of the fastest eigenvalue that do not depend on the state.
        km_abs = abs(self._Km)
        td_abs = abs(self.detent_torque)
        shape = 1.0 + sum(k * abs(hk) for k, hk, _ in self._harm)
        order = max([1] + [k for k, _, _ in self._harm] + ([4] if td_abs > 0.0 else []))
        others = [self.viscous_damping / j, km_abs * shape / math.sqrt(self.inductance * j)]
        if dahl:
            others.append(math.sqrt(sig / j))
        rate0 = self._R / self.inductance  # as max(): the first argument stays unless another is larger
        for r in others:
            if r > rate0:
                rate0 = r
        smooth_rate = tmh > 0.0 and self.friction_model == 1
        return (
            # right-hand side (Eq. 1-2)
            nr, 4.0 * nr, self._Km, self._R, 1.0 / self.inductance, j, self.viscous_damping,
            self.detent_torque, self.detent_phase, self.saturation_current > 0.0, self.saturation_current,
            dahl, smooth, sig, tmh, vs, tuple((float(k), h, p) for k, h, p in self._harm),
            # sub-step rule
            nr * km_abs, 4.0 * nr * td_abs, shape, km_abs * shape, order * nr, rate0, smooth_rate,
            tmh / (vs * j) * 4.0 if smooth_rate else 0.0,
        )

    # --- steady start (docs/physics/stepper_motor.md, "Steady start") -------------------
    def _steady_speed_state(self) -> tuple[float, float]:
        """Rotor speed and hysteresis state of the steady start: ``(w, zh)``.

        w = steady_speed; the Dahl bristle in sliding, z = (Tmh / sigma) sgn(w), i.e. T_h = Tmh sgn(w)
        (the steady solution of z' = w - sigma |w| z / Tmh); 0 at w = 0 and for the smooth law.
        """
        w = self.steady_speed
        if self.friction_model == 0 and self.hysteresis_torque > 0.0 and w != 0.0:
            return w, math.copysign(self.hysteresis_torque / self.hysteresis_stiffness, w)
        return w, 0.0

    def _steady_electrical_state(self, v1: float, v2: float, tau: float) -> tuple:
        """State of the steady start from the first step's held voltages and load torque.

        Coil DC equilibrium (Eq. 2 with di/dt = 0): i_j = (v_j - e_j) / R, e_j = Km w f_j(Nr phi).
        Rotor torque balance (Eq. 1 with w' = 0): T_em(phi, i1, i2) = tau + bm w + T_h(w).  Without
        harmonics and detent T_em = Km |i_e| sin(theta_i - Nr phi), theta_i = atan2(i2e, i1e): the
        rotor lags the current vector by the load angle asin(T / (Km |i_e|)) (the stable branch,
        dT_em/dphi < 0).  Newton from that angle solves the full law (harmonics, detent); the
        back-EMF depends on the angle, so current and angle are iterated (3 passes: e/(R i) is
        below 1 % at the flight speeds).  Of the solutions 2 pi / Nr apart, the one nearest to
        ``initial_angle`` is taken.
        """
        phi, w, _, _, zh, _, _, _ = self._state
        nr = self.rotor_teeth
        km = self._Km
        r = self._R
        if self.friction_model == 0:
            t_h = self.hysteresis_stiffness * zh
        else:
            t_h = self.hysteresis_torque * math.tanh(w / self.smooth_velocity) if self.hysteresis_torque > 0.0 else 0.0
        t_req = tau + self.viscous_damping * w + t_h
        s = self.saturation_current
        i1 = v1 / r
        i2 = v2 / r
        x_ref = nr * self.initial_angle
        for _ in range(3):
            i1e = s * math.tanh(i1 / s) if s > 0.0 else i1
            i2e = s * math.tanh(i2 / s) if s > 0.0 else i2
            amp = km * math.hypot(i1e, i2e)
            if amp > 0.0:
                ratio = max(-1.0, min(1.0, t_req / amp))
                x = math.atan2(i2e, i1e) - math.asin(ratio)
                x += TWO_PI * round((x_ref - x) / TWO_PI)
                # Newton on g(x) = T_em(x / Nr) - t_req, central-difference slope
                for _ in range(20):
                    g = self._torque(x / nr, i1, i2)[2] - t_req
                    dx = 1.0e-6
                    slope = (self._torque((x + dx) / nr, i1, i2)[2]
                             - self._torque((x - dx) / nr, i1, i2)[2]) / (2.0 * dx)
                    if slope >= 0.0:
                        break  # not on a stable branch: keep the fundamental's load angle
                    step = g / slope
                    x -= step
                    if abs(step) < 1.0e-13:
                        break
            else:
                x = x_ref
            phi = x / nr
            f1, f2, _ = self._torque(phi, 0.0, 0.0)
            i1 = (v1 - km * w * f1) / r
            i2 = (v2 - km * w * f2) / r
        f1, f2, t_em = self._torque(phi, i1, i2)
        self.shaft_out_phi = phi
        self.coil1_i = i1
        self.coil2_i = i2
        return (phi, w, i1, i2, zh, f1, f2, t_em)

    def _torque(self, phi: float, i1: float, i2: float):
        """f1, f2 of the module docstring at x = Nr phi, and T_em (advance() inlines the same operations)."""
        x = self.rotor_teeth * phi
        f1 = -sin(x)
        f2 = cos(x)
        for k, h, p in self._harm:
            f1 -= h * sin(k * x + p)
            f2 -= h * sin(k * (x - HALF_PI) + p)
        s = self.saturation_current
        if s > 0.0:
            i1 = s * tanh(i1 / s)
            i2 = s * tanh(i2 / s)
        t_em = self._Km * (i1 * f1 + i2 * f2) \
            - self.detent_torque * sin(4.0 * self.rotor_teeth * phi + self.detent_phase)
        return f1, f2, t_em

    def advance(self, t, h):
        (nr, nr4, km, r, inv_l, jr, bm, td, dph, sat, isat, dahl, smooth, sig, tmh, vs, harm,
         kgain, kdet, shape, kms, wgain, rate, smooth_rate, csmooth) = self._consts
        v1 = self.coil1_v
        v2 = self.coil2_v
        tau = self.shaft_out_tau
        if self._steady_pending:
            self._steady_pending = False
            self._state = self._steady_electrical_state(v1, v2, tau)
        a0, a1, a2, a3, a4, f1, f2, t_em = self._state

        # --- sub-step rule: fastest eigenvalue magnitude (1/s) at the step start ----------
        # Electrical pole R/L; torque-angle stiffness (fundamental and harmonics K h_K, detent
        # 4 Nr Td) over Jr; viscous pole bm/Jr; electromechanical coupling Km/sqrt(L Jr)
        # (back-EMF loop); the fastest spatial frequency crossed, K_max Nr |w|; the hysteresis
        # drag: Dahl stick frequency sqrt(sigma/Jr) and bristle pole sigma |w| / Tmh, or the
        # largest slope of the smooth law Tmh / (v_s Jr) sech^2(w / v_s) over the speeds the
        # rotor can reach within the macro step (inputs held).  The constant terms are folded
        # into `rate` by _constants(); each `if x > rate` is one more argument of max().
        aw = abs(a1)
        k_mag = kgain * (abs(a2) + abs(a3)) * shape + kdet
        x = math.sqrt(k_mag / jr)
        if x > rate:
            rate = x
        x = wgain * aw
        if x > rate:
            rate = x
        if dahl:
            x = sig * aw / tmh
            if x > rate:
                rate = x
        elif smooth_rate:
            # Speeds reachable within the step: second-order Taylor bound from the net
            # acceleration at the start and a bound of its rate of change (stiffness times
            # speed, Km times the current slew), a factor 2 for margin.
            kw = km * a1
            dw = (t_em - bm * a1 - tmh * tanh(a1 / vs) - tau) / jr
            di1 = (v1 - r * a2 - kw * f1) * inv_l
            di2 = (v2 - r * a3 - kw * f2) * inv_l
            jerk = (k_mag * aw + kms * (abs(di1) + abs(di2))) / jr
            reach = 2.0 * (h * abs(dw) + 0.5 * h * h * jerk)
            x = aw - reach
            x = (x if x > 0.0 else 0.0) / vs
            e = math.exp(-2.0 * x)  # sech^2(x) = 4 e^-2x / (1 + e^-2x)^2, no overflow
            x = csmooth * e / (1.0 + e) ** 2
            if x > rate:
                rate = x
        n = substeps(h, rate)

        # --- classical RK4 on (phi, w, i1, i2, zh), n sub-steps -------------------------
        # One evaluation of the right-hand side per pass at the point y; `stage` says which
        # RK4 stage it is.  The k1, k2, k3 slopes are kept as p, q, s; the increments keep
        # the operation order of  a += dt/6 (k1 + 2 (k2 + k3) + k4).
        dt = h / n
        hd = 0.5 * dt
        d6 = dt / 6.0
        w0 = a1
        y0, y1, y2, y3, y4 = a0, a1, a2, a3, a4
        stage = 1
        while n:  # sub-steps left
            # derivatives at y (Eq. 1-2); f1, f2 and T_em at y are known
            if dahl:
                t_h = sig * y4
                d4 = y1 - sig * abs(y1) * y4 / tmh
            elif smooth:
                t_h = tmh * tanh(y1 / vs)
                d4 = 0.0
            else:
                t_h = 0.0
                d4 = 0.0
            kw = km * y1
            d1 = (t_em - bm * y1 - t_h - tau) / jr
            d2 = (v1 - r * y2 - kw * f1) * inv_l
            d3 = (v2 - r * y3 - kw * f2) * inv_l
            # next evaluation point (d phi/dt = y1)
            if stage == 1:
                p0 = y1
                p1 = d1
                p2 = d2
                p3 = d3
                p4 = d4
                y0 = a0 + hd * y1
                y1 = a1 + hd * d1
                y2 = a2 + hd * d2
                y3 = a3 + hd * d3
                y4 = a4 + hd * d4
                stage = 2
            elif stage == 2:
                q0 = y1
                q1 = d1
                q2 = d2
                q3 = d3
                q4 = d4
                y0 = a0 + hd * y1
                y1 = a1 + hd * d1
                y2 = a2 + hd * d2
                y3 = a3 + hd * d3
                y4 = a4 + hd * d4
                stage = 3
            elif stage == 3:
                s0 = y1
                s1 = d1
                s2 = d2
                s3 = d3
                s4 = d4
                y0 = a0 + dt * y1
                y1 = a1 + dt * d1
                y2 = a2 + dt * d2
                y3 = a3 + dt * d3
                y4 = a4 + dt * d4
                stage = 4
            else:
                a0 += d6 * (p0 + 2.0 * (q0 + s0) + y1)
                a1 += d6 * (p1 + 2.0 * (q1 + s1) + d1)
                a2 += d6 * (p2 + 2.0 * (q2 + s2) + d2)
                a3 += d6 * (p3 + 2.0 * (q3 + s3) + d3)
                a4 += d6 * (p4 + 2.0 * (q4 + s4) + d4)
                y0, y1, y2, y3, y4 = a0, a1, a2, a3, a4
                n -= 1
                stage = 1
            # f1, f2 and T_em at the new point (same operations as _torque)
            x = nr * y0
            f1 = -sin(x)
            f2 = cos(x)
            if harm:
                for k, hk, pk in harm:
                    f1 -= hk * sin(k * x + pk)
                    f2 -= hk * sin(k * (x - HALF_PI) + pk)
            if sat:
                t_em = km * (isat * tanh(y2 / isat) * f1 + isat * tanh(y3 / isat) * f2) - td * sin(nr4 * y0 + dph)
            else:
                t_em = km * (y2 * f1 + y3 * f2) - td * sin(nr4 * y0 + dph)

        self._state = (a0, a1, a2, a3, a4, f1, f2, t_em)
        self.shaft_out_phi = a0
        self.shaft_out_w = a1
        self.coil1_i = a2
        self.coil2_i = a3
        # Stator torque on the rotor integrated over the step = Jr dw + tau h (Eq. 1), exact.
        self.housing_tz = -(jr * (a1 - w0) / h + tau)
        self.electromagnetic_torque = t_em
        self.angular_momentum = jr * a1
