"""HarmonicDrive: compliant, lossy 1:N gear (Taghirad & Belanger 1998, docs/architecture.md section 4).

Wave generator (WG) motion is imposed by the motor (held over the step), the output body
(flexspline + output flange + rigidly attached load, inertia J_o) is integrated:

    phi_wg(s) = shaft_in_phi + shaft_in_w (s - t - r h)       (r = input_time_reference)
    theta_k   = phi_wg / N + theta_0 + A1 sin(phi_wg + p1) + A2 sin(2 phi_wg + p2)
    g(phi_wg) = d theta_k / d phi_wg = 1/N + A1 cos(phi_wg + p1) + 2 A2 cos(2 phi_wg + p2)
    delta     = theta_k - phi_o                          (deflection)
    delta_e   = sign(delta) max(0, |delta| - b/2)        (backlash dead zone, width b)
    T_fs      = T_s(delta_e) + T_h + c d(delta)/dt       (in contact; 0 inside the gap)
    dT_h/dt   = k_h (d delta/dt - |d delta/dt| T_h / T_hyst)   (Dahl hysteresis)
    J_o w_o'  = T_fs - T_ob(w_o, z_ob) - shaft_out_tau
    T_wg      = T_fs g(phi_wg) + T_ib + T_mesh + T_ripple     (torque taken at the WG)

T_ob is the output bearing (LuGre static + viscous, bristle z_ob in the RK4 state), T_ib and
T_mesh the input bearing and the tooth mesh (LuGre at the imposed WG velocity, bristles advanced
with the exact ``lugre_step``, as ``lugre_advance``).  ``housing_tz`` is the exact momentum balance
of the unit (conventions rule 8).  Equations, choices and limits: docs/physics/harmonic_drive.md.

Speed: the output-body law and its RK4 are closures built once in ``initialize`` (no attribute look-ups
and no closure construction per step), with a branch-free version for the default configuration.
"""

import math

from sada_physics import SadaSlave, lugre_advance, smooth_friction, substeps


