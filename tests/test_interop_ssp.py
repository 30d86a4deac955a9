"""SSP 1.0 export and import (issue #6): schema validation, content, round trip, other tools' SSPs,
clear errors for what is not supported, the CLI (`cosim export-ssp`, `cosim run FILE.ssp`)."""

from __future__ import annotations

import json
import math
import zipfile

import numpy as np
import pytest
from conftest import ROOT, load_with_fmus
from interop_support import build_brush_slip_ring, needs_gcc, third_party_scenario
from lxml import etree

from cosim.cli import main
from cosim.engine.master import run_scenario
from cosim.errors import InputError
from cosim.interop.ssp import ANNOTATION_TYPE, NS, PARAMETER_SET, load_ssp
from cosim.interop.ssp_export import export_ssp

STOP = 0.05


@pytest.fixture(scope="module")
def breadboard_ssp(all_fmus, tmp_path_factory):
    sc = load_with_fmus("breadboard.toml", all_fmus, {"experiment.stop": STOP})
    path = export_ssp(sc, tmp_path_factory.mktemp("ssp") / "breadboard.ssp")
    return sc, path


def _ssd(path):
    with zipfile.ZipFile(path) as zf:
        return etree.fromstring(zf.read("SystemStructure.ssd")), zf.namelist()


def test_export_validates_against_the_ssp_schema(breadboard_ssp):
    from fmpy.ssp.ssd import read_ssd, read_ssv

    sc, path = breadboard_ssp
    ssd = read_ssd(str(path), validate=True)  # raises on any schema error
    assert ssd.version == "1.0"
    assert [c.name for c in ssd.system.elements] == list(sc.units)
    pset = read_ssv(str(path), resource="resources/parameters.ssv", validate=True)
    assert pset.name == PARAMETER_SET
    values = {p.name: p.value for p in pset.parameters}
    assert values["sade.microsteps"] == "16" and values["sade.mode"] == "microstep"
    assert float(values["hd.load_inertia"]) == 0.5


def test_export_content(breadboard_ssp):
    sc, path = breadboard_ssp
    root, names = _ssd(path)
    for unit in sc.units.values():
        assert f"resources/{unit.fmu.name}" in names
    # connectors with types and units; components bound inline for Ecos, the system to the .ssv
    motor = root.find("ssd:System/ssd:Elements/ssd:Component[@name='motor']", NS)
    conn = motor.find("ssd:Connectors/ssd:Connector[@name='shaft_out_w']", NS)
    assert conn.get("kind") == "output" and conn.find("ssc:Real", NS).get("unit") == "rad/s"
    assert motor.find("ssd:Connectors/ssd:Connector[@name='coil1_v']", NS).get("kind") == "input"
    sys_bind = root.find("ssd:System/ssd:ParameterBindings/ssd:ParameterBinding", NS)
    assert sys_bind.get("source") == "resources/parameters.ssv"
    inline = motor.find("ssd:ParameterBindings/ssd:ParameterBinding/ssd:ParameterValues/ssv:ParameterSet", NS)
    assert inline.get("name") == PARAMETER_SET
    units = {u.get("name") for u in root.findall("ssd:Units/ssc:Unit", NS)}
    assert {"rad", "rad/s", "N.m", "A", "V"} <= units
    assert len(root.findall("ssd:System/ssd:Connections/ssd:Connection", NS)) == len(sc.connections)
    # default experiment and the master annotation
    de = root.find("ssd:DefaultExperiment", NS)
    assert float(de.get("startTime")) == 0.0 and float(de.get("stopTime")) == STOP
    ann = de.find(f"ssd:Annotations/ssc:Annotation[@type='{ANNOTATION_TYPE}']", NS)
    master = ann.find("sada:Master", NS)
    assert float(master.get("step")) == sc.experiment.step and master.get("algorithm") == "gauss-seidel"
    rec = master.find("sada:Record", NS)
    assert [v.get("name") for v in rec.findall("sada:Variable", NS)] == sc.record
    analysis = json.loads(master.find("sada:Analysis", NS).text)
    assert analysis["requirement"] in names  # the requirement mask travels with the SSP


