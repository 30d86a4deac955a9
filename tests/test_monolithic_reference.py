"""Co-simulation master against the monolithic reference model (cosim/verification/monolithic.py).

Method and numbers: docs/verification.md.  Breadboard chain (SADE microstep 16, 0.4 A,
50 full steps/s -> motor -> Harmonic Drive + 0.5 kg m^2 dummy -> slip ring), smooth friction
(``friction_model = 1`` in motor, Harmonic Drive and slip ring) in both models.

Definitions used throughout:

- the co-simulation records at t_j the *step average* of the interface torque over
  [t_{j-1}, t_j] (``housing_tz`` of each unit, summed by InterfaceLoads with direct
  feed-through); the reference returns the same step average, integrated from its own torques;
- NRMSE = RMS(Tz_cosim - Tz_ref) / RMS(Tz_ref - mean(Tz_ref)) over all communication points
  of the window except t = 0 (the error keeps any bias; the normalisation removes the mean);
- the SADE runs at a fixed 10 kHz; macro steps 1e-4, 5e-5, 2.5e-5 s divide its period, so it
  samples the current at the same instants in every run and holds its voltage in between.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from unit_driver import UnitDriver

from cosim.engine.master import run_scenario
from cosim.model.scenario import load_scenario
from cosim.verification.monolithic import (
    SadeController,
    nrmse,
    params_from_scenario,
    simulate_breadboard_reference,
)

ROOT = Path(__file__).resolve().parents[1]
BREADBOARD = ROOT / "scenarios" / "breadboard.toml"
FLIGHT = ROOT / "scenarios" / "septa24_flight_microstep.toml"
SMOOTH = {"motor.friction_model": 1, "hd.friction_model": 1, "slip_ring.friction_model": 1}
STEPS = (1.0e-4, 5.0e-5, 2.5e-5)  # s, macro steps of the convergence study
WINDOW = 0.3  # s, window of the convergence study (runtime; the 2 s case is marked slow)
RTOL = 1.0e-9  # reference tolerance: its own error is < 1e-6 of the ripple (test below)


def scenario(build_fmu, path: Path, **overrides):
    """Load a scenario with overrides; its FMUs replaced by the session's freshly built ones."""
    ov = {"experiment.progress": False}
    ov.update(overrides)
    sc = load_scenario(path, ov)
    for spec in sc.units.values():
        spec.fmu = build_fmu(spec.fmu.stem)  # scenario files name FMUs after their model class
    return sc


def breadboard(build_fmu, h: float, stop: float, algorithm: str = "gauss-seidel"):
    ov = dict(SMOOTH)
    ov.update({"experiment.step": h, "experiment.stop": stop, "experiment.algorithm": algorithm})
    return scenario(build_fmu, BREADBOARD, **ov)


def cosim(sc, extra=()):
    rec = list(dict.fromkeys(list(sc.record) + list(extra)))
    r = run_scenario(sc, record=rec, progress=False)
    assert r.completed, r.error
    return r


def coarsen(ref, m: int):
    """Reference on a grid m times coarser: step averages of step averages, states sampled."""
    tz = np.zeros(len(ref.t[::m]))
    tz[1:] = ref.tz[1:].reshape(-1, m).mean(axis=1)
    states = {k: v[::m] for k, v in ref.states.items() if isinstance(v, np.ndarray)}
    return ref.t[::m], tz, states


def time_lead(x, ref, h):
    """Least-squares lead of x over ref in macro steps: x(t) ~ ref(t + alpha h)."""
    d = np.gradient(ref, h)
    e = x - ref
    return float(e @ d / (d @ d) / h)


@pytest.fixture(scope="module")
def params(build_fmu):
    return params_from_scenario(breadboard(build_fmu, STEPS[0], WINDOW))


@pytest.fixture(scope="module")
def study(build_fmu, params):
    """Gauss-Seidel runs at the three macro steps and the reference on the finest grid."""
    fine = STEPS[-1]
    ref = simulate_breadboard_reference(params, WINDOW, fine, rtol=RTOL)
    out = {}
    for h in STEPS:
        m = int(round(h / fine))
        t, tz, states = coarsen(ref, m)
        r = cosim(breadboard(build_fmu, h, WINDOW))
        assert np.allclose(r.time, t, rtol=0, atol=1e-12)
        out[h] = (r, tz, states)
    return out


