"""Third-party units in our scenarios (issue #6).

- BrushSlipRing: a slip ring written in C against the FMI 2.0 headers that fmpy ships, compiled here
  with gcc into a real FMU with its own modelDescription; other variable names and angles in degrees,
  swapped in for our SlipRing through its port map (docs/architecture.md section 3): the scenarios keep
  every bond of the ones they derive from. Same equations, same step: it reproduces the Python unit
  within 1e-9 relative.
- DynamometerLoad: an FMI 3.0 co-simulation FMU (pythonfmu3) run through cosim.fmi.unit' FMI 3 path.
"""

from __future__ import annotations

from pathlib import Path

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


# --- ports and bonds (issue 17): a swapped unit keeps every bond or is refused --------------------------
def _bond_names(sc) -> list[str]:
    return [b.name for b in System(sc).bonds]


@needs_gcc
@pytest.mark.parametrize("ours,theirs", [("breadboard.toml", "breadboard_c_slip_ring.toml"),
                                         ("septa24_flight_microstep.toml", "flight_microstep_c_slip_ring.toml")])
def test_c_slip_ring_keeps_every_bond_of_its_scenario(all_fmus, tp_dir, ours, theirs):
    ov = {"experiment.stop": 0.01, "experiment.initial_state": "rest"}  # the C unit has no steady start
    a, b = load_with_fmus(ours, all_fmus, ov), third_party_scenario(theirs, all_fmus, tp_dir, ov)
    assert _bond_names(b) == _bond_names(a) and "hd-slip_ring" in _bond_names(a)
    ra, rb = run_scenario(a, progress=False), run_scenario(b, progress=False)
    assert list(rb.bond_summary) == list(ra.bond_summary)  # results.meta.json "bonds"
    # the bond carries the C unit's own variables; its energy ledger is ours (same equations)
    bond = next(x for x in System(b).bonds if x.name == "hd-slip_ring")
    assert (bond.up_flow, bond.down_flow, bond.down_effort, bond.up_effort, bond.position) == \
        ("shaft_out_w", "speed_in", "reaction_torque", "shaft_out_tau", "shaft_out_phi")
    for key in ("energy_transferred_J", "energy_residual_abs_J"):
        x, y = ra.bond_summary["hd-slip_ring"][key], rb.bond_summary["hd-slip_ring"][key]
        assert abs(x - y) <= 1e-6 * abs(x) + 1e-15, (key, x, y)
    if "breadboard" in ours:
        assert rb.bond_summary["hd-slip_ring"]["energy_transferred_J"] > 0


@needs_gcc
def test_foreign_port_names_join_through_the_port_map(all_fmus, tp_dir):
    from cosim.model.ports import Direction, Kind

    sc = third_party_scenario("flight_microstep_c_slip_ring.toml", all_fmus, tp_dir, {"experiment.stop": 0.01})
    system = System(sc)
    conns = {(c.src_unit, c.src_var, c.dst_unit, c.dst_var): c for c in system.connections}
    # rad -> deg into the C unit, deg -> rad out of it: the factor of the port map, both ways
    assert conns[("hd", "shaft_out_phi", "slip_ring", "angle_in_deg")].factor == 57.29577951308232
    assert conns[("slip_ring", "angle_out_deg", "solar_array", "shaft_in_phi")].factor == 0.017453292519943295
    back = conns[("solar_array", "shaft_in_tau", "slip_ring", "load_torque")]
    assert back.direction is Direction.BACKWARD and back.kind is Kind.TORQUE and back.bond == "slip_ring-solar_array"
    fwd = conns[("slip_ring", "speed_out", "solar_array", "shaft_in_w")]
    assert fwd.direction is Direction.FORWARD and fwd.kind is Kind.MOTION
    assert conns[("motor", "housing_tz", "loads", "housing_tz_1")].kind is Kind.SIGNAL
    # without experiment.order, the declared directions give the upstream-first order
    assert sc.experiment.order is None
    assert system.order == ["sade", "motor", "hd", "slip_ring", "solar_array", "loads"]
    # an angle in degrees is not a displacement in rad: that bond's monitor uses speed * h
    assert next(b for b in system.bonds if b.name == "slip_ring-solar_array").position is None


def _rewritten(tmp_path, name: str, edit) -> Path:
    from interop_support import ROOT, THIRD_PARTY

    text = (THIRD_PARTY / "scenarios" / name).read_text().replace('"../../', f'"{ROOT}/')
    path = tmp_path / name
    path.write_text(edit(text))
    return path