@needs_gcc
def test_linear_transformations_are_exported(all_fmus, tmp_path):
    tp = tmp_path / "tp"
    build_brush_slip_ring(tp)
    sc = third_party_scenario("breadboard_c_slip_ring.toml", all_fmus, tp, {"experiment.stop": 0.02})
    path = export_ssp(sc, tmp_path / "c.ssp")
    root, _ = _ssd(path)
    c = root.find("ssd:System/ssd:Connections/ssd:Connection[@endConnector='angle_in_deg']", NS)
    lt = c.find("ssc:LinearTransformation", NS)
    assert float(lt.get("factor")) == 180.0 / math.pi and float(lt.get("offset")) == 0.0
    back = load_ssp(path)
    conv = [x for x in back.connections if x.dst_var == "angle_in_deg"][0]
    assert conv.factor == 180.0 / math.pi  # fmpy's reader drops ssc:LinearTransformation; ours does not
    # SSP has no port concept: the C unit's port map and the bonds travel in our annotation
    from cosim.model.system import System

    bonds = json.loads(root.find(f"ssd:DefaultExperiment/ssd:Annotations/ssc:Annotation[@type='{ANNOTATION_TYPE}']"
                                 "/sada:Master/sada:Bonds", NS).text)
    assert bonds["ports"]["slip_ring"]["shaft_in"]["torque"] == "reaction_torque"
    assert {"name": "hd-slip_ring", "kind": "mechanical", "from": "hd.shaft_out", "to": "slip_ring.shaft_in"} \
        in bonds["bonds"]
    assert [b.name for b in System(back).bonds] == [b.name for b in System(sc).bonds] == \
        ["sade-motor.coil1", "sade-motor.coil2", "motor-hd", "hd-slip_ring"]
    a_port, b_port = sc.ports["slip_ring"]["shaft_in"], back.ports["slip_ring"]["shaft_in"]
    assert (b_port.kind, b_port.variables, b_port.declared) == (a_port.kind, a_port.variables, True)
    a = run_scenario(sc, progress=False)
    b = run_scenario(back, progress=False)
    np.testing.assert_array_equal(a.data, b.data)
    assert list(a.bond_summary) == list(b.bond_summary)
    # a bond the annotation declares but the connections do not form is refused, by name
    text = zipfile.ZipFile(path).read("SystemStructure.ssd").decode()
    _rewrite(path, "SystemStructure.ssd", text.replace('startConnector="reaction_torque"',
                                                        'startConnector="case_torque"'))
    with pytest.raises(InputError, match="bond 'hd-slip_ring' .* is declared but its connections do not form it"):
        load_ssp(path)


def test_round_trip_gives_the_same_results(breadboard_ssp):
    sc, path = breadboard_ssp
    back = load_ssp(path)
    assert back.experiment == sc.experiment
    assert back.record == sc.record and back.decimation == sc.decimation
    for n, spec in sc.units.items():
        assert back.units[n].parameters == spec.parameters
    assert [(c.src_unit, c.src_var, c.dst_unit, c.dst_var, c.factor, c.offset) for c in back.connections] == \
        [(c.src_unit, c.src_var, c.dst_unit, c.dst_var, c.factor, c.offset) for c in sc.connections]
    a = run_scenario(sc, progress=False)
    b = run_scenario(back, progress=False)
    assert a.columns == b.columns
    np.testing.assert_array_equal(a.time, b.time)
    np.testing.assert_array_equal(a.data, b.data)


def test_cli_export_and_run_ssp(all_fmus, tmp_path):
    toml = ROOT / "scenarios" / "motor_fixed_load_microstep.toml"
    ssp = tmp_path / "motor.ssp"
    common = ["--stop", "0.03", "--fmu-dir", str(all_fmus)]
    assert main(["export-ssp", str(toml), "-o", str(ssp), *common]) == 0
    assert main(["run", str(ssp), "-o", str(tmp_path / "from_ssp"), "--no-progress", "--no-figures"]) == 0
    assert main(["run", str(toml), "-o", str(tmp_path / "from_toml"), "--no-progress", "--no-figures",
                 *common]) == 0
    a = np.genfromtxt(tmp_path / "from_ssp" / "results.csv", delimiter=",", names=True)
    b = np.genfromtxt(tmp_path / "from_toml" / "results.csv", delimiter=",", names=True)
    assert a.dtype.names == b.dtype.names
    for name in a.dtype.names:
        np.testing.assert_array_equal(a[name], b[name])
    # overrides on the command line apply to an SSP as to a TOML scenario
    assert main(["run", str(ssp), "-o", str(tmp_path / "short"), "--stop", "0.01", "--no-progress",
                 "--no-figures"]) == 0


def test_pythonfmu_units_in_the_ssp_carry_the_libpython_shim(breadboard_ssp):
    from cosim.interop.pyshim import is_shimmed

    _, path = breadboard_ssp
    with zipfile.ZipFile(path) as zf:
        data = zf.read("resources/Sade.fmu")
    tmp = path.parent / "Sade_from_ssp.fmu"
    tmp.write_bytes(data)
    assert is_shimmed(tmp)
    from fmpy.validation import validate_fmu

    assert validate_fmu(str(tmp)) == []