# --------------------------------------------------------------------------------------------
# the reference itself
# --------------------------------------------------------------------------------------------
def test_sade_controller_is_the_fmu_sample_for_sample(build_fmu, params):
    """The reference's controller reproduces the Sade FMU bit for bit (same float expressions),
    also with a macro step half the controller period (the FMU then holds between samples).
    Random currents up to +-1 A drive the PI into saturation and anti-windup."""
    q = params["sade"]
    rng = np.random.default_rng(7)
    for h, per_sample in ((1.0e-4, 1), (5.0e-5, 2)):
        ctrl = SadeController(q)
        d = UnitDriver(build_fmu("Sade"), {k: v for k, v in q.items()})
        try:
            v_ref = (0.0, 0.0)
            for j in range(4000):
                i1, i2 = (float(x) for x in rng.uniform(-1.0, 1.0, 2))
                if j % per_sample == 0:  # this step contains sample k = j / per_sample
                    v_ref = ctrl.sample(j // per_sample, i1, i2)
                d.step(h, {"coil1_i": i1, "coil2_i": i2})
                assert (d.get("coil1_v"), d.get("coil2_v")) == v_ref, f"h = {h}, step {j}"
        finally:
            d.close()


def test_reference_is_converged_and_momentum_exact(params):
    """Its own accuracy must be far below the co-simulation errors measured here (>= 1e-3):
    LSODA at rtol 1e-9 (used below) against Radau at rtol 1e-11 agree to 1e-6 of the ripple,
    and the step-averaged torque integrated from the torques equals -dH/h (exact balance)."""
    a = simulate_breadboard_reference(params, 0.03, 1.0e-4, method="LSODA", rtol=RTOL)
    b = simulate_breadboard_reference(params, 0.03, 1.0e-4, method="Radau", rtol=1.0e-11)
    assert nrmse(a.tz[1:], b.tz[1:]) < 1.0e-6
    assert nrmse(a.states["hd_w"], b.states["hd_w"]) < 1.0e-6
    assert np.max(np.abs(a.tz - a.states["tz_from_H"])) < 1.0e-9 * np.std(a.tz)
    parts = a.states["motor_tz"] + a.states["hd_tz"] + a.states["slip_ring_tz"]
    assert np.allclose(parts, a.tz, rtol=0, atol=1e-12)


# --------------------------------------------------------------------------------------------
# co-simulation against the reference
# --------------------------------------------------------------------------------------------
def test_gauss_seidel_error_shrinks_at_first_order(study):
    """Gauss-Seidel with zero-order-hold coupling is a first-order method: halving the macro
    step must halve the interface-torque error (observed order 0.8..1.3 for both halvings)."""
    errs = [nrmse(study[h][0].column("loads.Tz")[1:], study[h][1][1:]) for h in STEPS]
    orders = [math.log2(errs[i] / errs[i + 1]) for i in range(len(errs) - 1)]
    print("\nGauss-Seidel NRMSE(Tz) over", WINDOW, "s:",
          ", ".join(f"h={h:g}: {e:.3e}" for h, e in zip(STEPS, errs, strict=True)),
          "; observed orders", ", ".join(f"{p:.3f}" for p in orders))
    assert errs[0] > errs[1] > errs[2]
    for p in orders:
        assert 0.8 < p < 1.3, f"observed order {p:.3f} (errors {errs})"


def test_gauss_seidel_sade_samples_without_delay(study):
    """Gauss-Seidel with the SADE first: the motor applies the new voltage at once, so the coil
    currents follow the undelayed sampled-data reference closely (a one-sample delay gives an
    error of 1.5 % at h = 1e-4, see the Jacobi test)."""
    for h in STEPS:
        r, _, states = study[h]
        assert nrmse(r.column("motor.coil1_i"), states["coil1_i"]) < 1.0e-3


def test_gauss_seidel_harmonic_drive_output_not_ahead_in_time(study):
    """No unit may run ahead of the communication clock.  Under Gauss-Seidel the motor steps
    before the Harmonic Drive, so the HD receives the motor's END-of-step angle and speed;
    if it uses them as start-of-step values (phi_wg(s) = phi_in + w_in s) its output body
    leads the reference by one macro step, an O(h) error that dominates the interface torque
    (docs/verification.md).  Tolerance: a quarter of a macro step."""
    h = STEPS[0]
    r, _, states = study[h]
    lead = time_lead(r.column("hd.shaft_out_w")[1:], states["hd_w"][1:], h)
    lead_motor = time_lead(r.column("motor.shaft_out_w")[1:], states["motor_w"][1:], h)
    assert abs(lead_motor) < 0.25, f"motor speed leads the reference by {lead_motor:.3f} h"
    assert abs(lead) < 0.25, (
        f"hd.shaft_out_w leads the reference by {lead:.3f} macro steps (motor: {lead_motor:.3f}): "
        "fmus_src/harmonic_drive.py advance() treats the Gauss-Seidel end-of-step WG inputs "
        "as start-of-step values")


def test_jacobi_matches_reference_with_one_step_controller_delay(build_fmu, params):
    """Jacobi: the motor applies the voltage the SADE published at the communication point,
    computed from the current one macro step earlier.  The reference with
    ``controller_delay = h`` reproduces it (coil current to 1e-4); without the delay the
    currents differ by > 0.5 %.  Interface torque within 1 % over the window."""
    h = STEPS[0]
    r = cosim(breadboard(build_fmu, h, WINDOW, "jacobi"))
    delayed = simulate_breadboard_reference(params, WINDOW, h, controller_delay=h, rtol=RTOL)
    undelayed = simulate_breadboard_reference(params, WINDOW, h, rtol=RTOL)
    i1 = r.column("motor.coil1_i")
    e_del = nrmse(i1, delayed.states["coil1_i"])
    e_und = nrmse(i1, undelayed.states["coil1_i"])
    e_tz = nrmse(r.column("loads.Tz")[1:], delayed.tz[1:])
    print(f"\nJacobi h={h:g}: NRMSE(i1) delayed ref {e_del:.2e}, undelayed {e_und:.2e}; "
          f"NRMSE(Tz) {e_tz:.3e}")
    assert e_del < 1.0e-4
    assert e_und > 5.0e-3
    assert e_tz < 0.01


@pytest.mark.slow
@pytest.mark.parametrize("algorithm", ["gauss-seidel", "jacobi"])
def test_breadboard_interface_torque_within_1_percent_over_2_s(build_fmu, params, algorithm):
    """The acceptance criterion: 2 s of breadboard at 50 full steps/s, macro step 1e-4 s,
    NRMSE of the interface torque below 1 % against the reference with the matching
    controller timing (Gauss-Seidel: no delay; Jacobi: one macro step)."""
    h, stop = 1.0e-4, 2.0
    r = cosim(breadboard(build_fmu, h, stop, algorithm))
    delay = h if algorithm == "jacobi" else 0.0
    ref = simulate_breadboard_reference(params, stop, h, controller_delay=delay, rtol=RTOL)
    e = nrmse(r.column("loads.Tz")[1:], ref.tz[1:])
    lead = time_lead(r.column("hd.shaft_out_w")[1:], ref.states["hd_w"][1:], h)
    print(f"\n{algorithm} h={h:g} over {stop} s: NRMSE(Tz) = {e:.4f}, HD output lead {lead:.3f} h")
    assert e < 0.01, f"NRMSE(Tz) = {e:.4f} (HD output speed leads the reference by {lead:.3f} h)"


# --------------------------------------------------------------------------------------------
# angular momentum balance of the co-simulation records
# --------------------------------------------------------------------------------------------
MOMENTUM_CASES = [
    ("breadboard", BREADBOARD, "gauss-seidel", 1.0e-4, 0.5),
    ("breadboard", BREADBOARD, "jacobi", 1.0e-4, 0.5),
    ("breadboard", BREADBOARD, "gauss-seidel", 5.0e-5, 0.2),  # macro step < controller period
    ("flight", FLIGHT, "gauss-seidel", 1.0e-4, 0.2),
    ("flight", FLIGHT, "jacobi", 1.0e-4, 0.2),
]


@pytest.mark.parametrize("name,path,algorithm,h,stop", MOMENTUM_CASES,
                         ids=[f"{c[0]}-{c[2]}-{c[3]:g}" for c in MOMENTUM_CASES])
def test_interface_torque_integral_is_minus_momentum_change(build_fmu, name, path, algorithm, h, stop):
    """sum_{j=1..n} loads.Tz(t_j) h = -(H(t_n) - H(t_0)), H = sum of the units' angular_momentum.

    Alignment: loads.Tz recorded at t_j is the step average over [t_{j-1}, t_j] (the
    housing_tz the units published at the end of that step, summed with direct feed-through
    in the same communication pass), so sample j multiplies the step that ENDS at t_j.  The
    bookkeeping is exact (conventions rule 8): residual at round-off level, required below
    1e-6 of the momentum swing.  The opposite alignment (sample j for [t_j, t_{j+1}]) must
    be off by far more, so this test can tell them apart.  Units keep their scenario friction
    laws (LuGre)."""
    sc = scenario(build_fmu, path, **{"experiment.step": h, "experiment.stop": stop,
                                     "experiment.algorithm": algorithm})
    momenta = [v for v in sc.record if v.endswith(".angular_momentum")]
    expected = {"motor.angular_momentum", "hd.angular_momentum"}
    if name == "flight":
        expected.add("solar_array.angular_momentum")
    assert set(momenta) == expected
    r = cosim(sc)
    H = sum(r.column(v) for v in momenta)
    tz = r.column("loads.Tz")
    assert tz[0] == 0.0
    swing = float(H.max() - H.min())
    assert swing > 1.0e-4  # N.m.s: the run really moves the bodies
    impulse = np.concatenate([[0.0], np.cumsum(tz[1:] * h)])
    resid = float(np.max(np.abs(impulse + (H - H[0]))))
    wrong = np.concatenate([[0.0], np.cumsum(tz[:-1] * h)])
    resid_wrong = float(np.max(np.abs(wrong + (H - H[0]))))
    print(f"\n{name} {algorithm} h={h:g}: swing {swing:.4e} N.m.s, residual {resid:.2e} "
          f"({resid / swing:.1e} of the swing); start-of-step alignment: {resid_wrong / swing:.1e}")
    assert resid < 1.0e-6 * swing
    assert resid_wrong > 1.0e-4 * swing
