"""SlipRing: massless brush friction on the output shaft (docs/architecture.md section 4).

The slip ring passes the Harmonic Drive output motion rigidly to the solar array and adds
the brush friction torque F to the torque the upstream side must deliver:

    shaft_out_phi = shaft_in_phi,   shaft_out_w = shaft_in_w          (rigid, feed-through)
    shaft_in_tau  = F + shaft_out_tau                                   (massless)
    F = sigma0 z + viscous w + n                    friction_model = 0 (LuGre, Fs = Fc)
    F = coulomb tanh(w / smooth_velocity) + viscous w + n   friction_model = 1
    dz/dt = w - sigma0 |w| z / coulomb,   sigma0 = coulomb / presliding

z (bristle deflection) is advanced exactly over each macro step at the held velocity
(``lugre_step``, as ``lugre_advance``).  n is the brush noise: an Ornstein-Uhlenbeck process
(first-order low-pass white noise) discretised exactly per macro step,
    n' = a n + sqrt(1 - a^2) noise_rms g,   a = exp(-2 pi noise_bandwidth h),
g standard normal from SplitMix64 (state on self, so get/set FMU state replays it).

Momentum: the upstream body is charged, during a step, the ``shaft_in_tau`` published at
the start of the step; the slip ring has no inertia, so the torque it puts on the housing over
the step is exactly the friction published at the start of the step (``housing_tz``).
See docs/physics/slip_ring.md.
"""

import math

from sada_physics import SadaSlave, SplitMix64, lugre_advance, smooth_friction

_MASK64 = (1 << 64) - 1