# --- SSPs written by other tools -------------------------------------------------------------
SSD_HEAD = ('<?xml version="1.0" encoding="UTF-8"?>\n<ssd:SystemStructureDescription '
            'xmlns:ssc="http://ssp-standard.org/SSP1/SystemStructureCommon" '
            'xmlns:ssd="http://ssp-standard.org/SSP1/SystemStructureDescription" '
            'xmlns:ssv="http://ssp-standard.org/SSP1/SystemStructureParameterValues" '
            'xmlns:ssm="http://ssp-standard.org/SSP1/SystemStructureParameterMapping" version="1.0" name="other">\n')
MOTOR = """
<ssd:Component name="motor" source="resources/StepperMotor.fmu">
  <ssd:Connectors>
    <ssd:Connector name="coil1_v" kind="input"><ssc:Real/></ssd:Connector>
    <ssd:Connector name="coil2_v" kind="input"><ssc:Real/></ssd:Connector>
    <ssd:Connector name="coil1_i" kind="output"><ssc:Real/></ssd:Connector>
    <ssd:Connector name="coil2_i" kind="output"><ssc:Real/></ssd:Connector>
    <ssd:Connector name="shaft_out_w" kind="output"><ssc:Real/></ssd:Connector>
  </ssd:Connectors>
  <ssd:ParameterBindings><ssd:ParameterBinding source="resources/motor.ssv"/></ssd:ParameterBindings>
</ssd:Component>"""
SADE = """
<ssd:Component name="drive" source="resources/Sade.fmu" type="application/x-fmu-sharedlibrary">
  <ssd:Connectors>
    <ssd:Connector name="coil1_i" kind="input"><ssc:Real/></ssd:Connector>
    <ssd:Connector name="coil2_i" kind="input"><ssc:Real/></ssd:Connector>
    <ssd:Connector name="coil1_v" kind="output"><ssc:Real/></ssd:Connector>
    <ssd:Connector name="coil2_v" kind="output"><ssc:Real/></ssd:Connector>
  </ssd:Connectors>
</ssd:Component>"""
CONNECTIONS = """
<ssd:Connections>
  <ssd:Connection startElement="drive" startConnector="coil1_v" endElement="motor" endConnector="coil1_v"/>
  <ssd:Connection startElement="drive" startConnector="coil2_v" endElement="motor" endConnector="coil2_v"/>
  <!-- written input -> output: the direction comes from the connector kinds -->
  <ssd:Connection startElement="drive" startConnector="coil1_i" endElement="motor" endConnector="coil1_i"/>
  <ssd:Connection startElement="motor" startConnector="coil2_i" endElement="drive" endConnector="coil2_i">
    <ssc:LinearTransformation factor="1.0" offset="0.0"/>
  </ssd:Connection>
</ssd:Connections>"""
MOTOR_SSV = ('<?xml version="1.0" encoding="UTF-8"?>\n<ssv:ParameterSet '
             'xmlns:ssv="http://ssp-standard.org/SSP1/SystemStructureParameterValues" version="1.0" name="p">'
             '<ssv:Parameters><ssv:Parameter name="shaft_out_tau"><ssv:Real value="0.02"/></ssv:Parameter>'
             '</ssv:Parameters></ssv:ParameterSet>')
SYSTEM_SSV = ('<?xml version="1.0" encoding="UTF-8"?>\n<ssv:ParameterSet '
              'xmlns:ssv="http://ssp-standard.org/SSP1/SystemStructureParameterValues" version="1.0" name="s">'
              '<ssv:Parameters><ssv:Parameter name="drive.step_rate"><ssv:Real value="10.0"/></ssv:Parameter>'
              '<ssv:Parameter name="drive.microsteps"><ssv:Integer value="16"/></ssv:Parameter>'
              '<ssv:Parameter name="drive.peak_current"><ssv:Real value="0.4"/></ssv:Parameter>'
              '<ssv:Parameter name="drive.mode"><ssv:String value="microstep"/></ssv:Parameter>'
              '</ssv:Parameters></ssv:ParameterSet>')


def _other_ssp(tmp_path, all_fmus, system_extra="", elements_extra="", connections=CONNECTIONS, tail=""):
    ssd = (SSD_HEAD + '<ssd:System name="sys">\n' + system_extra
           + '<ssd:ParameterBindings><ssd:ParameterBinding source="resources/system.ssv"/></ssd:ParameterBindings>\n'
           + "<ssd:Elements>" + SADE + MOTOR + elements_extra + "</ssd:Elements>" + connections
           + "</ssd:System>\n" + tail + "</ssd:SystemStructureDescription>\n")
    path = tmp_path / "other.ssp"
    with zipfile.ZipFile(path, "w") as zf:
        zf.writestr("SystemStructure.ssd", ssd)
        zf.writestr("resources/motor.ssv", MOTOR_SSV)
        zf.writestr("resources/system.ssv", SYSTEM_SSV)
        zf.write(all_fmus / "Sade.fmu", "resources/Sade.fmu")
        zf.write(all_fmus / "StepperMotor.fmu", "resources/StepperMotor.fmu")
    return path


