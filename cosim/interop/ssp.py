"""SSP 1.0 export and import of scenarios (docs/architecture.md sections 5-7, docs/interoperability.md).

Export (:func:`cosim.interop.ssp_export.export_ssp`) writes one ``.ssp`` archive::

    SystemStructure.ssd        components, connectors (type, unit), connections (linear
                               transformations), units, default experiment + master annotation
    resources/NAME.fmu         the FMUs (pythonfmu FMUs with the libpython shim, cosim.interop.pyshim)
    resources/parameters.ssv   the scenario's parameter values, bound to the system
                               (names ``unit.parameter``)
    resources/analysis/...     the requirement mask named by [analysis], if any

The system-level ``.ssv`` is the reference.  Because the Ecos engine (0.7) reads only
component-level bindings and applies a parameter set only when it is named, every component
also carries the same values inline as the parameter set ``scenario`` (``ecos simulate
--parameterSet scenario``).  Master settings SSP 1.0 cannot hold (macro step, algorithm,
order, rates, extrapolation, tolerances, recorded variables, analysis) go into the default
experiment's annotation ``org.sada-cosim.engine.master``.

SSP has no port or bond concept: the port maps and the bonds travel as JSON in ``<sada:Bonds>``
of that annotation (docs/architecture.md section 3); the connections are ordinary SSP ones.

Import (:func:`load_ssp`) reads any SSP 1.0 file with fmpy's reader (schema validation on),
completes what that reader drops (linear transformations, the default experiment, connector
kinds) from the XML, and returns a :class:`cosim.model.scenario.Scenario`.  Unsupported content
(nested systems, signal dictionaries, parameter mappings, non-linear transformations,
connections to the system's own connectors, non-FMU components) is a clear
:class:`InputError` naming the file and the element.
"""

from __future__ import annotations

import dataclasses
import json
import math
import shutil
import stat
import tempfile
import zipfile
from pathlib import Path, PurePosixPath

from lxml import etree

from cosim.errors import InputError
from cosim.fmi.archive import check_expansion
from cosim.model.ports import attach_bonds, classify, parse_port_maps, unit_ports
from cosim.model.scenario import (
    Connection,
    Experiment,
    Scenario,
    UnitSpec,
    apply_overrides,
    check_experiment,
)
from cosim.model.workdir import TemporaryFolders

SSD_NS = "http://ssp-standard.org/SSP1/SystemStructureDescription"
SSC_NS = "http://ssp-standard.org/SSP1/SystemStructureCommon"
SSV_NS = "http://ssp-standard.org/SSP1/SystemStructureParameterValues"
SADA_NS = "urn:sada-cosim:ssp-annotation:1"
NSMAP_SSD = {"ssd": SSD_NS, "ssc": SSC_NS, "ssv": SSV_NS}
NS = {"ssd": SSD_NS, "ssc": SSC_NS, "ssv": SSV_NS, "sada": SADA_NS}
ANNOTATION_TYPE = "org.sada-cosim.engine.master"
PARAMETER_SET = "scenario"
FMU_TYPE = "application/x-fmu-sharedlibrary"
SSV_TYPE = "application/x-ssp-parameter-set"
SSV_FILE = "resources/parameters.ssv"

# Experiment fields written as attributes of <sada:Master> (all but order and rates).
EXP_FIELDS = [f for f in dataclasses.fields(Experiment) if f.name not in ("order", "rates")]

_SSP_MAX_BYTES = 2 * 1024 * 1024 * 1024
_SSP_MAX_ENTRIES = 20000


def qname(ns: str, tag: str) -> str:
    """Clark notation ``{namespace}tag`` of a tag in one of the namespaces of :data:`NS`."""
    return f"{{{NS[ns]}}}{tag}"


# --- import ---------------------------------------------------------------------------------

