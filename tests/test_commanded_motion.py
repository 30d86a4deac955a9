"""Commanded motion (issue 16, item 2): SADE inputs ``step_rate_command`` and ``direction_command``.

With ``motion_command = "input"`` the position in full steps integrates the commanded signed rate,
zero-order held from the first controller sample of the step that receives it
(docs/physics/sade.md, "Commanded motion"):

    s(t_k) = s(t_0) + sum_j f_j d_j T        (T = 1 / controller_rate, one sample per step here)

so the quantised electrical angle is theta_q = floor(mu s + 1e-9) pi / (2 mu).
"""

from __future__ import annotations

import math

import pytest
from unit_driver import UnitDriver

H = 1.0e-4  # s, macro step = controller period
MU = 16
NR = 50
DTHETA = 0.5 * math.pi / MU  # rad, one micro-step of electrical angle


def profile(k: int) -> tuple[float, float]:
    """(rate in full steps/s, direction) of step k: ramp 0 -> 50 /s over 0.4 s, stop 0.2 s,
    reverse at 20 /s for 0.1 s, stop."""
    t = k * H
    if t < 0.4:
        return 125.0 * t, 1.0
    if t < 0.6:
        return 0.0, 1.0
    if t < 0.7:
        return 20.0, -1.0
    return 0.0, -1.0


def test_electrical_angle_integrates_the_command(build_fmu):
    """Ramp, stop, reversal: theta_q follows the integral of the held command to the floor
    quantiser's one micro-step (float rounding of the re-based affine law: 1e-9 of a step)."""
    d = UnitDriver(build_fmu("Sade"), {"microsteps": MU, "motion_command": "input", "step_rate": 7.0,
                                       "dac_bits": 0})
    try:
        s = 0.0  # full steps at the current sample
        for k in range(8000):
            f, direction = profile(k)
            d.step(H, {"step_rate_command": f, "direction_command": direction})
            theta_q = d.get("electrical_angle")
            # the floor quantiser: theta_q <= (pi/2) s < theta_q + one micro-step (round-off 1e-9)
            assert theta_q <= 0.5 * math.pi * s + 1e-9
            assert 0.5 * math.pi * s < theta_q + DTHETA + 1e-9
            s += f * math.copysign(1.0, direction) * H
        # ramp 0.5 * 50 * 0.4 = 10 steps minus the zero-order hold's half step (125 * 0.4 * H / 2),
        # then 2 steps back
        assert s == pytest.approx(10.0 - 125.0 * 0.4 * H / 2 - 2.0, abs=1e-9)
    finally:
        d.close()


def test_parameter_mode_ignores_the_inputs(build_fmu):
    d = UnitDriver(build_fmu("Sade"), {"microsteps": MU, "step_rate": 100.0})
    try:
        for _ in range(100):
            d.step(H, {"step_rate_command": 1000.0, "direction_command": -1.0})
        assert d.get("microstep_count") == math.floor(MU * 100.0 * 99 * H + 1e-9)  # sample 99 at 9.9 ms
    finally:
        d.close()


def test_rotor_follows_ramp_and_holds_at_stop(build_fmu):
    """SADE + motor (datasheet, free rotor with its hysteresis drag and detent), upstream first.

    After the ramp the rotor has turned by the integral of the command: Nr phi is within the static
    load angle asin((Tmh + Td) / (Km I)) = 0.053 rad of theta_q (a lost or extra micro-step would be
    0.098 rad off).  During the stop it holds: theta_q is constant and the rotor stays within that
    angle of it, its mean over the last 50 ms within 2e-3 rad (electrical) of the 50 ms before
    (the stop's ringing decays at bm / (2 Jr) = 10 1/s and more, with the drag)."""
    ip = 0.4
    sade = UnitDriver(build_fmu("Sade"), {"microsteps": MU, "motion_command": "input", "peak_current": ip,
                                          "step_rate": 0.0})
    motor = UnitDriver(build_fmu("StepperMotor"), {})
    try:
        i1 = i2 = 0.0
        x, theta = [], []
        for k in range(6000):  # ramp 0.4 s then stop 0.2 s
            f, direction = profile(k)
            sade.step(H, {"coil1_i": i1, "coil2_i": i2, "step_rate_command": f, "direction_command": direction})
            motor.step(H, {"coil1_v": sade.get("coil1_v"), "coil2_v": sade.get("coil2_v"), "shaft_out_tau": 0.0})
            i1, i2 = motor.get("coil1_i"), motor.get("coil2_i")
            x.append(NR * motor.get("shaft_out_phi"))
            theta.append(sade.get("electrical_angle"))
        integral = 0.5 * math.pi * (10.0 - 125.0 * 0.4 * H / 2)  # rad, electrical
        assert theta[-1] == pytest.approx(math.floor(integral / DTHETA + 1e-9) * DTHETA, abs=1e-12)
        lag = math.asin((2.0e-3 + 0.01) / (0.6 * ip))
        assert abs(x[-1] - theta[-1]) < lag
        assert abs(x[-1] - integral) < lag + DTHETA
        hold = slice(4000, 6000)  # 0.4 - 0.6 s
        assert len(set(theta[hold])) == 1
        assert max(abs(v - theta[-1]) for v in x[4100:6000]) < lag
        late, before = x[5500:6000], x[5000:5500]
        assert abs(sum(late) / len(late) - sum(before) / len(before)) < 2e-3
    finally:
        sade.close()
        motor.close()
