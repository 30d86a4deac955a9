"""``cosim export-fmu``: the assembled SADA as one FMI 2.0 co-simulation FMU.

For a system integrator's spacecraft model the whole scenario becomes one FMU:

- inputs ``step_rate_command`` (full steps per second) and ``direction_command`` (+1/-1):
  the SADE's step rate and direction;
- outputs ``Fx, Fy, Fz, Tx, Ty, Tz``: the interface loads of the scenario's InterfaceLoads unit;
- parameters: every parameter value the scenario sets, named ``unit.parameter`` (start = the
  scenario's value), except the SADE's ``step_rate`` and ``direction``, which are the inputs.

Our units are pure standard-library Python (``SadaSlave`` subclasses), so the composite is a
pythonfmu FMU whose slave (:mod:`cosim.interop.composite_slave`, copied in under a hash-versioned
name) embeds the unit modules taken from the scenario's own FMUs (``resources/*.py``, hash-versioned
names, docs/architecture.md section 8) and steps them in-process with *exactly* the sequence of
:class:`cosim.engine.execution.Execution`: the same initialisation, and per macro step the
algorithm's own :class:`~cosim.engine.algorithms.schedule.Schedule` (the one the Python and the C
step loops run), handed over in the configuration with the connection factor/offset arithmetic,
extrapolation and multi-rate rules and the same time points ``start + k h``.  Values move as
Python floats, which is what pythonfmu hands a unit through fmi2SetReal/fmi2GetReal, so the
composite reproduces ``cosim run`` of the same scenario to the last bit (tested at 1e-9).

The host's communication step must be a whole multiple of the scenario's macro step ``h``; the
composite takes that many internal macro steps per doStep.  Its ``DefaultExperiment`` is the
scenario's start, stop and macro step; its ``description`` says which output interval resolves the
scenario's analysis range and why (:func:`output_interval_note`).  The archive declares the
platforms of its ``binaries/`` folders only, each checked to hold a library of that platform's
format that exports every FMI 2.0 co-simulation function (:func:`checked_platforms`).

Step-rate command semantics: a change takes effect at the next controller sample of the SADE.
The SADE computes its electrical angle from absolute time (``theta = pi/2 (s0 + f t)``), so the
SADE, run with ``motion_command = "input"``, integrates the commanded rate from its own inputs
``step_rate_command`` / ``direction_command``, so the angle is continuous at that sample (no jump;
docs/interoperability.md); the composite touches no private attribute of a unit.
"""

from __future__ import annotations

import hashlib
import json
import math
import sys
import tempfile
import uuid
from pathlib import Path
from xml.etree import ElementTree as ET

from cosim.errors import CosimError, InputError
from cosim.model.roles import role_of
from cosim.model.scenario import ALGORITHMS, Scenario

LOAD_OUTPUTS = ("Fx", "Fy", "Fz", "Tx", "Ty", "Tz")
COMMANDS = (("step_rate_command", "step_rate", "1/s", "Commanded SADE step rate (full steps per second)"),
            ("direction_command", "direction", "1", "Commanded direction of rotation: +1 or -1 (sign taken)"))
FIXED_DATE = "2026-01-01T00:00:00Z"
# the composite's slave, copied into the FMU; never imported here: the pythonfmu FMUs this process
# runs bring their own copy of pythonfmu and all share sys.modules (build_pythonfmu)
SLAVE_SOURCE = Path(__file__).with_name("composite_slave.py")

# every function an FMI 2.0 co-simulation library exports (fmi2Functions.h)
FMI2_CS_FUNCTIONS = (
    "fmi2GetTypesPlatform", "fmi2GetVersion", "fmi2SetDebugLogging", "fmi2Instantiate", "fmi2FreeInstance",
    "fmi2SetupExperiment", "fmi2EnterInitializationMode", "fmi2ExitInitializationMode", "fmi2Terminate",
    "fmi2Reset", "fmi2GetReal", "fmi2GetInteger", "fmi2GetBoolean", "fmi2GetString", "fmi2SetReal",
    "fmi2SetInteger", "fmi2SetBoolean", "fmi2SetString", "fmi2GetFMUstate", "fmi2SetFMUstate",
    "fmi2FreeFMUstate", "fmi2SerializedFMUstateSize", "fmi2SerializeFMUstate", "fmi2DeSerializeFMUstate",
    "fmi2GetDirectionalDerivative", "fmi2SetRealInputDerivatives", "fmi2GetRealOutputDerivatives",
    "fmi2DoStep", "fmi2CancelStep", "fmi2GetStatus", "fmi2GetRealStatus", "fmi2GetIntegerStatus",
    "fmi2GetBooleanStatus", "fmi2GetStringStatus")