def test_import_an_ssp_written_by_another_tool(all_fmus, tmp_path):
    from fmpy.ssp.ssd import read_ssd

    path = _other_ssp(tmp_path, all_fmus, tail='<ssd:DefaultExperiment startTime="0.0" stopTime="0.02"/>\n')
    read_ssd(str(path), validate=True)
    sc = load_ssp(path)
    # no master annotation: the FMUs' default step, Gauss-Seidel, record everything
    assert sc.experiment.step == 1e-4 and sc.experiment.stop == 0.02 and sc.record is None
    assert sc.units["drive"].parameters == {"step_rate": 10.0, "microsteps": 16, "peak_current": 0.4,
                                            "mode": "microstep"}
    assert sc.units["motor"].parameters == {"shaft_out_tau": 0.02}
    dirs = {(c.src_unit, c.src_var, c.dst_unit) for c in sc.connections}
    assert ("motor", "coil1_i", "drive") in dirs and ("motor", "coil2_i", "drive") in dirs
    r = run_scenario(sc, progress=False)
    assert r.completed and np.abs(r.column("motor.coil1_i")).max() > 0.1


UNSUPPORTED = {
    "nested system": dict(elements_extra='<ssd:System name="inner"/>'),
    "parameter mappings": dict(system_extra=""),  # built below
    "BooleanMappingTransformation": dict(connections=CONNECTIONS.replace(
        '<ssc:LinearTransformation factor="1.0" offset="0.0"/>',
        '<ssc:BooleanMappingTransformation><ssc:MapEntry source="true" target="false"/>'
        '</ssc:BooleanMappingTransformation>')),
    "system's own connectors": dict(
        system_extra='<ssd:Connectors><ssd:Connector name="u" kind="input"><ssc:Real/></ssd:Connector>'
                     '</ssd:Connectors>',
        connections=CONNECTIONS.replace("</ssd:Connections>", '<ssd:Connection startConnector="u" '
                                        'endElement="motor" endConnector="coil1_v"/></ssd:Connections>')),
    "no connector": dict(connections=CONNECTIONS.replace('endConnector="coil2_v"', 'endConnector="coil9_v"')),
}


@pytest.mark.parametrize("what", list(UNSUPPORTED))
def test_unsupported_content_is_a_clear_error(all_fmus, tmp_path, what):
    kw = dict(UNSUPPORTED[what])
    path = _other_ssp(tmp_path, all_fmus, **kw)
    if what == "parameter mappings":
        text = zipfile.ZipFile(path).read("SystemStructure.ssd").decode().replace(
            '<ssd:ParameterBinding source="resources/motor.ssv"/>',
            '<ssd:ParameterBinding source="resources/motor.ssv"><ssd:ParameterMapping>'
            '<ssm:ParameterMapping version="1.0"/></ssd:ParameterMapping></ssd:ParameterBinding>')
        _rewrite(path, "SystemStructure.ssd", text)
    with pytest.raises(InputError) as exc:
        load_ssp(path)
    msg = str(exc.value)
    assert str(path) in msg and ("not supported" in msg or "declares no connector" in msg), msg


def _rewrite(path, entry, text):
    with zipfile.ZipFile(path) as zf:
        items = {i.filename: zf.read(i) for i in zf.infolist()}
    items[entry] = text.encode()
    with zipfile.ZipFile(path, "w") as zf:
        for k, v in items.items():
            zf.writestr(k, v)


def test_bad_files_are_clear_errors(all_fmus, tmp_path, capsys):
    bad = tmp_path / "bad.ssp"
    bad.write_text("not a zip")
    assert main(["run", str(bad), "-o", str(tmp_path / "o")]) == 2
    assert "not an SSP (zip) archive" in capsys.readouterr().err
    path = _other_ssp(tmp_path, all_fmus)
    text = zipfile.ZipFile(path).read("SystemStructure.ssd").decode().replace('name="sys"', 'nom="sys"')
    _rewrite(path, "SystemStructure.ssd", text)
    assert main(["run", str(path), "-o", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and "not a valid SSP 1.0" in err and len(err.strip().splitlines()) == 1
    path = _other_ssp(tmp_path, all_fmus)
    text = zipfile.ZipFile(path).read("SystemStructure.ssd").decode().replace(
        'source="resources/Sade.fmu"', 'source="resources/Missing.fmu"')
    _rewrite(path, "SystemStructure.ssd", text)
    with pytest.raises(InputError, match="component 'drive': source 'resources/Missing.fmu' is not in the archive"):
        load_ssp(path)
