"""The SADE of the monolithic reference: the discrete controller, float for float as fmus_src/sade.py."""

from __future__ import annotations

import math

HALF_PI = 0.5 * math.pi
SAMPLE_TOL = 1.0e-9  # same quantiser tolerance as fmus_src/sade.py
MODES = ("microstep", "fullstep_current", "fullstep_voltage")


class SadeController:
    """One sample of the Sade FMU's loop per call (``sample(k, i1, i2) -> (v1, v2)``)."""

    def __init__(self, q: dict):
        mode = q["mode"]
        if mode not in MODES:
            raise ValueError(f"sade.mode {mode!r} unknown")
        self.mode_id = MODES.index(mode)
        mu = int(q["microsteps"]) if self.mode_id == 0 else 1
        self.mu = mu
        self.n4 = 4 * mu
        dtheta = HALF_PI / mu
        exact = ((1.0, 0.0), (0.0, 1.0), (-1.0, 0.0), (0.0, -1.0))
        cos_t, sin_t = [], []
        for r in range(4 * mu):
            if r % mu == 0:
                c, s = exact[r // mu]
            else:
                c, s = math.cos(r * dtheta), math.sin(r * dtheta)
            cos_t.append(c)
            sin_t.append(s)
        self.cos_t, self.sin_t = cos_t, sin_t
        self.rate = float(q["controller_rate"])
        self.s0 = float(q["initial_electrical_angle"]) / HALF_PI
        self.srd = float(q["step_rate"]) * int(q["direction"])
        self.fwd = int(q["direction"]) > 0
        self.width = float(q["width"])
        self.gate = self.mode_id != 0 and self.width < 1.0
        self.amp1 = float(q["peak_current"])
        self.amp2 = (1.0 + float(q["gain_error_coil2"])) * float(q["peak_current"])
        self.off1 = float(q["offset_coil1"])
        self.off2 = float(q["offset_coil2"])
        bits = int(q["dac_bits"])
        if bits > 0:
            self.lsb = 2.0 * float(q["dac_full_scale"]) / (1 << bits)
            self.code_min = -(1 << (bits - 1))
            self.code_max = (1 << (bits - 1)) - 1
        else:
            self.lsb = 0.0
            self.code_min = self.code_max = 0
        self.vs = float(q["supply_voltage"])
        self.kp = float(q["kp"])
        self.kiT = float(q["ki"]) / self.rate
        self.peak_voltage = float(q["peak_voltage"])
        self.x1 = 0.0
        self.x2 = 0.0

    def _dac(self, i: float) -> float:
        lsb = self.lsb
        if lsb == 0.0:
            return i
        code = math.floor(i / lsb + 0.5)
        code = min(max(code, self.code_min), self.code_max)
        return code * lsb

    def _pi(self, r: float, i: float, x: float):
        vs = self.vs
        e = r - i
        vu = self.kp * e + x
        if vu > vs:
            v, integ = vs, e < 0.0
        elif vu < -vs:
            v, integ = -vs, e > 0.0
        else:
            v, integ = vu, True
        if integ:
            x += self.kiT * e
            x = vs if x > vs else (-vs if x < -vs else x)
        return v, x

    def sample(self, k: int, i1: float, i2: float):
        xs = (self.s0 + self.srd * (k / self.rate)) * self.mu
        n = math.floor(xs + SAMPLE_TOL)
        m = n % self.n4
        p1, p2 = self.cos_t[m], self.sin_t[m]
        if self.gate:
            frac = xs - n
            on = (frac + SAMPLE_TOL < self.width) if self.fwd else (1.0 - frac <= self.width + SAMPLE_TOL)
            if not on:
                p1 = p2 = 0.0
        vs = self.vs
        if self.mode_id == 2:
            v1 = min(max(self.peak_voltage * p1, -vs), vs)
            v2 = min(max(self.peak_voltage * p2, -vs), vs)
            return v1, v2
        r1 = self.amp1 * p1 + self.off1
        r2 = self.amp2 * p2 + self.off2
        if self.lsb != 0.0:
            r1 = self._dac(r1)
            r2 = self._dac(r2)
        v1, self.x1 = self._pi(r1, i1, self.x1)
        v2, self.x2 = self._pi(r2, i2, self.x2)
        return v1, v2
