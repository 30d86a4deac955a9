"""`cosim export-fmu`: the assembled SADA as one FMI 2.0 co-simulation FMU (issue #6).

It passes fmpy validate, runs in fmpy's simulate_fmu and reproduces `cosim run` of the same
scenario within 1e-9 relative (in fact bit for bit: same sequence of calls, same arithmetic).
The Ecos run of the composite is in test_interop_ecos.py.
"""

from __future__ import annotations

import sys
import zipfile

import numpy as np
import pytest
from conftest import ROOT, load_with_fmus

from cosim.cli import main
from cosim.engine.master import run_scenario
from cosim.errors import InputError
from cosim.interop.composite import LOAD_OUTPUTS, export_fmu

LOADS = [f"loads.{c}" for c in LOAD_OUTPUTS]
STOP = 0.05


@pytest.fixture(scope="module")
def flight(all_fmus, tmp_path_factory):
    sc = load_with_fmus("septa24_flight_microstep.toml", all_fmus, {"experiment.stop": STOP})
    return sc, export_fmu(sc, tmp_path_factory.mktemp("composite") / "SADA.fmu")


def _compare(ref, res, every=1):
    for c in LOAD_OUTPUTS:
        a = ref.column(f"loads.{c}")[::every]
        b = res[c]
        assert len(a) == len(b), c
        scale = np.abs(a).max()
        assert np.abs(a - b).max() <= 1e-9 * scale, (c, np.abs(a - b).max(), scale)


def test_composite_validates_and_declares_the_integrator_interface(flight):
    from fmpy import read_model_description
    from fmpy.validation import validate_fmu

    sc, fmu = flight
    assert validate_fmu(str(fmu)) == []
    md = read_model_description(str(fmu))
    by_name = {v.name: v for v in md.modelVariables}
    assert [v.name for v in md.modelVariables if v.causality == "output"] == list(LOAD_OUTPUTS)
    assert {v.name for v in md.modelVariables if v.causality == "input"} == {"step_rate_command",
                                                                           "direction_command"}
    assert by_name["Tz"].unit == "N.m" and by_name["Fx"].unit == "N" and by_name["step_rate_command"].unit == "1/s"
    params = {v.name for v in md.modelVariables if v.causality == "parameter"}
    expected = {f"{n}.{p}" for n, s in sc.units.items() for p in s.parameters} - {"sade.step_rate", "sade.direction"}
    assert params == expected
    assert float(by_name["hd.load_inertia"].start) == 2.0 and by_name["hd.load_inertia"].unit == "kg.m2"
    assert float(by_name["step_rate_command"].start) == sc.units["sade"].parameters.get("step_rate", 0.37037)
    assert md.coSimulation.canGetAndSetFMUstate
    assert all(out.dependencies == [] for out in md.outputs)
    with zipfile.ZipFile(fmu) as zf:
        names = zf.namelist()
    assert "binaries/linux64/SADA_pythonfmu.so" in names  # libpython shim for non-Python hosts


def test_composite_reproduces_cosim_run(flight):
    from fmpy import simulate_fmu

    sc, fmu = flight
    ref = run_scenario(sc, record=LOADS, progress=False)
    res = simulate_fmu(str(fmu), stop_time=STOP, step_size=sc.experiment.step, output=list(LOAD_OUTPUTS))
    _compare(ref, res)
    assert np.abs(ref.column("loads.Tz")).max() > 1e-3
    # a host communication step of 5 macro steps: 5 internal steps per doStep, same numbers
    res5 = simulate_fmu(str(fmu), stop_time=STOP, step_size=5 * sc.experiment.step,
                        output_interval=5 * sc.experiment.step, output=list(LOAD_OUTPUTS))
    _compare(ref, res5, every=5)


def test_jacobi_composite_and_parameters(all_fmus, tmp_path):
    from fmpy import simulate_fmu

    sc = load_with_fmus("breadboard.toml", all_fmus, {"experiment.stop": STOP, "experiment.algorithm": "jacobi"})
    fmu = export_fmu(sc, tmp_path / "bb.fmu")
    changed = load_with_fmus("breadboard.toml", all_fmus, {"experiment.stop": STOP, "experiment.algorithm": "jacobi",
                                                           "hd.load_inertia": 0.25, "sade.step_rate": 80.0})
    ref = run_scenario(changed, record=LOADS, progress=False)
    res = simulate_fmu(str(fmu), stop_time=STOP, step_size=1e-4, output=list(LOAD_OUTPUTS),
                       start_values={"hd.load_inertia": 0.25, "step_rate_command": 80.0})
    _compare(ref, res)


