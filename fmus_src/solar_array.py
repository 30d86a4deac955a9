"""SolarArray: flexible appendage, first torsional mode clamped at the root (docs/architecture.md section 4).

The root (hub) moves with the shaft; the modal body (inertia J, angle phi_m, speed w_m) hangs
on a torsional spring k and damper c from the root:

    k = J (2 pi f1)^2,   c = 2 zeta J (2 pi f1)
    J w_m' = tau,   tau = k (phi_r - phi_m) + c (w_r - w_m)      (tau = shaft_in_tau)

Co-simulation scheme (exact angular momentum by construction):

- during a macro step the modal body is driven by exactly the torque this unit published at
  the start of the step (the torque the root was charged), so it moves as a free body under a
  constant torque, integrated exactly: w_m += tau h / J, phi_m += h (w_old + w_new) / 2.
  No internal sub-steps are needed;
- the torque published at the end of the step is the one that acts during the *next* step, so
  the spring and damper are evaluated at the middle of that step: the modal angle
  phi_m + (h/2) w_m, the root angle predicted from the held inputs phi_r + p h w_r (p =
  ``root_prediction - input_time_reference``: 1.5 when the inputs are the values at the start
  of the step (Jacobi, r = 0), 0.5 when the root unit has already stepped (Gauss-Seidel, r = 1)),
  and the damper implicitly at the mid-step modal speed w_m + (h/2) tau / J:
      tau = [k (phi_r + p h w_r - phi_m - h w_m / 2) + c (w_r - w_m)] / (1 + c h / (2 J)).
  With the root fixed this is symplectic Euler in (phi_m + h w_m / 2, w_m): no numerical
  damping of the mode, and the damper term decays by (1 - zeta w h)/(1 + zeta w h) per step.

Cross loads from the centre-of-gravity offset (no gravity): CoG p = (r cos phi_m, r sin phi_m, a),
a_cog = r (-w^2 cos phi - alpha sin phi, -w^2 sin phi + alpha cos phi, 0), alpha = tau / J,
F = -m a_cog on the housing, M = p x F: Tx = -a Fy, Ty = a Fx; the z moment goes through the
shaft (housing_tz = 0).  See docs/physics/solar_array.md.
"""

import math

from pythonfmu.enums import Fmi2Status
from sada_physics import SadaSlave

TWO_PI = 2.0 * math.pi
COUPLING_LIMIT = 0.1  # docs/architecture.md section 4: coupling frequency of a bond below 0.1 / H