class HarmonicDrive(SadaSlave):
    __slots__ = ("_flex", "_integrate")  # closures over the parameters (initialize), not state

    description = ("Harmonic Drive 1:N after Taghirad & Belanger 1998: compliance (linear or K1/K2/K3, "
                   "Dahl hysteresis), damping, bearing and mesh friction, backlash, kinematic error")

    # FMI min/max of the parameters with a physical range (build_fmus.py declares them in the
    # modelDescription; the master refuses a value outside before the run)
    LIMITS = {
        "ratio": (1, None), "stiffness_k1": (0.0, None), "stiffness_k2": (0.0, None), "stiffness_k3": (0.0, None),
        "torque_t1": (0.0, None), "torque_t2": (0.0, None), "stiffness": (0.0, None),
        "structural_damping": (0.0, None), "output_inertia": (0.0, None), "input_bearing_coulomb": (0.0, None),
        "input_bearing_viscous": (0.0, None), "mesh_static": (0.0, None), "mesh_coulomb": (0.0, None),
        "mesh_stribeck_velocity": (0.0, None), "mesh_viscous": (0.0, None), "output_bearing_coulomb": (0.0, None),
        "output_bearing_viscous": (0.0, None), "backlash": (0.0, None), "load_inertia": (0.0, None),
        "stiffness_hysteresis": (0.0, None), "bearing_ripple_order": (0.0, None), "input_presliding": (0.0, None),
        "output_presliding": (0.0, None), "smooth_velocity_input": (0.0, None),
        "smooth_velocity_output": (0.0, None), "input_time_reference": (0.0, 1.0),
    }
    PARAMETERS = (
        # --- datasheet [harmonic_drive], same names and values ---
        ("ratio", 160, "", "Reduction ratio N (wave generator turns per output turn)"),
        ("stiffness_k1", 1.0e4, "N.m/rad", "Piecewise stiffness K1 below torque_t1 (stiffness_model 1)"),
        ("stiffness_k2", 1.4e4, "N.m/rad", "Piecewise stiffness K2 between torque_t1 and torque_t2"),
        ("stiffness_k3", 1.6e4, "N.m/rad", "Piecewise stiffness K3 above torque_t2"),
        ("torque_t1", 3.9, "N.m", "First breakpoint torque T1 of the piecewise stiffness"),
        ("torque_t2", 12.0, "N.m", "Second breakpoint torque T2 of the piecewise stiffness"),
        ("stiffness", 1.4e4, "N.m/rad", "Torsional stiffness of the linear model (stiffness_model 0)"),
        ("structural_damping", 5.0, "N.m.s/rad", "Structural damping c of the flexspline (output side)"),
        ("output_inertia", 2.0e-3, "kg.m2", "Flexspline + output flange inertia"),
        ("input_bearing_coulomb", 5.0e-4, "N.m", "Input (WG) bearing static = Coulomb friction, at the WG"),
        ("input_bearing_viscous", 1.0e-5, "N.m.s/rad", "Input (WG) bearing viscous friction, at the WG"),
        ("mesh_static", 2.0e-3, "N.m", "Tooth-mesh static (breakaway) friction, at the WG"),
        ("mesh_coulomb", 1.5e-3, "N.m", "Tooth-mesh Coulomb friction, at the WG"),
        ("mesh_stribeck_velocity", 0.02, "rad/s", "Tooth-mesh Stribeck velocity, at the WG"),
        ("mesh_viscous", 2.0e-5, "N.m.s/rad", "Tooth-mesh viscous friction, at the WG"),
        ("output_bearing_coulomb", 0.03, "N.m", "Output bearing static = Coulomb friction"),
        ("output_bearing_viscous", 0.2, "N.m.s/rad", "Output bearing viscous friction"),
        ("backlash", 0.0, "rad", "Total backlash width b at the output (dead zone of the deflection)"),
        ("kinematic_error_2x", 0.0, "rad", "Kinematic error amplitude A2 at 2x WG rotation, at the output"),
        # --- unit parameters ---
        ("load_inertia", 0.0, "kg.m2", "Load rigidly attached to the output flange (J_o = output + load)"),
        ("stiffness_model", 0, "", "Compliance law: 0 linear stiffness, 1 piecewise K1/K2/K3 (odd)"),
        ("stiffness_hysteresis", 0.0, "N.m", "Half-width T_hyst of the compliance Dahl hysteresis (0 off)"),
        ("kinematic_error_1x", 0.0, "rad", "Kinematic error amplitude A1 at 1x WG rotation, at the output"),
        ("kinematic_error_1x_phase", 0.0, "rad", "Phase p1 of the 1x kinematic error"),
        ("kinematic_error_2x_phase", 0.0, "rad", "Phase p2 of the 2x kinematic error"),
        ("bearing_ripple", 0.0, "N.m", "Bearing torque ripple amplitude at the WG (0 off)"),
        ("bearing_ripple_order", 4.37, "1", "Order of the bearing ripple per WG revolution (non-integer)"),
        ("bearing_ripple_phase", 0.0, "rad", "Phase of the bearing ripple"),
        ("input_presliding", 2.5e-4, "rad", "Presliding displacement of input bearing and mesh (at the WG)"),
        ("output_presliding", 1.0e-5, "rad", "Presliding displacement of the output bearing"),
        ("friction_model", 0, "", "Friction law: 0 LuGre (stick-slip), 1 smooth tanh (references)"),
        ("smooth_velocity_input", 1.0e-2, "rad/s", "Velocity scale of the smooth law at the WG"),
        ("smooth_velocity_output", 1.0e-4, "rad/s", "Velocity scale of the smooth law at the output"),
        ("initial_output_angle", 0.0, "rad", "Output angle at zero WG angle (assembly phase theta_0)"),
        ("input_time_reference", 0.0, "1", "Time within the macro step at which the received WG motion "
         "applies, as a fraction of the step: 0 start (Jacobi), 1 end (Gauss-Seidel with the motor first); "
         "set by the master when the scenario does not (docs/physics/CONVENTIONS_FOR_UNITS.md rule 12)"),
        ("initial_state", "rest", "", "Start: rest (zero deflection, output at rest) or steady (output "
         "co-rotating at steady_speed g, flexspline deflected under the sliding friction and the load)"),
        ("steady_speed", 0.0, "rad/s", "Wave-generator speed of the steady start (the motor's commanded speed)"),
    )
    INPUTS = (
        ("shaft_in_phi", 0.0, "rad", "Wave-generator angle from the motor"),
        ("shaft_in_w", 0.0, "rad/s", "Wave-generator speed from the motor"),
        ("shaft_out_tau", 0.0, "N.m", "Torque taken by the downstream unit (slip ring) at the output"),
    )
    OUTPUTS = (
        ("shaft_in_tau", "N.m", "Torque the Harmonic Drive takes at the wave generator (end of step)", ()),
        ("shaft_out_phi", "rad", "Output body angle (flexspline + flange + load)", ()),
        ("shaft_out_w", "rad/s", "Output body speed", ()),
        ("housing_tz", "N.m", "Circular-spline and bearing reaction on the housing about z (step average)",
         ()),
        ("flexspline_torque", "N.m", "Torque transmitted by the flexspline T_fs (spring+hysteresis+damping)",
         ()),
        ("deflection", "rad", "Torsional deflection delta = theta_k - phi_out (incl. backlash)", ()),
        ("angular_momentum", "N.m.s", "Output body angular momentum J_o w_o", ()),
    )

    # --- initialisation ------------------------------------------------------------------
    def initialize(self):
        if not 0.0 <= self.input_time_reference <= 1.0:
            self.fail("input_time_reference must be in [0, 1]")
        for name, start, _unit, _desc in self.PARAMETERS:
            v = getattr(self, name)
            if isinstance(start, float) and not math.isfinite(v):
                self.fail(f"parameter {name} = {v} is not finite")
        if self.ratio < 1:
            self.fail(f"ratio = {self.ratio} must be at least 1")
        j_o = self.output_inertia + self.load_inertia
        if self.output_inertia < 0.0 or self.load_inertia < 0.0 or j_o <= 0.0:
            self.fail("output_inertia and load_inertia must be >= 0 with a positive sum")
        if self.stiffness_model not in (0, 1):
            self.fail(f"stiffness_model = {self.stiffness_model} must be 0 (linear) or 1 (piecewise)")
        if self.friction_model not in (0, 1):
            self.fail(f"friction_model = {self.friction_model} must be 0 (LuGre) or 1 (smooth)")
        for name in ("stiffness", "structural_damping", "input_bearing_coulomb", "input_bearing_viscous",
                     "mesh_static", "mesh_coulomb", "mesh_stribeck_velocity", "mesh_viscous",
                     "output_bearing_coulomb", "output_bearing_viscous", "backlash",
                     "stiffness_hysteresis", "bearing_ripple"):
            if getattr(self, name) < 0.0:
                self.fail(f"{name} = {getattr(self, name)} must not be negative")
        if self.stiffness_model == 1:
            if min(self.stiffness_k1, self.stiffness_k2, self.stiffness_k3) <= 0.0:
                self.fail("stiffness_k1, stiffness_k2, stiffness_k3 must be positive (stiffness_model 1)")
            if not 0.0 < self.torque_t1 <= self.torque_t2:
                self.fail("piecewise stiffness needs 0 < torque_t1 <= torque_t2")
        if self.friction_model == 0:
            if self.input_presliding <= 0.0 and max(self.input_bearing_coulomb, self.mesh_static,
                                                    self.mesh_coulomb) > 0.0:
                self.fail("input_presliding must be positive with LuGre friction (friction_model 0)")
            if self.output_presliding <= 0.0 and self.output_bearing_coulomb > 0.0:
                self.fail("output_presliding must be positive with LuGre friction (friction_model 0)")
        else:
            if self.smooth_velocity_input <= 0.0 or self.smooth_velocity_output <= 0.0:
                self.fail("smooth_velocity_input and smooth_velocity_output must be positive "
                          "(friction_model 1)")

        n = float(self.ratio)
        self._j = j_o
        # compliance
        pw = self.stiffness_model == 1
        if pw:
            k1, k2, k3 = self.stiffness_k1, self.stiffness_k2, self.stiffness_k3
            t1, t2 = self.torque_t1, self.torque_t2
            d1 = t1 / k1
            d2 = d1 + (t2 - t1) / k2
            k_small, k_max = k1, max(k1, k2, k3)
        else:
            k1 = k2 = k3 = t1 = t2 = d1 = d2 = 0.0
            k_small = k_max = self.stiffness
        t_hyst = self.stiffness_hysteresis
        hyst = t_hyst > 0.0 and k_small > 0.0
        kh = k_small if hyst else 0.0
        a1, a2 = self.kinematic_error_1x, self.kinematic_error_2x
        ke = a1 != 0.0 or a2 != 0.0
        lugre = self.friction_model == 0
        f_ob = self.output_bearing_coulomb
        lugre_out = lugre and f_ob > 0.0
        smooth_out = (not lugre) and f_ob > 0.0
        sig_ob = f_ob / self.output_presliding if lugre_out else 0.0
        b_ob = self.output_bearing_viscous
        # rate bound that does not depend on the state (1/s)
        rate = max(math.sqrt((k_max + kh) / j_o), self.structural_damping / j_o, b_ob / j_o)
        if lugre_out:
            rate = max(rate, math.sqrt(sig_ob / j_o))
        if smooth_out:
            rate = max(rate, f_ob / (self.smooth_velocity_output * j_o))
        # Flexspline law and output-body RK4: closures over the constants, built once (slots: not
        # part of the state snapshot).
        self._flex, self._integrate = _output_body(
            1.0 / n, self.initial_output_angle, ke, a1, self.kinematic_error_1x_phase, a2,
            self.kinematic_error_2x_phase, pw, self.stiffness, k1, k2, k3, t1, t2, d1, d2, 0.5 * self.backlash,
            self.structural_damping, hyst, kh, t_hyst, 1.0 / j_o, lugre_out, smooth_out, f_ob, sig_ob, b_ob,
            self.smooth_velocity_output, rate, 2.0 if a2 != 0.0 else (1.0 if a1 != 0.0 else 0.0),
            kh / t_hyst if hyst else 0.0)
        # input side (imposed WG velocity)
        self._lugre_in = lugre
        pre = self.input_presliding
        self._sig_ib = self.input_bearing_coulomb / pre if lugre and pre > 0.0 else 0.0
        # bristle stiffness from the breakaway level (the larger of static and Coulomb)
        self._sig_m = max(self.mesh_static, self.mesh_coulomb) / pre if lugre and pre > 0.0 else 0.0
        # mesh Stribeck level g_m(v) = Fc + (Fs - Fc) exp(-(v/vs)^2) (sada_physics.stribeck_level)
        self._mesh_stribeck = self.mesh_stribeck_velocity > 0.0 and self.mesh_static != self.mesh_coulomb
        self._mesh_dg = self.mesh_static - self.mesh_coulomb
        self._b_in = self.input_bearing_viscous + self.mesh_viscous
        self._ripple = self.bearing_ripple != 0.0
        # states
        phi_wg = self.shaft_in_phi
        # zero deflection at start: theta_k(phi_wg)
        tk = phi_wg * (1.0 / n) + self.initial_output_angle
        if ke:
            tk += a1 * math.sin(phi_wg + self.kinematic_error_1x_phase) + a2 * math.sin(
                2.0 * phi_wg + self.kinematic_error_2x_phase)
        self._phi = tk
        self._w = 0.0
        self._z = 0.0     # output bearing bristle (rad)
        self._th = 0.0    # hysteresis torque T_h (N.m)
        self._zib = 0.0   # input bearing bristle (rad at the WG)
        self._zm = 0.0    # mesh bristle (rad at the WG)
        self.housing_tz = 0.0
        self._steady_pending = False
        w_pub = self.shaft_in_w
        if self.initial_state == "steady":
            # the load downstream is not known before the first step: 0 here, the held input then
            w_pub = self.steady_speed
            self._steady_set(phi_wg, w_pub, 0.0)
            self._steady_pending = True
        elif self.initial_state != "rest":
            self.fail(f"initial_state {self.initial_state!r} is not valid; choose rest or steady")
        self._publish(phi_wg, w_pub)

    def _steady_set(self, phi_wg: float, w_in: float, tau_down: float) -> None:
        """Steady state at WG angle ``phi_wg`` and speed ``w_in`` under the downstream load ``tau_down``.

        Output co-rotating with the ideal output: w_o = w_in g(phi_wg), so d delta/dt = 0 and the
        damper carries nothing.  Output bearing and input bristles in sliding, z = sgn(v) g(v)/sigma0
        (the steady solution of the LuGre law at constant v): T_ob = F_o sgn(w_o) + b_o w_o (smooth
        law: F_o tanh(w_o/v_s) + b_o w_o).  Output body J_o w_o' = 0: T_fs = T_ob + tau_down, and
        the deflection solves T_s(delta_e) + T_h(delta_e) = T_fs, with the hysteresis element
        loaded monotonically from 0 (dT_h/d delta = k_h (1 - T_h/T_hyst)):
        T_h = T_hyst (1 - exp(-k_h |delta_e| / T_hyst)) sgn(delta_e); delta = delta_e + sgn b/2.
        """
        _, _, tk, gear = self._flex(phi_wg, w_in, 0.0, 0.0, 0.0)  # delta at phi_o = 0 is theta_k
        w_o = w_in * gear
        f_o = self.output_bearing_coulomb
        t_ob = self.output_bearing_viscous * w_o
        z_ob = 0.0
        if f_o > 0.0 and w_o != 0.0:
            if self.friction_model == 0:
                z_ob = math.copysign(self.output_presliding, w_o)  # F_o / sigma0_o
                t_ob += math.copysign(f_o, w_o)
            else:
                t_ob += f_o * math.tanh(w_o / self.smooth_velocity_output)
        t_fs = t_ob + tau_down
        a, t_h = self._steady_deflection(abs(t_fs))
        delta = math.copysign(a + 0.5 * self.backlash, t_fs) if a > 0.0 else 0.0
        self._phi = tk - delta
        self._w = w_o
        self._z = z_ob
        self._th = math.copysign(t_h, t_fs)
        if self._lugre_in and w_in != 0.0:
            g = self.mesh_coulomb
            if self._mesh_stribeck:
                r = w_in / self.mesh_stribeck_velocity
                g = g + self._mesh_dg * math.exp(-r * r)
            self._zib = math.copysign(self.input_bearing_coulomb, w_in) / self._sig_ib if self._sig_ib > 0.0 else 0.0
            self._zm = math.copysign(g, w_in) / self._sig_m if self._sig_m > 0.0 else 0.0

    def _steady_deflection(self, t: float) -> tuple[float, float]:
        """Contact deflection a = |delta_e| >= 0 and hysteresis torque T_h carrying the torque t >= 0."""
        if t == 0.0:
            return 0.0, 0.0
        t_hyst = self.stiffness_hysteresis
        pw = self.stiffness_model == 1
        if not pw and t_hyst <= 0.0:
            if not self.stiffness > 0.0:
                self.fail("steady start: the flexspline has no stiffness to carry the steady torque")
            return t / self.stiffness, 0.0  # linear spring: delta_e = T / K exactly
        k1, k2, k3 = self.stiffness_k1, self.stiffness_k2, self.stiffness_k3
        t1, t2 = self.torque_t1, self.torque_t2
        k_small = k1 if pw else self.stiffness
        d1 = t1 / k1 if pw else 0.0
        d2 = d1 + (t2 - t1) / k2 if pw else 0.0

        def carried(a: float) -> tuple[float, float]:
            if pw:
                ts = k1 * a if a <= d1 else (t1 + k2 * (a - d1) if a <= d2 else t2 + k3 * (a - d2))
            else:
                ts = self.stiffness * a
            th = t_hyst * (1.0 - math.exp(-k_small * a / t_hyst)) if t_hyst > 0.0 and k_small > 0.0 else 0.0
            return ts + th, th

        k_min = min(k1, k2, k3) if pw else self.stiffness
        if not k_min > 0.0:
            self.fail("steady start: the flexspline has no stiffness to carry the steady torque")
        lo, hi = 0.0, t / k_min  # carried(a) >= k_min a: the root is below t / k_min
        for _ in range(200):  # bisection of the monotone law to the float resolution
            mid = 0.5 * (lo + hi)
            if mid <= lo or mid >= hi:
                break
            if carried(mid)[0] < t:
                lo = mid
            else:
                hi = mid
        return hi, carried(hi)[1]

    def advance(self, t, h):
        if not h > 0.0:
            self.fail(f"communication step size {h} must be positive")
        w_in = self.shaft_in_w
        # the received angle refers to t + r h; the WG angle at the step start is:
        phi_in = self.shaft_in_phi - self.input_time_reference * h * w_in
        tau = self.shaft_out_tau
        if self._steady_pending:  # the steady state under the load and at the WG angle now received
            self._steady_pending = False
            w_pub = self._w  # the speed published at initialisation: the momentum booked from t0
            self._steady_set(phi_in, w_in, tau)
            self._w = w_pub
        received = self.shaft_in_tau  # what the motor applies during this step (rule 8)
        w0 = self._w
        self._phi, w1, self._z, self._th = self._integrate(phi_in, w_in, tau, h, self._phi, w0, self._z, self._th)
        self._w = w1
        # Input bearing and mesh bristles at the imposed (constant over the step) WG velocity:
        # the exact solution over h equals the composition of exact sub-step solutions.
        if self._lugre_in:
            fc = self.input_bearing_coulomb
            self._zib = lugre_advance(self._zib, w_in, h, fc, self._sig_ib)
            g = self.mesh_coulomb
            if self._mesh_stribeck:
                r = w_in / self.mesh_stribeck_velocity
                g = g + self._mesh_dg * math.exp(-r * r)
            self._zm = lugre_advance(self._zm, w_in, h, g, self._sig_m)
        # Momentum balance of the unit over the step (exact): received - delivered - J dw/h.
        self.housing_tz = received - tau - self._j * (w1 - w0) / h
        self._publish(phi_in + w_in * h, w_in)

    def _publish(self, phi_wg: float, w_in: float):
        """Outputs at the current state for WG angle ``phi_wg`` (end of step)."""
        w = self._w
        # phi_wg + w_in * 0.0 is the stage-time-0 angle phi_in + w_in s of the right-hand side (equal to
        # phi_wg but for -0.0 and infinities; kept so that the outputs stay bit for bit the same)
        tfs, _, delta, gear = self._flex(phi_wg + w_in * 0.0, w_in, self._phi, w, self._th)
        if self._lugre_in:
            t_in = self._sig_ib * self._zib + self._sig_m * self._zm
        else:
            v = self.smooth_velocity_input
            t_in = (smooth_friction(w_in, self.input_bearing_coulomb, self.input_bearing_coulomb, 0.0, v)
                    + smooth_friction(w_in, self.mesh_coulomb, self.mesh_static,
                                      self.mesh_stribeck_velocity, v))
        t_in += self._b_in * w_in
        if self._ripple:
            t_in += self.bearing_ripple * math.sin(self.bearing_ripple_order * phi_wg
                                                   + self.bearing_ripple_phase)
        self.shaft_in_tau = tfs * gear + t_in
        self.shaft_out_phi = self._phi
        self.shaft_out_w = w
        self.flexspline_torque = tfs
        self.deflection = delta
        self.angular_momentum = self._j * w