def _elf_x86_64(data: bytes) -> bool:
    return data[:4] == b"\x7fELF" and data[4:5] == b"\x02" and int.from_bytes(data[18:20], "little") == 62


def _pe_amd64(data: bytes) -> bool:
    if data[:2] != b"MZ" or len(data) < 64:
        return False
    pe = int.from_bytes(data[0x3C:0x40], "little")
    return data[pe:pe + 4] == b"PE\0\0" and int.from_bytes(data[pe + 4:pe + 6], "little") == 0x8664


def _macho_64(data: bytes) -> bool:
    return data[:4] == b"\xcf\xfa\xed\xfe"


# binaries/<platform>/<model identifier><extension>: (extension, executable format check)
PLATFORMS = {"linux64": (".so", _elf_x86_64), "win64": (".dll", _pe_amd64), "darwin64": (".dylib", _macho_64)}


def checked_platforms(entries: dict[str, bytes], model_identifier: str) -> tuple[dict[str, bytes], list[str], dict]:
    """Keep the ``binaries/<platform>/`` folders that really hold the FMU's library.

    A folder stays when ``<model identifier><ext>`` is there, is an executable of that platform
    (ELF x86-64, PE32+ AMD64, Mach-O 64) and names every FMI 2.0 co-simulation function.  Returns the
    entries without the other folders, the platforms kept and ``{platform: why it was dropped}``.
    """
    folders = sorted({n.split("/")[1] for n in entries if n.startswith("binaries/") and n.count("/") >= 2})
    kept, dropped = [], {}
    for plat in folders:
        ext, is_format = PLATFORMS.get(plat, (None, None))
        data = entries.get(f"binaries/{plat}/{model_identifier}{ext}") if ext else None
        if ext is None:
            dropped[plat] = "a platform this export does not know"
        elif data is None:
            dropped[plat] = f"no {model_identifier}{ext}"
        elif not is_format(data):
            dropped[plat] = f"{model_identifier}{ext} is not a {plat} library"
        else:
            missing = [f for f in FMI2_CS_FUNCTIONS if f.encode() + b"\0" not in data]
            if missing:
                dropped[plat] = f"{model_identifier}{ext} does not export {', '.join(missing[:3])}"
            else:
                kept.append(plat)
    out = {n: v for n, v in entries.items()
           if not (n.startswith("binaries/") and n.count("/") >= 2 and n.split("/")[1] in dropped)}
    return out, kept, dropped


