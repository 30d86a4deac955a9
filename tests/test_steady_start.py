"""Steady start of the flight chain (issue 16, item 1): scenario option, settle time, ringing warning.

Operating point of the paper's DoE (scenarios/doe/paper_fig14_microsteps.toml): 2.8 full steps/s
(electrical frequency 0.7 Hz, detent line 2.8 Hz, micro-step rate 179 Hz), 0.4 A, 64 micro-steps,
the flight chain with the solar array (first mode about 1.06 Hz on the flexspline, damping ratio
0.005, time constant about 30 s).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from conftest import ROOT, load_with_fmus

from cosim.errors import InputError
from cosim.model.scenario import load_scenario

FLIGHT = ROOT / "scenarios" / "septa24_flight_microstep.toml"
DOE_POINT = {"sade.step_rate": 2.8, "sade.peak_current": 0.4}
W_CMD = 0.5 * math.pi * 2.8 / 50 / 160  # rad/s at the output: (pi/2) f_m / Nr / N
T_ELECTRICAL = 4.0 / 2.8  # s: one electrical period holds whole periods of every drive line


def test_loader_derives_steady_parameters_after_overrides(all_fmus):
    sc = load_with_fmus(FLIGHT, all_fmus, DOE_POINT)
    assert sc.experiment.initial_state == "steady"  # the flight default
    u = {n: s.parameters for n, s in sc.units.items()}
    assert u["sade"]["initial_state"] == "steady" and u["sade"]["coil_resistance"] == 30.0
    assert u["motor"]["steady_speed"] == pytest.approx(W_CMD * 160, rel=1e-15)
    assert u["hd"]["steady_speed"] == pytest.approx(W_CMD * 160, rel=1e-15)  # the wave generator's
    for n in ("slip_ring", "solar_array"):
        assert u[n]["initial_state"] == "steady" and u[n]["steady_speed"] == pytest.approx(W_CMD, rel=1e-15)
    assert "initial_state" not in u["loads"]
    # a later override (as the DoE applies them) is carried into the derived parameters
    from cosim.model.scenario import apply_overrides

    apply_overrides(sc, {"sade.direction": -1, "motor.temperature": 70.0})
    assert sc.units["solar_array"].parameters["steady_speed"] == pytest.approx(-W_CMD, rel=1e-15)
    assert sc.units["sade"].parameters["coil_resistance"] == pytest.approx(30.0 * (1 + 0.00393 * 50), rel=1e-15)


def test_rest_start_sets_nothing_and_bad_value_is_refused():
    sc = load_scenario(ROOT / "scenarios" / "breadboard.toml")
    assert sc.experiment.initial_state == "rest"
    assert not any("initial_state" in s.parameters or "steady_speed" in s.parameters for s in sc.units.values())
    rest = load_scenario(FLIGHT, {"experiment.initial_state": "rest"})
    assert not any("steady_speed" in s.parameters for s in rest.units.values())
    with pytest.raises(InputError, match="initial_state"):
        load_scenario(FLIGHT, {"experiment.initial_state": "moving"})


def test_settle_time_from_the_slowest_excited_mode(tmp_path):
    """No settle_time: 3 time constants of the slowest mode the start excites (steady_start.py).

    From rest the array mode on the series of its root spring k = J (2 pi 1.5 Hz)^2 and the
    flexspline K = 1.4e4 N.m/rad, damped by the array damper c = 2 zeta J 2 pi f1 on the share
    K/(k+K) of the modal displacement and the flexspline's c_s = 5 + 0.2 N.m.s/rad on the share
    k/(k+K): tau = 2 J / (c (K/(k+K))^2 + c_s (k/(k+K))^2) = 60.6 s (the [0:5] Hz line of a run from
    rest decays by -6 % from [2, 6] s to [6, 10] s: tau = 65 s).  Steady: the hub mode,
    tau = 2 J_o / c_s = 2 x 2.002 / 5.2 = 0.770 s."""
    text = FLIGHT.read_text().replace("settle_time = 1.0", "")
    path = tmp_path / FLIGHT.name
    for rel in ("params/", "requirements/"):  # the copy's relative paths point back to scenarios/
        text = text.replace(f'"{rel}', f'"{ROOT}/scenarios/{rel}')
    path.write_text(text.replace('"../build/', f'"{ROOT}/build/'))
    wn = 2 * math.pi * 1.5
    k, c, big_k, c_s = 150.0 * wn**2, 2 * 0.005 * 150.0 * wn, 1.4e4, 5.2
    share = big_k / (k + big_k)
    rest = load_scenario(path, {"experiment.initial_state": "rest"})
    tau = 2 * 150.0 / (c * share**2 + c_s * (1 - share) ** 2)
    assert tau == pytest.approx(60.6, abs=0.05)
    assert rest.analysis["settle_time"] == pytest.approx(3.0 * tau, rel=1e-12)
    steady = load_scenario(path)
    assert steady.analysis["settle_time"] == pytest.approx(3.0 * 2.0 * 2.002 / 5.2, rel=1e-12)


def test_ringing_warning_on_a_decaying_line_only():
    from cosim.analysis.ringing import ringing

    t = np.arange(0.0, 10.0, 1e-3)
    stationary = 0.04 * np.sin(2 * math.pi * 2.8 * t)
    decaying = 0.5 * np.exp(-t / 30.0) * np.sin(2 * math.pi * 1.06 * t)  # the array mode from rest
    bands = [(0.0, 5.0), (5.0, 20.0)]
    assert ringing(t, {"Tz": stationary}, bands, settle_time=1.0) == []
    r = ringing(t, {"Tz": stationary + decaying}, bands, settle_time=1.0)
    assert len(r) == 1 and r[0]["f_lo"] == 0.0
    # halves of the 9 s window: centres 4.5 s apart, exp(-4.5/30) - 1 = -13.9 % (flat-top: 0.1 %)
    assert r[0]["change"] == pytest.approx(math.exp(-4.5 / 30.0) - 1.0, abs=0.01)
    assert "not stationary" in r[0]["message"]
    # a stationary neighbour 0.3 Hz away (unresolved by 4.5 s halves) beats: not judged, no warning
    beat = stationary + 0.01 * np.sin(2 * math.pi * 3.1 * t)
    assert ringing(t, {"Tz": beat}, bands, settle_time=1.0) == []


@pytest.fixture(scope="module")
def steady_run(all_fmus):
    from cosim.engine.master import run_scenario

    def run(state: str, stop: float):
        from cosim.model.scenario import on_step_grid

        stop = on_step_grid(0.0, stop, 1e-4)  # the steps the run takes (the flight scenario's step)
        sc = load_with_fmus(FLIGHT, all_fmus, {**DOE_POINT, "experiment.stop": stop,
                                                "experiment.initial_state": state, "experiment.progress": False})
        res = run_scenario(sc, record=["hd.shaft_out_w", "solar_array.modal_speed", "loads.Tz"], progress=False)
        return res.time, {c: res.data[:, i] for i, c in enumerate(res.columns)}

    return run


def test_output_at_commanded_speed_from_t0(steady_run):
    """Steady start: output and array at the commanded speed from t = 0.

    The steady state itself carries the drive's ripple (micro-step and 2.8 Hz detent lines): the
    output speed swings by +-14.3 %, the array's by +-5 % (measured); the bounds are 20 % and 10 %.
    A start from rest violates both (output from 0, array overshooting to twice the speed).  Over
    one electrical period, which holds whole periods of every drive line, the mean speeds must be
    the commanded speed: the floor quantiser leaves the rotor at most one of the period's 256
    micro-steps behind (0.39 %); measured -0.14 % (output), -0.23 % (array), from rest -1.2 %,
    -1.3 %; bound 0.5 %."""
    t, x = steady_run("steady", T_ELECTRICAL)
    w, wm = x["hd.shaft_out_w"] / W_CMD, x["solar_array.modal_speed"] / W_CMD
    assert w[0] == pytest.approx(1.0, rel=1e-12) and wm[0] == pytest.approx(1.0, rel=1e-12)
    assert np.max(np.abs(w - 1.0)) < 0.20
    assert np.max(np.abs(wm - 1.0)) < 0.10
    span = t[-1] - t[0]
    assert abs(np.trapezoid(w, t) / span - 1.0) < 0.005
    assert abs(np.trapezoid(wm, t) / span - 1.0) < 0.005


@pytest.mark.slow
def test_strongest_low_band_line_is_stationary(steady_run):
    """Issue 16 criterion: the strongest [0:5] Hz Tz line of the windows [2, 10] s and [10, 20] s of
    one run agree within 5 %.  From rest: 0.507 N.m at 1.0 Hz and 0.438 N.m at 1.1 Hz (+15.6 %, the
    array mode ringing down); steady: 0.03735 N.m at 2.75-2.8 Hz in both (the detent line, -0.01 %)."""
    from cosim.analysis.spectra import amplitude_spectrum

    t, x = steady_run("steady", 20.0)
    tz = x["loads.Tz"]
    peaks = []
    for lo, hi in ((2.0, 10.0), (10.0, 20.0)):
        sel = (t >= lo) & (t < hi)
        f, a = amplitude_spectrum(tz[sel], 1.0 / (t[1] - t[0]))
        band = (f > 0) & (f < 5.0)
        peaks.append(float(np.max(a[band])))
    assert peaks[0] == pytest.approx(peaks[1], rel=0.05)


def test_derived_parameters_follow_the_scenario_and_never_replace_the_users(all_fmus):
    from cosim.model.scenario import apply_overrides

    sc = load_with_fmus(FLIGHT, all_fmus)
    assert sc.units["motor"].parameters["steady_speed"] > 0
    apply_overrides(sc, {"experiment.initial_state": "rest"})  # a DoE factor on the start
    assert not any(n in s.parameters for s in sc.units.values() for n in ("steady_speed", "initial_state"))
    user = load_with_fmus(FLIGHT, all_fmus, {"sade.coil_resistance": 31.5})
    assert user.units["sade"].parameters["coil_resistance"] == 31.5  # the user's value, not R(T)
    assert user.units["sade"].parameters["initial_state"] == "steady"