# --- output-body dynamics ----------------------------------------------------------------
def _output_body(inv_n, theta0, ke, ke1, p1, ke2, p2, pw, k_lin, k1, k2, k3, t1, t2, d1, d2, hb, c, hyst, kh,
                 t_hyst, j_inv, lugre_out, smooth_out, f_ob, sig_ob, b_ob, v_so, rate0, ke_order, kh_over_th):
    """Return ``(flex, integrate)`` for the output body, the unit's constants bound in once.

    ``flex(pwg, w_in, phi, w, th)``: flexspline law ``(T_fs, dT_h/dt, delta, gear)`` at WG angle
    ``pwg`` and WG speed ``w_in`` (module docstring).  ``integrate(phi_in, w_in, tau, h, phi, w, z,
    th)``: RK4 of ``(phi_o, w_o, z_ob, T_h)`` over the macro step with the WG angle ``phi_in + w_in s``
    at each stage time ``s``; returns the new state.  The default configuration (linear spring, no
    backlash, kinematic error or hysteresis, LuGre output bearing) gets branch-free versions that do
    the same operations.
    """
    sin = math.sin
    cos = math.cos
    tanh = math.tanh

    def flex_general(pwg, w_in, phi, w, th):
        if ke:
            x1 = pwg + p1
            x2 = 2.0 * pwg + p2
            tk = pwg * inv_n + theta0 + ke1 * sin(x1) + ke2 * sin(x2)
            gear = inv_n + ke1 * cos(x1) + 2.0 * ke2 * cos(x2)
        else:
            tk = pwg * inv_n + theta0
            gear = inv_n
        delta = tk - phi
        dd = w_in * gear - w
        contact = True
        de = delta
        if hb > 0.0:
            if delta > hb:
                de = delta - hb
            elif delta < -hb:
                de = delta + hb
            else:
                contact = False
        if contact:
            if pw:
                a = de if de >= 0.0 else -de
                if a <= d1:
                    ts = k1 * a
                elif a <= d2:
                    ts = t1 + k2 * (a - d1)
                else:
                    ts = t2 + k3 * (a - d2)
                if de < 0.0:
                    ts = -ts
            else:
                ts = k_lin * de
            tfs = ts + c * dd
            if hyst:
                tfs += th
                dth = kh * (dd - abs(dd) * th / t_hyst)
            else:
                dth = 0.0
        else:
            tfs = 0.0
            # unloaded inside the gap: the Dahl element relaxes with the relative motion
            dth = -kh * abs(dd) * th / t_hyst if hyst else 0.0
        return tfs, dth, delta, gear

    def rhs(pwg, w_in, tau, phi, w, z, th):
        """(w_o', z_ob', T_h'); phi_o' = w_o."""
        tfs, dth, _, _ = flex_general(pwg, w_in, phi, w, th)
        if lugre_out:
            tob = sig_ob * z + b_ob * w
            dz = w - sig_ob * abs(w) * z / f_ob
        elif smooth_out:
            tob = f_ob * tanh(w / v_so) + b_ob * w
            dz = 0.0
        else:
            tob = b_ob * w
            dz = 0.0
        return (tfs - tob - tau) * j_inv, dz, dth

    def integrate(phi_in, w_in, tau, h, y0, y1, y2, y3):
        # rate terms fixed over the step: the bound and the kinematic-error frequency (the maximum
        # below does not depend on the order in which its terms are compared)
        rate_in = rate0
        if ke:
            r = abs(w_in) * ke_order
            if r > rate_in:
                rate_in = r
        aw_in = abs(w_in) * inv_n
        # RK4 with the sub-step re-sized from the state at every sub-step (rate * dt <= 0.5,
        # the rule of sada_physics.substeps): the LuGre bristle rate sigma0 |w| / Fc grows with
        # the speed reached inside the step, so a count fixed at the step start is not enough.
        s = 0.0
        dt_max = None
        while s < h:
            # fastest eigenvalue magnitude (1/s) at the current output speed
            rate = rate_in
            if lugre_out:
                r = sig_ob * abs(y1) / f_ob
                if r > rate:
                    rate = r
            if hyst:
                r = kh_over_th * (aw_in + abs(y1))
                if r > rate:
                    rate = r
            if dt_max is None:  # first sub-step: the count from the rate at the step start
                dt_max = h / substeps(h, rate)
            dt = 0.5 / rate if rate * dt_max > 0.5 else dt_max
            if s + dt > h * (1.0 - 1e-12):
                dt = h - s
            hd = 0.5 * dt
            d6 = dt / 6.0
            p_mid = phi_in + w_in * (s + hd)  # WG angle of the two mid-point stages
            # stages a, b, c, e; the phi derivative of a stage is its w argument (a0 = y1, b0, c0, e0)
            a1, a2, a3 = rhs(phi_in + w_in * s, w_in, tau, y0, y1, y2, y3)
            b0 = y1 + hd * a1
            b1, b2, b3 = rhs(p_mid, w_in, tau, y0 + hd * y1, b0, y2 + hd * a2, y3 + hd * a3)
            c0 = y1 + hd * b1
            c1, c2, c3 = rhs(p_mid, w_in, tau, y0 + hd * b0, c0, y2 + hd * b2, y3 + hd * b3)
            e0 = y1 + dt * c1
            e1, e2, e3 = rhs(phi_in + w_in * (s + dt), w_in, tau, y0 + dt * c0, e0, y2 + dt * c2, y3 + dt * c3)
            y0 += d6 * (y1 + 2.0 * (b0 + c0) + e0)
            y1 += d6 * (a1 + 2.0 * (b1 + c1) + e1)
            y2 += d6 * (a2 + 2.0 * (b2 + c2) + e2)
            y3 += d6 * (a3 + 2.0 * (b3 + c3) + e3)
            s += dt
        return y0, y1, y2, y3

    # --- the default configuration: the functions above without their branches ---
    def flex_default(pwg, w_in, phi, w, th):
        delta = pwg * inv_n + theta0 - phi
        return k_lin * delta + c * (w_in * inv_n - w), 0.0, delta, inv_n

    def integrate_default(phi_in, w_in, tau, h, y0, y1, y2, y3):
        # integrate() with the stage derivatives written out (no call per stage): T_fs = K delta
        # + c (w_in / N - w), J w' = T_fs - (sigma0 z + b w) - tau, z' = w - sigma0 |w| z / F_o.
        # T_h (y3) stays 0 without hysteresis.
        wg = w_in * inv_n
        rate = rate0
        r = sig_ob * abs(y1) / f_ob
        if r > rate:
            rate = r
        # substeps(h, rate) is 1 for h rate 2 <= 1 (the usual case): then skip the call
        dt_max = h if h * rate * 2.0 <= 1.0 else h / substeps(h, rate)
        s = 0.0
        while True:
            dt = 0.5 / rate if rate * dt_max > 0.5 else dt_max
            if s + dt > h * (1.0 - 1e-12):
                dt = h - s
            hd = 0.5 * dt
            d6 = dt / 6.0
            tk_mid = (phi_in + w_in * (s + hd)) * inv_n + theta0  # theta_k of the two mid-point stages
            # stage a at (phi, w, z) = (y0, y1, y2)
            tfs = k_lin * ((phi_in + w_in * s) * inv_n + theta0 - y0) + c * (wg - y1)
            a1 = (tfs - (sig_ob * y2 + b_ob * y1) - tau) * j_inv
            a2 = y1 - sig_ob * abs(y1) * y2 / f_ob
            # stage b
            phi = y0 + hd * y1
            b0 = y1 + hd * a1
            z = y2 + hd * a2
            tfs = k_lin * (tk_mid - phi) + c * (wg - b0)
            b1 = (tfs - (sig_ob * z + b_ob * b0) - tau) * j_inv
            b2 = b0 - sig_ob * abs(b0) * z / f_ob
            # stage c
            phi = y0 + hd * b0
            c0 = y1 + hd * b1
            z = y2 + hd * b2
            tfs = k_lin * (tk_mid - phi) + c * (wg - c0)
            c1 = (tfs - (sig_ob * z + b_ob * c0) - tau) * j_inv
            c2 = c0 - sig_ob * abs(c0) * z / f_ob
            # stage e
            phi = y0 + dt * c0
            e0 = y1 + dt * c1
            z = y2 + dt * c2
            tfs = k_lin * ((phi_in + w_in * (s + dt)) * inv_n + theta0 - phi) + c * (wg - e0)
            e1 = (tfs - (sig_ob * z + b_ob * e0) - tau) * j_inv
            e2 = e0 - sig_ob * abs(e0) * z / f_ob
            y0 += d6 * (y1 + 2.0 * (b0 + c0) + e0)
            y1 += d6 * (a1 + 2.0 * (b1 + c1) + e1)
            y2 += d6 * (a2 + 2.0 * (b2 + c2) + e2)
            s += dt
            if not s < h:
                return y0, y1, y2, y3
            # rate at the state reached, for the next sub-step
            rate = rate0
            r = sig_ob * abs(y1) / f_ob
            if r > rate:
                rate = r

    if lugre_out and not (ke or hb > 0.0 or pw or hyst):
        return flex_default, integrate_default
    return flex_general, integrate