class SolarArray(SadaSlave):
    description = "Solar array: first torsional mode on a spring+damper to the root, CoG cross loads"

    # FMI min/max of the parameters with a physical range (build_fmus.py declares them in the
    # modelDescription; the master refuses a value outside before the run)
    LIMITS = {
        "inertia": (0.0, None), "first_frequency": (0.0, None), "damping_ratio": (0.0, None),
        "hub_inertia": (0.0, None), "mass": (0.0, None), "input_time_reference": (0.0, 1.0),
    }
    PARAMETERS = (
        ("inertia", 150.0, "kg.m2", "Modal inertia J of the first torsional mode about z"),
        ("first_frequency", 1.5, "Hz", "First torsional frequency f1, clamped at the root"),
        ("damping_ratio", 0.005, "1", "Modal damping ratio zeta"),
        ("hub_inertia", 2.0, "kg.m2", "Yoke/root inertia rigidly on the output flange (belongs to the "
         "Harmonic Drive load_inertia; used here only for the coupling check; 0: no check)"),
        ("mass", 100.0, "kg", "Array mass m (cross loads)"),
        ("cog_radial_offset", 0.02, "m", "Radial offset r of the centre of gravity from the z axis"),
        ("cog_axial_offset", 1.2, "m", "Axial distance a of the centre of gravity from the interface"),
        ("initial_modal_deflection", 0.0, "rad", "Initial modal angle minus root angle"),
        ("root_prediction", 1.5, "1", "Root-angle prediction horizon in macro steps from the start of "
         "the step to the middle of the next one (docs/physics/solar_array.md); the horizon used is "
         "root_prediction - input_time_reference, 0 turns it off"),
        ("input_time_reference", 0.0, "1", "Time within the macro step at which the received root motion "
         "applies, as a fraction of the step: 0 start (Jacobi), 1 end (Gauss-Seidel with the upstream unit "
         "first); set by the master when the scenario does not"),
        ("initial_state", "rest", "", "Start: rest or steady (modal body co-rotating with the root at "
         "steady_speed, placed on the root angle received at the first step)"),
        ("steady_speed", 0.0, "rad/s", "Root speed of the steady start (the commanded output speed)"),
    )
    INPUTS = (
        ("shaft_in_phi", 0.0, "rad", "Root (output flange) angle"),
        ("shaft_in_w", 0.0, "rad/s", "Root (output flange) speed"),
    )
    OUTPUTS = (
        ("shaft_in_tau", "N.m", "Torque the array takes at its root (acts during the next step)", ()),
        ("housing_fx", "N", "Force on the housing along x from the CoG offset", ()),
        ("housing_fy", "N", "Force on the housing along y from the CoG offset", ()),
        ("housing_fz", "N", "Force on the housing along z (0: no axial acceleration)", ()),
        ("housing_tx", "N.m", "Moment on the housing about x at the interface", ()),
        ("housing_ty", "N.m", "Moment on the housing about y at the interface", ()),
        ("housing_tz", "N.m", "Moment on the housing about z (0: goes through the shaft)", ()),
        ("modal_angle", "rad", "Angle of the modal body phi_m", ()),
        ("modal_speed", "rad/s", "Speed of the modal body w_m", ()),
        ("angular_momentum", "N.m.s", "Angular momentum of the modal body J w_m", ()),
    )

    def initialize(self):
        if self.inertia <= 0.0 or self.first_frequency <= 0.0:
            self.fail("inertia and first_frequency must be > 0")
        if self.damping_ratio < 0.0 or self.hub_inertia < 0.0 or self.mass < 0.0:
            self.fail("damping_ratio, hub_inertia and mass must be >= 0")
        if self.root_prediction < 0.0:
            self.fail("root_prediction must be >= 0")
        if not 0.0 <= self.input_time_reference <= 1.0:
            self.fail("input_time_reference must be in [0, 1]")
        j = self.inertia
        wn = TWO_PI * self.first_frequency
        self._inv_j = 1.0 / j
        self._k = j * wn * wn
        self._c = 2.0 * self.damping_ratio * j * wn
        self._wn = wn
        # coupled (hub + modal body) mode if the hub were free: sqrt(k (1/J + 1/J_hub))
        self._w_couple = (math.sqrt(self._k * (1.0 / j + 1.0 / self.hub_inertia))
                          if self.hub_inertia > 0.0 else 0.0)
        self._h = -1.0  # macro step for which _inv_d holds
        self._inv_d = 1.0
        self._h_checked = 0.0  # largest macro step checked against the coupling rule
        # root-angle prediction horizon p (macro steps) and m r of the cross loads, fixed for the run
        self._pred = (self.root_prediction - self.input_time_reference if self.root_prediction > 0.0
                      else 0.0)
        self._mr = self.mass * self.cog_radial_offset
        self._phi = self.shaft_in_phi + self.initial_modal_deflection
        w_r = self.shaft_in_w
        self._steady_pending = False
        if self.initial_state == "steady":
            # Co-rotating with the root: the spring carries k d0 (d0 = initial_modal_deflection), the
            # damper nothing; the root angle is known at the first step (the upstream chain places it).
            w_r = self.steady_speed
            self._steady_pending = True
        elif self.initial_state != "rest":
            self.fail(f"initial_state {self.initial_state!r} is not valid; choose rest or steady")
        self._w = w_r  # the modal body starts at the root speed
        self._tau = self._k * (self.shaft_in_phi - self._phi) + self._c * (w_r - self._w)
        self.housing_fz = 0.0  # no axial acceleration
        self.housing_tz = 0.0  # the z moment goes through the shaft
        self._publish(self._tau, self._phi, self._w)

    def _check_coupling(self, h):
        self._h_checked = h
        x1 = self._wn * h
        x2 = self._w_couple * h
        if x1 > COUPLING_LIMIT or x2 > COUPLING_LIMIT:
            wmax = max(self._wn, self._w_couple)
            self.log(f"{self.modelName}: macro step {h:g} s too large for the array coupling: "
                     f"2 pi f1 h = {x1:.3g}, sqrt(k (1/J + 1/hub_inertia)) h = {x2:.3g} "
                     f"(limit {COUPLING_LIMIT}); use h <= {COUPLING_LIMIT / wmax:.3g} s "
                     f"or the iterative algorithm", Fmi2Status.warning)

    def advance(self, t, h):
        if h > self._h_checked:
            self._check_coupling(h)
        if h != self._h:
            self._h = h
            self._inv_d = 1.0 / (1.0 + 0.5 * self._c * h * self._inv_j)
        if self._steady_pending:
            # modal body on the root angle at the step start (conventions rule 12) plus d0; its speed
            # stays the one published at initialisation (the momentum booked from t0)
            self._steady_pending = False
            self._phi = (self.shaft_in_phi - self.input_time_reference * h * self.shaft_in_w
                         + self.initial_modal_deflection)
        tau = self._tau
        w0 = self._w
        w1 = w0 + tau * h * self._inv_j
        self._w = w1
        self._phi = phi = self._phi + 0.5 * h * (w0 + w1)
        w_r = self.shaft_in_w
        dq = self.shaft_in_phi + self._pred * h * w_r - (phi + 0.5 * h * w1)
        self._tau = tau = (self._k * dq + self._c * (w_r - w1)) * self._inv_d
        self._publish(tau, phi, w1)

    def _publish(self, tau, phi, w):
        """Outputs for the root torque ``tau`` and the modal state ``phi``, ``w``."""
        alpha = tau * self._inv_j
        cp = math.cos(phi)
        sp = math.sin(phi)
        mr = self._mr
        w2 = w * w
        fx = mr * (w2 * cp + alpha * sp)   # -m a_cog,x
        fy = mr * (w2 * sp - alpha * cp)   # -m a_cog,y
        a = self.cog_axial_offset
        self.shaft_in_tau = tau
        self.housing_fx = fx
        self.housing_fy = fy
        self.housing_tx = -a * fy
        self.housing_ty = a * fx
        self.modal_angle = phi
        self.modal_speed = w
        self.angular_momentum = self.inertia * w