def _without_port_map(text: str) -> str:
    start = text.index("[units.slip_ring.ports.shaft_in]")
    return text[:start] + text[text.index("\n[units.loads]"):]


@needs_gcc
def test_swapped_unit_without_its_port_map_is_refused(all_fmus, tp_dir, tmp_path):
    from cosim.errors import InputError
    from cosim.model.scenario import load_scenario, use_fmu_dir

    path = _rewritten(tmp_path, "breadboard_c_slip_ring.toml", _without_port_map)
    sc = load_scenario(path)
    use_fmu_dir(sc, all_fmus)
    use_fmu_dir(sc, tp_dir)
    with pytest.raises(InputError) as exc:
        System(sc)
    msg, text = str(exc.value), path.read_text()
    line = text.splitlines().index('to = "slip_ring"')  # 0-based line of `to`: the [[bonds]] header above it
    assert msg.startswith(f"{path}:{line - 1}: bond hd-slip_ring: unit 'slip_ring' (model BrushSlipRing) has no port "
                          "'shaft_in'"), msg
    assert "[units.slip_ring.ports.shaft_in]" in msg


@needs_gcc
def test_coupling_without_a_bond_is_refused(all_fmus, tp_dir, tmp_path):
    """The old form of the scenario (plain connections, no port map) no longer loses the bond silently."""
    from cosim.errors import InputError
    from cosim.model.scenario import load_scenario, use_fmu_dir

    def old_form(text: str) -> str:
        text = _without_port_map(text)
        return text.replace('[[bonds]]\nfrom = "hd"\nto = "slip_ring"\n', '''[[connections]]
from = "hd.shaft_out_phi"
to = "slip_ring.angle_in_deg"
factor = 57.29577951308232
[[connections]]
from = "hd.shaft_out_w"
to = "slip_ring.speed_in"
[[connections]]
from = "slip_ring.reaction_torque"
to = "hd.shaft_out_tau"
''')

    path = _rewritten(tmp_path, "breadboard_c_slip_ring.toml", old_form)
    sc = load_scenario(path)
    use_fmu_dir(sc, all_fmus)
    use_fmu_dir(sc, tp_dir)
    with pytest.raises(InputError) as exc:
        System(sc)
    msg = str(exc.value)
    line = path.read_text().splitlines().index('from = "slip_ring.reaction_torque"')  # 0-based: its header
    assert msg.startswith(f"{path}:{line}: units 'hd' and 'slip_ring' exchange speed"), msg
    assert "port hd.shaft_out" in msg and "(model BrushSlipRing) has no shaft port" in msg
    assert "[units.slip_ring.ports.shaft_in]" in msg


@needs_gcc
def test_port_map_errors_name_the_line(all_fmus, tp_dir, tmp_path):
    from cosim.errors import InputError
    from cosim.model.scenario import load_scenario, use_fmu_dir

    cases = {
        "unknown role": (lambda t: t.replace('speed = "speed_in"', 'sped = "speed_in"'), "did you mean 'speed'?"),
        "no torque": (lambda t: t.replace('torque = "reaction_torque"\n', "", 1), "needs its torque variable"),
        "bad factor": (lambda t: t.replace("factor = 57.29577951308232 }", "factor = 0 }", 1), "non-zero"),
        "unknown variable": (lambda t: t.replace('"speed_in"', '"speed_inn"'), "has no variable 'speed_inn'"),
        "factor on speed": (lambda t: t.replace('speed = "speed_in"', 'speed = { variable = "speed_in", factor = 2 }'),
                            "a factor is supported on the angle only"),
    }
    for what, (edit, needle) in cases.items():
        path = _rewritten(tmp_path, "breadboard_c_slip_ring.toml", edit)
        with pytest.raises(InputError) as exc:
            sc = load_scenario(path)
            use_fmu_dir(sc, all_fmus)
            use_fmu_dir(sc, tp_dir)
            System(sc)
        msg = str(exc.value)
        assert needle in msg and msg.startswith(f"{path}:") and "units.slip_ring.ports.shaft_in" in msg, (what, msg)
        header = path.read_text().splitlines().index("[units.slip_ring.ports.shaft_in]    # the driving shaft "
                                                     "(from the Harmonic Drive)") + 1
        assert exc.value.line is not None and exc.value.line >= header, (what, msg)