class SlipRing(SadaSlave):
    description = "Slip ring: LuGre static+viscous brush friction with optional brush noise"

    # FMI min/max of the parameters with a physical range (build_fmus.py declares them in the
    # modelDescription; the master refuses a value outside before the run)
    LIMITS = {
        "coulomb": (0.0, None), "viscous": (0.0, None), "noise_rms": (0.0, None), "noise_bandwidth": (0.0, None),
        "presliding": (0.0, None), "smooth_velocity": (0.0, None),
    }
    PARAMETERS = (
        ("coulomb", 0.05, "N.m", "Brush Coulomb (= static) friction torque Fc"),
        ("viscous", 0.05, "N.m.s/rad", "Brush viscous friction coefficient"),
        ("noise_rms", 0.0, "N.m", "Brush noise torque, stationary rms (0: off)"),
        ("noise_bandwidth", 50.0, "Hz", "Brush noise -3 dB bandwidth (first-order low-pass)"),
        ("noise_seed", 1, "", "Seed of the brush noise generator (SplitMix64)"),
        ("presliding", 1.0e-5, "rad", "LuGre presliding displacement: sigma0 = coulomb / presliding"),
        ("friction_model", 0, "", "Friction law: 0 LuGre (stick-slip), 1 smooth tanh (references)"),
        ("smooth_velocity", 1.0e-4, "rad/s", "Velocity scale of the smooth law (friction_model = 1)"),
        ("initial_state", "rest", "", "Start: rest (bristle relaxed, friction at the start speed) or steady "
         "(brushes sliding at steady_speed: the upstream unit is charged the sliding friction from t0)"),
        ("steady_speed", 0.0, "rad/s", "Shaft speed of the steady start"),
    )
    INPUTS = (
        ("shaft_in_phi", 0.0, "rad", "Harmonic Drive output angle"),
        ("shaft_in_w", 0.0, "rad/s", "Harmonic Drive output speed"),
        ("shaft_out_tau", 0.0, "N.m", "Torque taken by the solar array"),
    )
    OUTPUTS = (
        ("shaft_out_phi", "rad", "Angle passed to the solar array (= shaft_in_phi)", ("shaft_in_phi",)),
        ("shaft_out_w", "rad/s", "Speed passed to the solar array (= shaft_in_w)", ("shaft_in_w",)),
        ("shaft_in_tau", "N.m", "Torque taken from the Harmonic Drive: friction + shaft_out_tau",
         ("shaft_out_tau",)),
        ("friction_torque", "N.m", "Brush friction torque F at the current state (incl. noise)", ()),
        ("housing_tz", "N.m", "Brush reaction torque on the housing about z (step average)", ()),
    )
    _OUT_NAMES = tuple(name for name, *_ in OUTPUTS)

    # --- direct feed-through outputs ------------------------------------------------
    @property
    def shaft_out_phi(self):
        return self.shaft_in_phi

    @property
    def shaft_out_w(self):
        return self.shaft_in_w

    @property
    def shaft_in_tau(self):
        return self.friction_torque + self.shaft_out_tau

    def _make_getter(self, names: tuple):
        if names == self._OUT_NAMES:  # the master's request: all outputs, one Python call for get_real
            return type(self)._outputs
        return super()._make_getter(names)

    def _outputs(self):
        """The outputs in table order (the properties above, in one function call)."""
        f = self.friction_torque
        return self.shaft_in_phi, self.shaft_in_w, f + self.shaft_out_tau, f, self.housing_tz

    # --- life cycle -------------------------------------------------------------------
    def initialize(self):
        if self.coulomb < 0.0 or self.viscous < 0.0 or self.noise_rms < 0.0:
            self.fail("coulomb, viscous and noise_rms must be >= 0")
        if self.noise_rms > 0.0 and self.noise_bandwidth <= 0.0:
            self.fail("noise_bandwidth must be > 0 when noise_rms > 0")
        if self.friction_model not in (0, 1):
            self.fail(f"friction_model must be 0 (LuGre) or 1 (smooth), got {self.friction_model}")
        if self.friction_model == 0 and self.presliding <= 0.0:
            self.fail("presliding must be > 0")
        if self.friction_model == 1 and self.smooth_velocity <= 0.0:
            self.fail("smooth_velocity must be > 0")
        self._sigma0 = self.coulomb / self.presliding if self.friction_model == 0 else 0.0
        self._smooth = self.friction_model == 1
        self._noisy = self.noise_rms > 0.0
        self._lambda = 2.0 * math.pi * self.noise_bandwidth
        self._noise_h = -1.0  # macro step for which _noise_a, _noise_b hold
        self._noise_a = 0.0
        self._noise_b = 0.0
        self._z = 0.0
        self._rng = int(self.noise_seed) & _MASK64
        self._noise = 0.0
        if self.noise_rms > 0.0:
            # start in the stationary distribution: no start-up transient of the rms
            self._rng, g = SplitMix64.gauss(self._rng)
            self._noise = self.noise_rms * g
        w0 = self.shaft_in_w
        if self.initial_state == "steady":
            # sliding bristle z = sgn(w) Fc / sigma0 (steady solution of the LuGre law): F = Fc sgn(w) + b w
            w0 = self.steady_speed
            if self._sigma0 > 0.0 and w0 != 0.0:
                self._z = math.copysign(self.presliding, w0)
        elif self.initial_state != "rest":
            self.fail(f"initial_state {self.initial_state!r} is not valid; choose rest or steady")
        self.friction_torque = self._friction(w0)
        self.housing_tz = 0.0

    def _friction(self, w: float) -> float:
        if self._smooth:
            c = self.coulomb
            f = smooth_friction(w, c, c, 0.0, self.smooth_velocity)
        else:
            f = self._sigma0 * self._z
        return f + self.viscous * w + self._noise

    def advance(self, t, h):
        w = self.shaft_in_w
        # torque the upstream body was charged during this step (published at its start)
        self.housing_tz = self.friction_torque
        sigma0 = self._sigma0
        if sigma0 > 0.0:
            # Fs = Fc: the Stribeck level is the Coulomb level (sada_physics.stribeck_level)
            self._z = lugre_advance(self._z, w, h, self.coulomb, sigma0)
        if self._noisy:
            if h != self._noise_h:
                a = math.exp(-self._lambda * h)
                self._noise_h = h
                self._noise_a = a
                self._noise_b = math.sqrt(1.0 - a * a) * self.noise_rms
            self._rng, g = SplitMix64.gauss(self._rng)
            self._noise = self._noise_a * self._noise + self._noise_b * g
        self.friction_torque = self._friction(w)
