"""Third-party units in our scenarios (issue #6).

- BrushSlipRing: a slip ring written in C against the FMI 2.0 headers that fmpy ships, compiled here
  with gcc into a real FMU with its own modelDescription; other variable names and angles in degrees,
  swapped in for our SlipRing through the scenario's connections and linear transformations. Same
  equations, same step: it reproduces the Python unit within 1e-9 relative.
- DynamometerLoad: an FMI 3.0 co-simulation FMU (pythonfmu3) run through cosim.fmi.unit' FMI 3 path.
"""

from __future__ import annotations

import numpy as np
import pytest
from conftest import load_with_fmus
from interop_support import (
    build_brush_slip_ring,
    build_dynamometer_load,
    gcc_available,
    needs_gcc,
    third_party_scenario,
)

from cosim.engine.master import run_scenario
from cosim.fmi.unit import Unit
from cosim.model.system import System

STOP = 0.2


@pytest.fixture(scope="module")
def tp_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("third_party")
    if gcc_available():
        build_brush_slip_ring(d)
    build_dynamometer_load(d)
    return d


@needs_gcc
def test_c_unit_is_a_valid_fmu_with_its_own_interface(tp_dir):
    from fmpy.validation import validate_fmu

    fmu = tp_dir / "BrushSlipRing.fmu"
    assert validate_fmu(str(fmu)) == []
    u = Unit("c", fmu)
    assert u.fmi_version == "2.0" and u.md.generationTool.startswith("hand-written C")
    assert u.variables["angle_in_deg"].unit == "deg" and u.variables["angle_in_deg"].causality == "input"
    assert u.dependencies["reaction_torque"] == ("load_torque",) and u.dependencies["case_torque"] == ()


BREADBOARD_PAIRS = [("loads.Tz", "loads.Tz"), ("hd.shaft_out_w", "hd.shaft_out_w"),
                    ("hd.flexspline_torque", "hd.flexspline_torque"), ("slip_ring.friction_torque",
                                                                       "slip_ring.brush_torque")]
FLIGHT_PAIRS = [("loads.Tz", "loads.Tz"), ("loads.Fy", "loads.Fy"), ("loads.Tx", "loads.Tx"),
                ("solar_array.modal_angle", "solar_array.modal_angle"), ("hd.shaft_out_w", "hd.shaft_out_w")]


@needs_gcc
@pytest.mark.parametrize("ours,theirs,pairs", [
    ("breadboard.toml", "breadboard_c_slip_ring.toml", BREADBOARD_PAIRS),
    ("septa24_flight_microstep.toml", "flight_microstep_c_slip_ring.toml", FLIGHT_PAIRS),
])
def test_c_slip_ring_reproduces_the_python_unit(all_fmus, tp_dir, ours, theirs, pairs):
    # both from rest: the C slip ring has no steady start (the flight scenario's default)
    ov = {"experiment.stop": STOP, "experiment.initial_state": "rest"}
    a = run_scenario(load_with_fmus(ours, all_fmus, ov), record=[p for p, _ in pairs], progress=False)
    sc = third_party_scenario(theirs, all_fmus, tp_dir, ov)
    assert Unit("x", sc.units["slip_ring"].fmu).md.modelName == "BrushSlipRing"
    b = run_scenario(sc, record=[q for _, q in pairs], progress=False)
    assert a.completed and b.completed
    for p, q in pairs:
        x, y = a.column(p), b.column(q)
        scale = np.abs(x).max()
        assert scale > 0, p
        assert np.abs(x - y).max() <= 1e-9 * scale, (p, np.abs(x - y).max() / scale)
    if "breadboard" in ours:  # the slip ring really turns and rubs
        assert np.abs(a.column("hd.shaft_out_w")).max() > 1e-3


@needs_gcc
def test_c_unit_angle_is_in_degrees(all_fmus, tp_dir):
    sc = third_party_scenario("breadboard_c_slip_ring.toml", all_fmus, tp_dir, {"experiment.stop": 0.1})
    r = run_scenario(sc, record=["hd.shaft_out_phi", "slip_ring.angle_out_deg"], progress=False)
    np.testing.assert_allclose(r.column("slip_ring.angle_out_deg"), np.degrees(r.column("hd.shaft_out_phi")),
                               rtol=1e-15, atol=0)


@needs_gcc
def test_c_unit_without_the_conversion_is_refused(all_fmus, tp_dir):
    from cosim.errors import InputError

    sc = third_party_scenario("breadboard_c_slip_ring.toml", all_fmus, tp_dir)
    for c in sc.connections:
        if c.dst_var == "angle_in_deg":
            c.factor = 1.0
    with pytest.raises(InputError, match="unit mismatch 'rad' -> 'deg'"):
        System(sc)


def test_fmi3_unit_runs_through_the_fmi3_path(all_fmus, tp_dir):
    from fmpy.validation import validate_fmu

    fmu = tp_dir / "DynamometerLoad.fmu"
    assert validate_fmu(str(fmu)) == []
    u = Unit("dyno", fmu)
    assert u.fmi_version.startswith("3")
    ov = {"experiment.stop": STOP}
    a = run_scenario(load_with_fmus("motor_fixed_load_microstep.toml", all_fmus, ov), progress=False)
    sc = third_party_scenario("motor_fmi3_load.toml", all_fmus, tp_dir, ov)
    system = System(sc)
    assert system.units["dyno"].fmi_version.startswith("3") and "dyno" in system.feedthrough_units()
    b = run_scenario(sc, progress=False)
    assert b.completed, b.error
    np.testing.assert_allclose(b.column("dyno.torque"), 0.02, rtol=0, atol=0)
    for col in ("loads.Tz", "motor.shaft_out_w", "motor.coil1_i"):  # a constant-torque load, now from FMI 3.0
        np.testing.assert_array_equal(a.column(col), b.column(col))


def test_fmi3_unit_viscous_load(all_fmus, tp_dir):
    sc = third_party_scenario("motor_fmi3_load.toml", all_fmus, tp_dir,
                              {"experiment.stop": 0.1, "dyno.damping": 1e-3})
    r = run_scenario(sc, progress=False)
    w, tau = r.column("motor.shaft_out_w"), r.column("dyno.torque")
    np.testing.assert_allclose(tau, 0.02 + 1e-3 * w, rtol=1e-14, atol=1e-18)  # feed-through at every point
    assert np.ptp(tau) > 0
