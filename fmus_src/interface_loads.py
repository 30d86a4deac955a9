"""InterfaceLoads: loads at the SADM mounting flange (docs/architecture.md sections 3 and 4).

Each output is the sum of the housing loads of up to six units (unconnected slots stay 0):

    Fx = sum_i housing_fx_i, ..., Tz = sum_i housing_tz_i

Optionally (``mount_frequency`` > 0) a second-order mount or dynamometer table sits between
the SADM and the sensor; each channel then reads the mount response y:

    y'' + 2 zeta wn y' + wn^2 y = wn^2 u,   wn = 2 pi mount_frequency, zeta = mount_damping

with u the sum held over the macro step, integrated with RK4 over n = substeps(h, rate)
sub-steps.  The ODE is linear with a held input, so the n RK4 sub-steps are composed once per
step size into one 2x2 transition (the same numbers, one multiply-add per channel).
The mount starts at rest at the initial sums (no start-up transient).
See docs/physics/interface_loads.md.
"""

import math
from operator import attrgetter

from sada_physics import SadaSlave, substeps

CHANNELS = ("fx", "fy", "fz", "tx", "ty", "tz")
OUT_NAMES = ("Fx", "Fy", "Fz", "Tx", "Ty", "Tz")
SLOTS = 6
_CH = range(len(CHANNELS))  # channel indices


def _inputs_of(channel: str) -> tuple:
    return tuple(f"housing_{channel}_{j}" for j in range(1, SLOTS + 1))


_GETTERS = tuple(attrgetter(*_inputs_of(ch)) for ch in CHANNELS)
_ALL_INPUTS = attrgetter(*(name for ch in CHANNELS for name in _inputs_of(ch)))  # channel by channel


def _channel_output(index: int, channel: str):
    """Read-only property: plain sum of the six inputs, or the mount state when it is on."""
    getter = attrgetter(*_inputs_of(channel))

    def value(self):
        if self._mount:
            return self._y[index]
        a, b, c, d, e, f = getter(self)
        return a + b + c + d + e + f

    return property(value)


def _mat_mul(a, b):
    return (a[0] * b[0] + a[1] * b[2], a[0] * b[1] + a[1] * b[3],
            a[2] * b[0] + a[3] * b[2], a[2] * b[1] + a[3] * b[3])