def _check_ssp(path: Path) -> list[zipfile.ZipInfo]:
    if not path.is_file():
        raise InputError("file not found", file=str(path))
    try:
        with zipfile.ZipFile(path) as zf:
            infos = zf.infolist()
    except (zipfile.BadZipFile, OSError) as exc:
        raise InputError(f"not an SSP (zip) archive: {exc}", file=str(path)) from None
    if len(infos) > _SSP_MAX_ENTRIES:
        raise InputError(f"archive has {len(infos)} entries (limit {_SSP_MAX_ENTRIES})", file=str(path))
    total = packed = 0
    names = set()
    for info in infos:
        p = PurePosixPath(info.filename.replace("\\", "/"))
        if info.filename.startswith(("/", "\\")) or p.is_absolute() or ".." in p.parts or \
                (len(info.filename) > 1 and info.filename[1] == ":"):
            raise InputError(f"archive entry {info.filename!r} leaves the archive (absolute path or ..)",
                             file=str(path))
        if stat.S_ISLNK(info.external_attr >> 16):
            raise InputError(f"archive entry {info.filename!r} is a symbolic link", file=str(path))
        total += info.file_size
        packed += info.compress_size
        names.add(str(p))
    if total > _SSP_MAX_BYTES:
        raise InputError(f"archive expands to {total} bytes (limit {_SSP_MAX_BYTES})", file=str(path))
    check_expansion(total, packed, str(path))
    if "SystemStructure.ssd" not in names:
        raise InputError("archive has no SystemStructure.ssd", file=str(path))
    return infos


def _extract(path: Path, infos: list[zipfile.ZipInfo], target: Path | None, owned: TemporaryFolders) -> Path:
    if target is None:
        target = Path(tempfile.mkdtemp(prefix="cosim_ssp_"))
        owned.add(target)
    target.mkdir(parents=True, exist_ok=True)
    root = target.resolve()
    with zipfile.ZipFile(path) as zf:
        for info in infos:
            if info.is_dir():
                continue
            dest = (root / info.filename).resolve()
            if root not in dest.parents:
                raise InputError(f"archive entry {info.filename!r} leaves the extraction folder", file=str(path))
            dest.parent.mkdir(parents=True, exist_ok=True)
            with zf.open(info) as src, open(dest, "wb") as dst:
                shutil.copyfileobj(src, dst, 1 << 20)
    return root


def _first_lines(text: str, n: int = 3) -> str:
    lines = [ln.strip() for ln in str(text).splitlines() if ln.strip()]
    if lines and lines[0].startswith("Failed to validate"):
        lines = lines[1:]
    return "; ".join(lines[:n])


def _convert(value, vtype: str, where: str, file: str):
    try:
        if vtype == "Real":
            return float(value)
        if vtype == "Integer":
            return int(value)
        if vtype == "Boolean":
            if str(value).lower() in ("true", "1"):
                return True
            if str(value).lower() in ("false", "0"):
                return False
            raise ValueError(value)
        if vtype == "String":
            return "" if value is None else str(value)
    except (TypeError, ValueError):
        raise InputError(f"{where}: value {value!r} is not a valid {vtype}", file=file) from None
    raise InputError(f"{where}: parameters of type {vtype} are not supported (Real, Integer, Boolean, String)",
                     file=file)


def load_ssp(path: str | Path, overrides: dict[str, object] | None = None,
             extract_dir: str | Path | None = None, given: dict[str, str] | None = None) -> Scenario:
    """Read an SSP 1.0 archive into a :class:`Scenario`, then apply ``overrides`` (``given``: their
    command-line text, for the record; cosim.model.overrides).

    Without ``extract_dir`` the FMUs are extracted to a private temporary folder that the scenario
    owns (``Scenario.temporary``): ``with load_ssp(p) as sc:`` or ``sc.close()`` removes it, and an
    archive refused after extraction leaves nothing behind (cosim/model/workdir.py)."""
    owned = TemporaryFolders()
    try:
        sc = _read_ssp(Path(path).resolve(), overrides, extract_dir, owned, given)
    except BaseException:
        owned.cleanup()
        raise
    sc.temporary = owned
    return sc