def output_interval_note(sc: Scenario) -> str:
    """The output interval that resolves the scenario's analysis range, and why (the composite's
    ``description``): ``dt <= 1 / (2 f_max)`` (Nyquist of point samples, no anti-alias filter), the
    micro-step line and its harmonics in that range, where content above ``1 / (2 dt)`` folds, and
    fmpy's rule for a missing ``output_interval``."""
    from cosim.analysis.drive_orders import scenario_drive
    from cosim.analysis.plots import analysis_f_max
    from cosim.analysis.report import analysis_settings

    h = float(sc.experiment.step)
    try:
        bands, requirement, _, _ = analysis_settings(sc.analysis, sc.path.parent)
    except InputError:
        bands, requirement = None, None
    f_max = analysis_f_max(requirement, bands, 1.0 / h)
    dt = 1.0 / (2.0 * f_max)
    text = (f"Output interval: at most {dt * 1e3:.3g} ms resolves [0:{f_max:g}] Hz, the scenario's analysis range "
            f"(Nyquist: a point sample every dt shows lines up to 1/(2 dt)).")
    drive = scenario_drive(sc)
    if drive is not None and drive.f_mu > 0:
        f_mu = drive.f_mu
        n_in = int(f_max // f_mu)
        if n_in >= 1:
            up = f" and its harmonics up to {n_in} f_mu = {n_in * f_mu:.4g} Hz" if n_in > 1 else ""
            text += (f" The micro-step line f_mu = {drive.microsteps} x {drive.f_s:.4g} full steps/s = {f_mu:.4g} "
                     f"Hz{up} then appear at their own frequencies.")
            nxt = (n_in + 1) * f_mu
            text += (f" The loads are point samples without an anti-alias filter: content above 1/(2 dt) folds "
                     f"into the band (at {dt * 1e3:.3g} ms, {n_in + 1} f_mu = {nxt:.4g} Hz appears at "
                     f"{abs(nxt - round(nxt * dt) / dt):.4g} Hz).")
        else:
            text += (f" The micro-step line f_mu = {f_mu:.4g} Hz is above that range: at an interval dt it appears at "
                     f"|f_mu - k/dt|; dt <= {1e3 / (f_mu + f_max):.3g} ms keeps it above {f_max:g} Hz.")
    k = max(0, math.floor(math.log2(dt / h) + 1e-9)) if dt >= h else 0
    text += (f" stepSize is the macro step {h * 1e3:.3g} ms (lines up to {0.5 / h:.4g} Hz). fmpy's simulate_fmu "
             f"without output_interval takes stepSize, doubled until at most 1000 samples: it stays within "
             f"{dt * 1e3:.3g} ms for runs up to {1000 * h * 2 ** k:.4g} s; give output_interval for longer ones.")
    return text


def _pythonfmu_sources(fmu: Path) -> tuple[str, dict[str, bytes], object]:
    """(unit module name, {file name: code} of its resources/*.py, model description)."""
    import zipfile

    from cosim.fmi.description import read_description

    md = read_description(fmu).md  # the archive checks come first: an FMU is untrusted input
    with zipfile.ZipFile(fmu) as zf:
        names = zf.namelist()
        if "resources/slavemodule.txt" not in names:
            raise InputError("export-fmu embeds pythonfmu units only; this FMU is not a pythonfmu FMU "
                             "(no resources/slavemodule.txt)", file=str(fmu))
        module = zf.read("resources/slavemodule.txt").decode().strip()
        files = {n[len("resources/"):]: zf.read(n) for n in names
                 if n.startswith("resources/") and n.endswith(".py") and n.count("/") == 1}
    if f"{module}.py" not in files:
        raise InputError(f"FMU resources have no {module}.py", file=str(fmu))
    return module, files, md


def composite_config(sc: Scenario) -> tuple[dict, dict[str, bytes]]:
    """The composite's configuration (from the checked system and master plan) and its modules."""
    from cosim.engine.algorithms import available
    from cosim.engine.execution import Execution
    from cosim.model.system import System

    exp = sc.experiment
    found = available()  # in the scenario files' order of the algorithms
    embeddable = [n for n in ALGORITHMS if getattr(found.get(n), "embeddable", False)]
    if exp.algorithm not in embeddable:
        raise InputError(f"export-fmu: algorithm {exp.algorithm!r} cannot be embedded; use "
                         f"{' or '.join(embeddable)} (an FMU cannot roll back its host)", file=str(sc.path))
    system = System(sc)
    master = Execution(system, progress=False)
    files: dict[str, bytes] = {}
    out_names: dict[str, list[str]] = {}
    offsets: dict[str, int] = {}
    total = 0
    modules = {}
    for n, u in system.units.items():
        module, pyfiles, md = _pythonfmu_sources(u.path)
        for fname, code in pyfiles.items():
            if fname in files and files[fname] != code:
                raise InputError(f"export-fmu: two units bundle different {fname}; give every module a unique, "
                                 "versioned name (docs/architecture.md section 8)", file=str(u.path))
            files[fname] = code
        modules[n] = (module, md.coSimulation.modelIdentifier)
        outs = [v.name for v in u.variables.values() if v.causality == "output" and v.type == "Real"]
        out_names[n] = outs
        offsets[n] = total
        total += len(outs)
    y_index = {f"{n}.{o}": offsets[n] + i for n, outs in out_names.items() for i, o in enumerate(outs)}

    loads = [n for n, outs in out_names.items() if all(o in outs for o in LOAD_OUTPUTS)]
    if len(loads) != 1:
        raise InputError("export-fmu needs exactly one unit with the interface loads Fx, Fy, Fz, Tx, Ty, Tz "
                         f"(found {len(loads)})", file=str(sc.path))
    sade = [n for n, u in system.units.items() if role_of(u.description) == "sade"
            and "step_rate" in u.variables and "direction" in u.variables]
    if len(sade) != 1:
        raise InputError("export-fmu needs exactly one SADE unit (model Sade with step_rate and direction) for "
                         f"the step-rate command inputs (found {len(sade)})", file=str(sc.path))
    sade_name = sade[0]
    inputs: dict[str, list] = {n: [] for n in system.units}
    for c in system.connections:
        src = y_index.get(f"{c.src_unit}.{c.src_var}")
        if src is None:
            raise InputError(f"connection {c.label}: source is not a Real output", file=str(sc.path), line=c.line)
        inputs[c.dst_unit].append([c.dst_var, src, float(c.factor), float(c.offset)])
    units_cfg = []
    for n in system.units:
        units_cfg.append({"name": n, "module": modules[n][0], "class": modules[n][1], "inputs": inputs[n],
                          "outputs": out_names[n], "out0": offsets[n], "rate": master.rates[n],
                          "ft": n in master.ft_units})
    parameters = []
    for n, spec in sc.units.items():
        u = system.units[n]
        for p, value in spec.parameters.items():
            if n == sade_name and p in ("step_rate", "direction"):
                continue
            v = u.var(p)
            vtype = v.type if v.type in ("Real", "Integer", "String", "Boolean") else None
            if vtype is None:
                raise InputError(f"export-fmu: units.{n}.{p} has type {v.type}, not supported", file=str(sc.path))
            parameters.append([n, p, vtype, value, v.unit, v.description or f"{n}.{p}"])
    lu = system.units[loads[0]]
    sade_params = sc.units[sade_name].parameters
    config = {
        "description": f"SADA assembly of scenario {sc.path.name} ({sc.raw.get('title', '')}). "
                       + output_interval_note(sc),
        "experiment": {"start": exp.start, "stop": exp.stop, "step": exp.step, "algorithm": exp.algorithm,
                       "extrapolation": exp.extrapolation},
        "units": units_cfg, "topo": system.topo_order, "schedule": master.algorithm.schedule.to_config(),
        "n_outputs": max(total, 1), "parameters": parameters, "sade": sade_name,
        "timing": master.input_time_references(),
        "commands": [list(c) for c in COMMANDS],
        "command_start": [sade_params.get("step_rate"), sade_params.get("direction")],
        "load_names": list(LOAD_OUTPUTS), "load_outputs": [y_index[f"{loads[0]}.{o}"] for o in LOAD_OUTPUTS],
        "load_descriptions": [lu.variables[o].description or o for o in LOAD_OUTPUTS],
        "load_units": [lu.variables[o].unit or "" for o in LOAD_OUTPUTS],
    }
    # units of every Real the composite declares, with their definitions from the unit FMUs
    unit_defs = {}
    for u in system.units.values():
        for d in u.md.unitDefinitions or []:
            unit_defs.setdefault(d.name, d)
    config["_unit_defs"] = unit_defs
    return config, files


def _post_process(xml: bytes, config: dict, content_hash: str) -> bytes:
    root = ET.fromstring(xml)
    root.set("guid", "{" + str(uuid.uuid5(uuid.NAMESPACE_URL, f"sada:composite:{content_hash}")) + "}")
    root.set("generationDateAndTime", FIXED_DATE)
    root.set("version", content_hash[:10])
    cs = root.find("CoSimulation")
    cs.set("canGetAndSetFMUstate", "true")
    cs.set("canSerializeFMUstate", "false")
    cs.set("canHandleVariableCommunicationStepSize", "true")
    units = {f"{p[0]}.{p[1]}": p[4] for p in config["parameters"] if p[2] == "Real"}
    units.update({c[0]: c[2] for c in COMMANDS})
    units.update(dict(zip(config["load_names"], config["load_units"], strict=True)))
    defs = config["_unit_defs"]
    used = set()
    variables = root.find("ModelVariables")
    index_of = {}
    for i, sv in enumerate(variables.findall("ScalarVariable"), start=1):
        index_of[sv.get("name")] = i
        real = sv.find("Real")
        unit = units.get(sv.get("name"))
        if real is not None and unit:
            real.set("unit", unit)
            used.add(unit)
    if used:
        node = ET.Element("UnitDefinitions")
        for name in sorted(used):
            ue = ET.SubElement(node, "Unit", {"name": name})
            d = defs.get(name)
            attrib = {}
            if d is not None and d.baseUnit is not None:
                for k in ("kg", "m", "s", "A", "K", "mol", "cd", "rad"):
                    if int(getattr(d.baseUnit, k, 0) or 0):
                        attrib[k] = str(int(getattr(d.baseUnit, k)))
                if float(d.baseUnit.factor) != 1.0:
                    attrib["factor"] = repr(float(d.baseUnit.factor))
                if float(d.baseUnit.offset) != 0.0:
                    attrib["offset"] = repr(float(d.baseUnit.offset))
            ET.SubElement(ue, "BaseUnit", attrib)
        root.insert(list(root).index(cs) + 1, node)
    outputs = root.find("ModelStructure/Outputs")
    if outputs is not None:
        for unknown in outputs.findall("Unknown"):
            unknown.set("dependencies", "")  # the loads depend on states only (no feed-through)
    ET.indent(root)
    return b'<?xml version="1.0" encoding="UTF-8"?>\n' + ET.tostring(root, encoding="utf-8") + b"\n"


_BUILD = """
import sys
from pathlib import Path
from pythonfmu import FmuBuilder
out = FmuBuilder.build_FMU(Path(sys.argv[1]), dest=Path(sys.argv[2]), project_files=[Path(p) for p in sys.argv[3:]])
print(out)
"""


def build_pythonfmu(script: Path, dest: Path, project: list[Path]) -> Path:
    """Run pythonfmu's builder in a fresh interpreter and return the FMU it wrote.

    Not in this process: once a pythonfmu FMU has run in-process (fmpy, ecospy), ``import pythonfmu``
    returns the copy bundled in that FMU's resources, which has no binaries: the build would silently
    make an FMU without ``binaries/``.
    """
    import subprocess

    dest.mkdir(parents=True, exist_ok=True)
    proc = subprocess.run([sys.executable, "-c", _BUILD, str(script), str(dest), *map(str, project)],
                          capture_output=True, text=True, cwd=str(dest))
    if proc.returncode != 0:
        tail = "\n".join(proc.stderr.strip().splitlines()[-6:])
        raise CosimError(f"export-fmu: building the composite failed:\n{tail}")
    fmu = Path(proc.stdout.strip().splitlines()[-1])
    import zipfile

    with zipfile.ZipFile(fmu) as zf:
        names = zf.namelist()
    if not any(n.startswith("binaries/") for n in names):
        raise CosimError("export-fmu: pythonfmu produced an FMU without binaries")
    return fmu


def export_fmu(sc: Scenario, out: str | Path, shim: bool = True) -> Path:
    """Build the composite FMU of scenario ``sc`` into ``out``; validate it; return the path."""
    from fmpy.validation import validate_fmu

    from cosim.interop.pyshim import ShimError, read_entries, shim_entries, write_entries

    out = Path(out)
    if out.suffix.lower() != ".fmu":
        raise InputError("the FMU file name must end in .fmu", file=str(out))
    config, files = composite_config(sc)
    unit_defs = config.pop("_unit_defs")
    cfg_text = json.dumps(config, sort_keys=True)
    script = SLAVE_SOURCE.read_text()
    content_hash = hashlib.sha256((script + cfg_text + "".join(f"{k}:{hashlib.sha256(v).hexdigest()}"
                                                               for k, v in sorted(files.items()))).encode()).hexdigest()
    module = f"sada_composite_{content_hash[:10]}"
    config["_unit_defs"] = unit_defs
    with tempfile.TemporaryDirectory(prefix="sada_composite_") as tmp:
        tmp = Path(tmp)
        src = tmp / "src"
        src.mkdir()
        script_file = src / f"{module}.py"
        script_file.write_text(script)
        cfg_file = src / f"{module}.json"  # composite_slave.config_path: beside the module
        cfg_file.write_text(cfg_text)
        project = [cfg_file]
        for name, code in files.items():
            (src / name).write_bytes(code)
            project.append(src / name)
        raw = build_pythonfmu(script_file, tmp / "out", project)
        entries = read_entries(raw)
    entries["modelDescription.xml"] = _post_process(entries["modelDescription.xml"], config, content_hash)
    if shim:
        try:
            entries = shim_entries(entries)
        except ShimError as exc:
            import warnings

            warnings.warn(f"{out.name}: built without the libpython shim ({exc})", stacklevel=2)
    ident = ET.fromstring(entries["modelDescription.xml"]).find("CoSimulation").get("modelIdentifier")
    entries, platforms, dropped = checked_platforms(entries, ident)
    if dropped:
        import warnings

        warnings.warn(f"{out.name}: platforms left out: " + "; ".join(f"{p}: {why}" for p, why in dropped.items()),
                      stacklevel=2)
    if not platforms:
        raise CosimError(f"export-fmu: {out.name} would hold no usable binary ({dropped})")
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_bytes(write_entries(entries))
    problems = validate_fmu(str(out))
    if problems:
        raise CosimError(f"{out.name} fails fmpy validation:\n  " + "\n  ".join(problems))
    return out