class InterfaceLoads(SadaSlave):
    description = "Interface loads: sum of the housing loads, optional second-order mount"

    # FMI min/max of the parameters with a physical range (build_fmus.py declares them in the
    # modelDescription; the master refuses a value outside before the run)
    LIMITS = {
        "mount_frequency": (0.0, None), "mount_damping": (0.0, None),
    }
    PARAMETERS = (
        ("mount_frequency", 0.0, "Hz", "Natural frequency of the mount/dynamometer (0: off, plain sum)"),
        ("mount_damping", 0.05, "1", "Damping ratio of the mount/dynamometer"),
    )
    INPUTS = tuple(
        (name, 0.0, "N" if ch[0] == "f" else "N.m",
         f"Housing {'force' if ch[0] == 'f' else 'moment'} {ch[1]} of unit slot {name[-1]}")
        for ch in CHANNELS for name in _inputs_of(ch)
    )
    OUTPUTS = tuple(
        (out, "N" if ch[0] == "f" else "N.m",
         f"Interface {'force' if ch[0] == 'f' else 'moment'} {ch[1]}: sum of the housing loads "
         f"(through the mount when mount_frequency > 0)", _inputs_of(ch))
        for out, ch in zip(OUT_NAMES, CHANNELS, strict=True)
    )

    # class-level default: the properties are read (start values) before initialize()
    _mount = False

    Fx = _channel_output(0, "fx")
    Fy = _channel_output(1, "fy")
    Fz = _channel_output(2, "fz")
    Tx = _channel_output(3, "tx")
    Ty = _channel_output(4, "ty")
    Tz = _channel_output(5, "tz")

    def _sums(self):
        return tuple([sum(g(self)) for g in _GETTERS])

    def _make_getter(self, names: tuple):
        if names == OUT_NAMES:  # the master's request: all six outputs, one Python call for get_real
            return type(self)._outputs
        return super()._make_getter(names)

    def _outputs(self):
        """(Fx, Fy, Fz, Tx, Ty, Tz): the six properties above in one call, the same sums."""
        if self._mount:
            return self._y
        (fx1, fx2, fx3, fx4, fx5, fx6, fy1, fy2, fy3, fy4, fy5, fy6, fz1, fz2, fz3, fz4, fz5, fz6,
         tx1, tx2, tx3, tx4, tx5, tx6, ty1, ty2, ty3, ty4, ty5, ty6, tz1, tz2, tz3, tz4, tz5, tz6) = _ALL_INPUTS(self)
        return (fx1 + fx2 + fx3 + fx4 + fx5 + fx6, fy1 + fy2 + fy3 + fy4 + fy5 + fy6,
                fz1 + fz2 + fz3 + fz4 + fz5 + fz6, tx1 + tx2 + tx3 + tx4 + tx5 + tx6,
                ty1 + ty2 + ty3 + ty4 + ty5 + ty6, tz1 + tz2 + tz3 + tz4 + tz5 + tz6)

    def initialize(self):
        if self.mount_frequency < 0.0 or self.mount_damping < 0.0:
            self.fail("mount_frequency and mount_damping must be >= 0")
        self._mount = self.mount_frequency > 0.0
        wn = 2.0 * math.pi * self.mount_frequency
        z = self.mount_damping
        self._wn = wn
        # fastest eigenvalue magnitude of the mount (overdamped: the fast real root)
        self._rate = wn * (z + math.sqrt(z * z - 1.0)) if z > 1.0 else wn
        self._h = -1.0  # macro step for which the transition below holds
        self._trans = (1.0, 0.0, 0.0, 1.0, 0.0, 0.0)
        self._y = self._sums() if self._mount else (0.0,) * len(CHANNELS)
        self._v = (0.0,) * len(CHANNELS)

    def _transition(self, h):
        """(A00, A01, A10, A11, B0, B1): n RK4 sub-steps of x' = M x + g u, composed."""
        wn = self._wn
        n = substeps(h, self._rate)
        dt = h / n
        m = (0.0, 1.0, -wn * wn, -2.0 * self.mount_damping * wn)
        a = tuple(dt * x for x in m)              # dt M
        a2 = _mat_mul(a, a)
        a3 = _mat_mul(a2, a)
        # phi = I + A/2 + A^2/6 + A^3/24;  P = I + A phi;  Q = dt phi g, g = (0, wn^2)
        phi = tuple((1.0 if i in (0, 3) else 0.0) + a[i] / 2.0 + a2[i] / 6.0 + a3[i] / 24.0
                    for i in range(4))
        ap = _mat_mul(a, phi)
        p = (1.0 + ap[0], ap[1], ap[2], 1.0 + ap[3])
        g1 = wn * wn
        q = (dt * phi[1] * g1, dt * phi[3] * g1)
        # compose n sub-steps: x_{j+1} = P x_j + Q u
        big = (1.0, 0.0, 0.0, 1.0)
        bq = (0.0, 0.0)
        for _ in range(n):
            big = _mat_mul(p, big)
            bq = (p[0] * bq[0] + p[1] * bq[1] + q[0], p[2] * bq[0] + p[3] * bq[1] + q[1])
        self._h = h
        self._trans = (big[0], big[1], big[2], big[3], bq[0], bq[1])

    def advance(self, t, h):
        if self._mount:  # (the mount step in its own method: no closure cells to set up here)
            self._mount_step(h)

    def _mount_step(self, h):
        if h != self._h:
            self._transition(h)
        a00, a01, a10, a11, b0, b1 = self._trans
        us = self._sums()
        ys = self._y
        vs = self._v
        # indexed list comprehensions: twice as fast as generators over zip(strict=True)
        self._y = tuple([a00 * ys[i] + a01 * vs[i] + b0 * us[i] for i in _CH])
        self._v = tuple([a10 * ys[i] + a11 * vs[i] + b1 * us[i] for i in _CH])