def _read_ssp(path: Path, overrides: dict[str, object] | None, extract_dir: str | Path | None,
              owned: TemporaryFolders, given: dict[str, str] | None = None) -> Scenario:
    from fmpy.ssp.ssd import Component, SignalDictionaryReference, System, read_ssd

    file = str(path)
    infos = _check_ssp(path)
    try:
        ssd = read_ssd(file, validate=True)
    except Exception as exc:
        raise InputError(f"not a valid SSP 1.0 system structure: {_first_lines(exc)}", file=file) from None
    if ssd.version != "1.0":
        raise InputError(f"SSP version {ssd.version!r} is not supported (1.0)", file=file)
    with zipfile.ZipFile(path) as zf:
        xml = etree.fromstring(zf.read("SystemStructure.ssd"))
    sys_xml = xml.find("ssd:System", NS)
    system = ssd.system

    # --- what we do not support -------------------------------------------------------------
    for el in system.elements:
        if isinstance(el, System):
            raise InputError(f"system {system.name!r}: nested system {el.name!r} is not supported "
                             "(flatten it into one system)", file=file)
        if isinstance(el, SignalDictionaryReference):
            raise InputError(f"system {system.name!r}: signal dictionary reference {el.name!r} is not supported",
                             file=file)
    if sys_xml.find("ssd:SignalDictionaries", NS) is not None:
        raise InputError(f"system {system.name!r}: signal dictionaries are not supported", file=file)
    components = [el for el in system.elements if isinstance(el, Component)]
    if not components:
        raise InputError(f"system {system.name!r} has no component", file=file)

    root = _extract(path, infos, Path(extract_dir) if extract_dir else None, owned)
    names_in_zip = {PurePosixPath(i.filename).as_posix() for i in infos}

    units: dict[str, UnitSpec] = {}
    kinds: dict[str, dict[str, str]] = {}
    for comp in components:
        where = f"component {comp.name!r}"
        ctype = comp.type or FMU_TYPE
        if ctype != FMU_TYPE:
            raise InputError(f"{where}: type {ctype!r} is not supported (only {FMU_TYPE})", file=file)
        if not comp.name or not comp.name.replace("_", "a").isalnum() or comp.name[0].isdigit():
            raise InputError(f"{where}: the name must be an identifier (letters, digits, _)", file=file)
        src = comp.source or ""
        if "://" in src or src.startswith("file:"):
            raise InputError(f"{where}: source {src!r} is a URI; only FMUs inside the archive are supported",
                             file=file)
        rel = PurePosixPath(src).as_posix()
        if rel not in names_in_zip:
            raise InputError(f"{where}: source {src!r} is not in the archive", file=file)
        units[comp.name] = UnitSpec(comp.name, root / rel, {}, None)
        kinds[comp.name] = {c.name: c.kind for c in comp.connectors}

    # --- parameters: component-level bindings first, then the system level (it wins) --------
    def apply_binding(binding, where: str, target_unit: str | None) -> None:
        if binding.type not in (None, SSV_TYPE):
            raise InputError(f"{where}: parameter binding type {binding.type!r} is not supported", file=file)
        if binding.parameterMapping:
            raise InputError(f"{where}: parameter mappings (.ssm) are not supported", file=file)
        prefix = binding.prefix or ""
        for pset in binding.parameterValues:
            for p in pset.parameters:
                if p.type is None:
                    raise InputError(f"{where}: parameter {p.name!r} has no value element", file=file)
                name = prefix + p.name
                if target_unit is None:
                    unit, sep, var = name.partition(".")
                    if not sep or unit not in units:
                        raise InputError(f"{where}: parameter {name!r} does not name 'component.variable' of "
                                         f"this system (components: {', '.join(units)})", file=file)
                else:
                    unit, var = target_unit, name
                units[unit].parameters[var] = _convert(p.value, p.type, f"{where}: parameter {name!r}", file)

    for comp in components:
        for b in comp.parameterBindings:
            apply_binding(b, f"component {comp.name!r}", comp.name)
    for b in system.parameterBindings:
        apply_binding(b, f"system {system.name!r}", None)

    # --- connections (fmpy's reader drops ssc:LinearTransformation: read the XML) ---------------
    conns: list[Connection] = []
    xml_conns = sys_xml.findall("ssd:Connections/ssd:Connection", NS)
    for xc in xml_conns:
        se, sc_, ee, ec = (xc.get("startElement"), xc.get("startConnector"), xc.get("endElement"),
                           xc.get("endConnector"))
        label = f"connection {se or system.name}.{sc_} -> {ee or system.name}.{ec}"
        if se is None or ee is None:
            raise InputError(f"{label}: connections to the system's own connectors are not supported", file=file)
        for el, con in ((se, sc_), (ee, ec)):
            if el not in units:
                raise InputError(f"{label}: no component named {el!r}", file=file)
            if con not in kinds[el]:
                raise InputError(f"{label}: component {el!r} declares no connector {con!r}", file=file)
        factor, offset = 1.0, 0.0
        for child in xc:
            tag = etree.QName(child).localname
            if tag == "LinearTransformation":
                try:
                    factor = float(child.get("factor", "1.0"))
                    offset = float(child.get("offset", "0.0"))
                except ValueError:
                    raise InputError(f"{label}: bad LinearTransformation factor/offset", file=file) from None
                if not (math.isfinite(factor) and math.isfinite(offset)):
                    raise InputError(f"{label}: LinearTransformation must be finite", file=file)
            elif tag in ("BooleanMappingTransformation", "IntegerMappingTransformation",
                         "EnumerationMappingTransformation"):
                raise InputError(f"{label}: {tag} is not supported (only LinearTransformation)", file=file)
        ks, ke = kinds[se][sc_], kinds[ee][ec]
        if ks == "output" and ke == "input":
            conns.append(Connection(se, sc_, ee, ec, factor, offset))
        elif ks == "input" and ke == "output":
            if factor != 1.0 or offset != 0.0:
                raise InputError(f"{label}: a transformation on a connection written input -> output is "
                                 "ambiguous; write it output -> input", file=file)
            conns.append(Connection(ee, ec, se, sc_, factor, offset))
        else:
            raise InputError(f"{label}: connects a {ks} to a {ke}; only output -> input connections are "
                             "supported (no parameter connections)", file=file)
    seen: dict[tuple[str, str], Connection] = {}
    for c in conns:
        if (c.dst_unit, c.dst_var) in seen:
            raise InputError(f"input {c.dst_unit}.{c.dst_var} is connected twice", file=file)
        seen[(c.dst_unit, c.dst_var)] = c

    # --- experiment ----------------------------------------------------------------------------
    exp = Experiment()
    record: list[str] | None = None
    decimation = 1
    analysis: dict = {}
    de = xml.find("ssd:DefaultExperiment", NS)
    bonds_doc: dict = {}  # port maps and bonds (our annotation); without it: the naming convention
    master = None
    step_given = False
    if de is not None:
        for attr, key in (("startTime", "start"), ("stopTime", "stop")):
            if de.get(attr) is not None:
                try:
                    setattr(exp, key, float(de.get(attr)))
                except ValueError:
                    raise InputError(f"DefaultExperiment: {attr}={de.get(attr)!r} is not a number", file=file) from None
        for a in de.findall("ssd:Annotations/ssc:Annotation", NS):
            if a.get("type") == ANNOTATION_TYPE:
                master = a.find("sada:Master", NS)
    if master is not None:
        for f in EXP_FIELDS:
            text = master.get(f.name)
            if text is None or f.name in ("start", "stop"):
                continue
            kind = type(getattr(exp, f.name))
            try:
                value = (text.lower() == "true") if kind is bool else kind(text)
            except ValueError:
                raise InputError(f"annotation {ANNOTATION_TYPE}: {f.name}={text!r} is not a {kind.__name__}",
                                 file=file) from None
            setattr(exp, f.name, value)
            step_given = step_given or f.name == "step"
        order = master.find("sada:Order", NS)
        if order is not None:
            exp.order = [e.get("name") for e in order.findall("sada:Element", NS)]
        for r in master.findall("sada:Rate", NS):
            exp.rates[r.get("element")] = int(r.get("multiple"))
        rec = master.find("sada:Record", NS)
        if rec is not None:
            decimation = int(rec.get("decimation", "1"))
            if rec.get("all", "true") == "false":
                record = [v.get("name") for v in rec.findall("sada:Variable", NS)]
        bonds_doc = _json_element(master, "Bonds", file)
        analysis = _json_element(master, "Analysis", file)
        if analysis.get("requirement"):
            req = PurePosixPath(analysis["requirement"]).as_posix()
            if req not in names_in_zip:
                raise InputError(f"analysis.requirement {req!r} is not in the archive", file=file)
            analysis["requirement"] = str(root / req)
    if not step_given:
        exp.step = _default_step(units)
    _check_experiment(exp, units, record, decimation, file)

    raw = {"title": xml.get("description") or xml.get("name"),
           "experiment": {f.name: getattr(exp, f.name) for f in dataclasses.fields(exp)
                          if getattr(exp, f.name) is not None},
           "units": {n: {"fmu": str(s.fmu), "parameters": dict(s.parameters)} for n, s in units.items()},
           "connections": [{"from": f"{c.src_unit}.{c.src_var}", "to": f"{c.dst_unit}.{c.dst_var}",
                            "factor": c.factor, "offset": c.offset} for c in conns],
           "record": {"variables": record, "decimation": decimation} if record is not None
           else {"decimation": decimation},
           "analysis": analysis}
    maps = bonds_doc.get("ports") or {}
    for n in maps:
        if n not in units:
            raise InputError(f"annotation {ANNOTATION_TYPE}: port map of unknown component {n!r}", file=file)
        raw["units"][n]["ports"] = maps[n]
    ports = {n: unit_ports(n, parse_port_maps(n, maps.get(n, {}), path, lambda *k: None)) for n in units}
    conns = attach_bonds([classify(c, ports) for c in conns], ports, list(bonds_doc.get("bonds") or []), file)
    sc = Scenario(path, exp, units, conns, record, decimation, dict(analysis), raw, "", ports)
    if "settle_time" in analysis:
        sc.settle_source = "scenario"
    if overrides:
        apply_overrides(sc, overrides, given)
    return sc


