"""SSP 1.0 export of a scenario: :func:`export_ssp` (the archive's layout: :mod:`cosim.interop.ssp`)."""

from __future__ import annotations

import json
import warnings
import zipfile
from pathlib import Path

from lxml import etree

from cosim.errors import InputError
from cosim.interop.ssp import (
    ANNOTATION_TYPE,
    EXP_FIELDS,
    FMU_TYPE,
    NSMAP_SSD,
    PARAMETER_SET,
    SADA_NS,
    SSV_FILE,
    SSV_NS,
    SSV_TYPE,
    qname,
)
from cosim.model.ports import bond_declarations, declared_ports, unit_ports
from cosim.model.scenario import Scenario


def _num(x: float) -> str:
    """Shortest text that reads back as the same double."""
    return repr(float(x))


def _value_text(vtype: str, value) -> str:
    if vtype == "Real":
        return _num(value)
    if vtype == "Integer":
        return str(int(value))
    if vtype == "Boolean":
        return "true" if value else "false"
    return str(value)


# --- export ---------------------------------------------------------------------------------
def export_ssp(sc: Scenario, out: str | Path, shim: bool = True) -> Path:
    """Write scenario ``sc`` as an SSP 1.0 archive ``out``; return its path.

    ``shim``: give pythonfmu FMUs the libpython shim so that non-Python hosts load them
    (cosim.interop.pyshim; needs gcc; without it a warning is issued and the FMUs are copied as they are).
    """
    from cosim.fmi.unit import Unit
    from cosim.interop.pyshim import ShimError, read_entries, shim_entries, write_entries

    out = Path(out)
    if out.suffix.lower() != ".ssp":
        raise InputError("the SSP file name must end in .ssp", file=str(out))
    units: dict[str, Unit] = {}
    for name, spec in sc.units.items():
        if not spec.fmu.is_file():
            raise InputError(f"units.{name}: FMU {spec.fmu} not found", file=str(sc.path))
        units[name] = Unit(name, spec.fmu)

    # resources: one archive entry per distinct FMU file
    resource_of: dict[Path, str] = {}
    used_names: set[str] = set()
    files: dict[str, bytes] = {}
    for spec in sc.units.values():
        src = spec.fmu.resolve()
        if src in resource_of:
            continue
        base = src.stem
        cand, n = f"resources/{base}.fmu", 1
        while cand in used_names:
            n += 1
            cand = f"resources/{base}_{n}.fmu"
        used_names.add(cand)
        resource_of[src] = cand
        entries = read_entries(src)
        if shim:
            try:
                entries = shim_entries(entries)
            except ShimError as exc:
                warnings.warn(f"{src.name}: exported without the libpython shim ({exc}); non-Python hosts "
                              "need LD_PRELOAD of libpython (python -m cosim.interop.ecos_launcher)", stacklevel=2)
                shim = False
        files[cand] = write_entries(entries)

    root = etree.Element(qname("ssd", "SystemStructureDescription"), nsmap=NSMAP_SSD)
    root.set("version", "1.0")
    title = str(sc.raw.get("title") or sc.path.stem)
    root.set("name", sc.path.stem)
    root.set("description", title)
    root.set("generationTool", "cosim (SADA co-simulation platform)")
    system = etree.SubElement(root, qname("ssd", "System"), name="SADA", description=title)
    bindings = etree.SubElement(system, qname("ssd", "ParameterBindings"))
    etree.SubElement(bindings, qname("ssd", "ParameterBinding"), type=SSV_TYPE, source=SSV_FILE)
    elements = etree.SubElement(system, qname("ssd", "Elements"))
    used_units: dict[str, object] = {}
    system_params = []  # (qualified name, type, value, unit)
    for name, spec in sc.units.items():
        u = units[name]
        comp = etree.SubElement(elements, qname("ssd", "Component"), name=name, type=FMU_TYPE,
                                source=resource_of[spec.fmu.resolve()])
        conns = etree.SubElement(comp, qname("ssd", "Connectors"))
        defs = {d.name: d for d in (u.md.unitDefinitions or [])}
        for v in u.variables.values():
            if v.causality not in ("input", "output", "parameter", "calculatedParameter"):
                continue
            if v.type not in ("Real", "Integer", "Boolean", "String"):
                continue
            c = etree.SubElement(conns, qname("ssd", "Connector"), name=v.name, kind=v.causality)
            if v.description:
                c.set("description", v.description)
            t = etree.SubElement(c, qname("ssc", v.type))
            if v.type == "Real" and v.unit:
                t.set("unit", v.unit)
                if v.unit in defs:
                    used_units.setdefault(v.unit, defs[v.unit])
        if spec.parameters:
            comp_bind = etree.SubElement(comp, qname("ssd", "ParameterBindings"))
            pb = etree.SubElement(comp_bind, qname("ssd", "ParameterBinding"), type=SSV_TYPE)
            pv = etree.SubElement(pb, qname("ssd", "ParameterValues"))
            pset = _parameter_set(pv, PARAMETER_SET)
            params = etree.SubElement(pset, qname("ssv", "Parameters"))
            for p, value in spec.parameters.items():
                v = u.var(p)
                _parameter(params, p, v.type, value, v.unit)
                system_params.append((f"{name}.{p}", v.type, value, v.unit))
    connections = etree.SubElement(system, qname("ssd", "Connections"))
    for c in sc.connections:
        e = etree.SubElement(connections, qname("ssd", "Connection"), startElement=c.src_unit,
                             startConnector=c.src_var, endElement=c.dst_unit, endConnector=c.dst_var)
        if c.factor != 1.0 or c.offset != 0.0:
            etree.SubElement(e, qname("ssc", "LinearTransformation"), factor=_num(c.factor), offset=_num(c.offset))
    if not len(connections):
        system.remove(connections)

    if used_units:
        units_el = etree.SubElement(root, qname("ssd", "Units"))
        for uname in sorted(used_units):
            d = used_units[uname]
            ue = etree.SubElement(units_el, qname("ssc", "Unit"), name=uname)
            bu = d.baseUnit
            attrib = {}
            for k in ("kg", "m", "s", "A", "K", "mol", "cd", "rad"):
                val = int(getattr(bu, k, 0) or 0) if bu is not None else 0
                if val:
                    attrib[k] = str(val)
            if bu is not None and float(getattr(bu, "factor", 1.0)) != 1.0:
                attrib["factor"] = _num(bu.factor)
            if bu is not None and float(getattr(bu, "offset", 0.0)) != 0.0:
                attrib["offset"] = _num(bu.offset)
            etree.SubElement(ue, qname("ssc", "BaseUnit"), **attrib)

    exp = sc.experiment
    de = etree.SubElement(root, qname("ssd", "DefaultExperiment"), startTime=_num(exp.start), stopTime=_num(exp.stop))
    ann = etree.SubElement(etree.SubElement(de, qname("ssd", "Annotations")), qname("ssc", "Annotation"),
                           type=ANNOTATION_TYPE)
    master = etree.SubElement(ann, qname("sada", "Master"), nsmap={"sada": SADA_NS})
    for f in EXP_FIELDS:
        value = getattr(exp, f.name)
        if f.name in ("start", "stop"):
            continue
        master.set(f.name, _value_text("Boolean", value) if isinstance(value, bool)
                   else (_num(value) if isinstance(value, float) else str(value)))
    if exp.order:
        order = etree.SubElement(master, qname("sada", "Order"))
        for n in exp.order:
            etree.SubElement(order, qname("sada", "Element"), name=n)
    for n, m in exp.rates.items():
        etree.SubElement(master, qname("sada", "Rate"), element=n, multiple=str(int(m)))
    rec = etree.SubElement(master, qname("sada", "Record"), decimation=str(sc.decimation))
    if sc.record is not None:
        rec.set("all", "false")
        for r in sc.record:
            etree.SubElement(rec, qname("sada", "Variable"), name=r)
    analysis = dict(sc.analysis)
    if analysis.get("requirement"):
        req = (sc.path.parent / analysis["requirement"]).resolve()
        if not req.is_file():
            raise InputError(f"analysis.requirement: file {req} not found", file=str(sc.path),
                             line=sc.line_of("analysis", "requirement"))
        entry = f"resources/analysis/{req.name}"
        files[entry] = req.read_bytes()
        analysis["requirement"] = entry
    if analysis:
        a = etree.SubElement(master, qname("sada", "Analysis"), encoding="application/json")
        a.text = json.dumps(analysis, sort_keys=True)
    # SSP has no port or bond concept: the port maps and the bonds travel in the annotation (the
    # connections themselves are ordinary SSP connections, so other tools run the same system)
    ports = sc.ports or {n: unit_ports(n, {}) for n in sc.units}
    bonds = {"ports": declared_ports(ports), "bonds": bond_declarations(sc.connections, ports)}
    if bonds["ports"] or bonds["bonds"]:
        b = etree.SubElement(master, qname("sada", "Bonds"), encoding="application/json")
        b.text = json.dumps(bonds, sort_keys=True)

    ssv = etree.Element(qname("ssv", "ParameterSet"), nsmap={"ssv": SSV_NS}, version="1.0", name=PARAMETER_SET)
    params = etree.SubElement(ssv, qname("ssv", "Parameters"))
    for pname, vtype, value, unit in system_params:
        _parameter(params, pname, vtype, value, unit)
    files[SSV_FILE] = etree.tostring(ssv, xml_declaration=True, encoding="UTF-8", pretty_print=True)
    files["SystemStructure.ssd"] = etree.tostring(root, xml_declaration=True, encoding="UTF-8", pretty_print=True)

    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".part")
    with zipfile.ZipFile(tmp, "w", zipfile.ZIP_DEFLATED) as zf:
        for entry in ["SystemStructure.ssd"] + sorted(k for k in files if k != "SystemStructure.ssd"):
            info = zipfile.ZipInfo(entry, date_time=(1980, 1, 1, 0, 0, 0))
            info.compress_type = zipfile.ZIP_STORED if entry.endswith(".fmu") else zipfile.ZIP_DEFLATED
            info.external_attr = 0o644 << 16
            zf.writestr(info, files[entry])
    tmp.replace(out)
    return out


def _parameter_set(parent, name: str):
    return etree.SubElement(parent, qname("ssv", "ParameterSet"), version="1.0", name=name)


def _parameter(params, name: str, vtype: str, value, unit: str | None) -> None:
    p = etree.SubElement(params, qname("ssv", "Parameter"), name=name)
    if vtype not in ("Real", "Integer", "Boolean", "String"):
        raise InputError(f"parameter {name!r}: type {vtype} cannot be written to SSP")
    t = etree.SubElement(p, qname("ssv", vtype), value=_value_text(vtype, value))
    if vtype == "Real" and unit:
        t.set("unit", unit)