def test_step_rate_command_at_run_time_keeps_the_angle_continuous(flight, tmp_path):
    sc, fmu = flight
    d = tmp_path / "x"
    with zipfile.ZipFile(fmu) as zf:
        zf.extractall(d)
    module = (d / "resources" / "slavemodule.txt").read_text().strip()
    sys.path.insert(0, str(d / "resources"))
    try:
        mod = __import__(module)
        slave = mod.SADA(instance_name="sada", resources=str(d / "resources"))
        slave.setup_experiment(0.0, STOP, None)
        slave.enter_initialization_mode()
        slave.exit_initialization_mode()
        sade = slave._sade

        def full_steps():  # the SADE's full-step position at its next controller sample
            return sade._s0 + sade._srd * (sade._k / sade._rate)

        slave.do_step(0.0, 100 * sc.experiment.step)
        before = full_steps()
        slave.step_rate_command = 3.0 * slave.step_rate_command
        slave.direction_command = -1.0
        slave.do_step(0.01, sc.experiment.step)
        assert sade._srd == -3.0 * sc.units["sade"].parameters.get("step_rate", 0.37037) and not sade._fwd
        k1 = sade._k
        s_at = sade._s0 + sade._srd * ((k1 - 1) / sade._rate)
        assert s_at == pytest.approx(before, rel=1e-12, abs=1e-12)  # same position at the switching sample
        for _ in range(50):
            slave.do_step(0.0, sc.experiment.step)
        assert all(np.isfinite(slave._Y))
    finally:
        sys.path.remove(str(d / "resources"))
        sys.modules.pop(module, None)


def test_composite_state_rolls_back(flight):
    from fmpy import extract, read_model_description
    from fmpy.fmi2 import FMU2Slave

    _, fmu = flight
    md = read_model_description(str(fmu))
    vr = {v.name: v.valueReference for v in md.modelVariables}
    d = extract(str(fmu))
    f = FMU2Slave(guid=md.guid, unzipDirectory=d, modelIdentifier=md.coSimulation.modelIdentifier,
                  instanceName="sada")
    f.instantiate()
    try:
        f.setupExperiment(startTime=0.0)
        f.enterInitializationMode()
        f.exitInitializationMode()
        h = 1e-4
        for k in range(400):
            f.doStep(k * h, h)
        state = f.getFMUstate()
        first = []
        for k in range(400, 500):
            f.doStep(k * h, h)
            first.append(f.getReal([vr["Tz"], vr["Fy"]]))
        f.setFMUstate(state)
        again = []
        for k in range(400, 500):
            f.doStep(k * h, h)
            again.append(f.getReal([vr["Tz"], vr["Fy"]]))
        f.freeFMUstate(state)
        assert first == again and np.abs(np.array(first)).max() > 0
    finally:
        f.terminate()
        f.freeInstance()


def test_cli_export_fmu(all_fmus, tmp_path, capsys):
    toml = ROOT / "scenarios" / "motor_fixed_load_microstep.toml"
    out = tmp_path / "motor.fmu"
    common = ["--fmu-dir", str(all_fmus), "--stop", "0.02"]
    # a motor alone has no interface-load unit with all six loads? it has: InterfaceLoads sums one slot
    assert main(["export-fmu", str(toml), "-o", str(out), *common]) == 0
    assert "fmpy validate ok" in capsys.readouterr().out
    assert main(["export-fmu", str(toml), "-o", str(out), *common, "--algorithm", "iterative"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and "jacobi or gauss-seidel" in err


def test_export_needs_pythonfmu_units_and_the_loads(all_fmus, tmp_path):
    sc = load_with_fmus("motor_fixed_load_microstep.toml", all_fmus, {"experiment.stop": 0.02})
    del sc.units["loads"]
    sc.record = None
    sc.connections = [c for c in sc.connections if "loads" not in (c.src_unit, c.dst_unit)]
    with pytest.raises(InputError, match="interface loads"):
        export_fmu(sc, tmp_path / "x.fmu")