def _json_element(master, tag: str, file: str) -> dict:
    """The JSON object in ``<sada:TAG>`` of the master annotation ({} if absent)."""
    el = master.find(f"sada:{tag}", NS)
    try:
        doc = json.loads(el.text) if el is not None and el.text else {}
    except json.JSONDecodeError as exc:
        raise InputError(f"annotation {ANNOTATION_TYPE}: {tag} is not JSON: {exc}", file=file) from None
    if not isinstance(doc, dict):
        raise InputError(f"annotation {ANNOTATION_TYPE}: {tag} must be a JSON object", file=file)
    return doc


def _default_step(units: dict[str, UnitSpec]) -> float:
    """No master annotation: the smallest default step of the FMUs, else 1e-4 s."""
    from cosim.fmi.description import read_description

    steps = []
    for spec in units.values():
        try:
            md = read_description(spec.fmu).md
        except InputError:  # refused here, it is refused with its reason when the system is built
            continue
        de = md.defaultExperiment
        if de is not None and de.stepSize:
            steps.append(float(de.stepSize))
    return min(steps) if steps else Experiment().step


def _check_experiment(exp: Experiment, units, record, decimation: int, file: str) -> None:
    """The same checks as a TOML scenario's experiment (step count, step grid, every value's range),
    then what only an SSP can get wrong (component names)."""
    where = f"annotation {ANNOTATION_TYPE}"
    check_experiment(exp, Path(file), origin=f"SSP DefaultExperiment and {where}")
    for n in list(exp.order or []) + list(exp.rates):
        if n not in units:
            raise InputError(f"{where}: names unknown component {n!r}", file=file)
    if any(m < 1 for m in exp.rates.values()):
        raise InputError(f"{where}: rate multiples must be positive integers", file=file)
    for r in record or []:
        if "." not in r or r.split(".", 1)[0] not in units:
            raise InputError(f"{where}: recorded variable {r!r} does not name 'component.variable'", file=file)
    if decimation < 1:
        raise InputError(f"{where}: record decimation must be at least 1", file=file)


def load_any(path: str | Path, overrides: dict[str, object] | None = None,
             given: dict[str, str] | None = None) -> Scenario:
    """A scenario from a TOML file or an SSP archive (by suffix); ``given``: as for :func:`load_ssp`."""
    from cosim.model.scenario import load_scenario

    p = Path(path)
    if p.suffix.lower() == ".ssp":
        return load_ssp(p, overrides, given=given)
    return load_scenario(p, overrides, given)
