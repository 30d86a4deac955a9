#!/usr/bin/env python3
"""Build the SADA units in ``fmus_src/`` into FMI 2.0 co-simulation FMUs.

    python build_fmus.py                 # all units -> build/fmus/NAME.fmu
    python build_fmus.py --only HarmonicDrive
    python build_fmus.py --out DIR

Each unit is packaged by pythonfmu, then its modelDescription is post-processed
(docs/architecture.md sections 1 and 8): a ``unit`` on every Real with matching UnitDefinitions,
output dependencies (direct feed-through), ``canGetAndSetFMUstate``, a GUID and
generation date derived from the content (running twice gives byte-identical FMUs), and
module names made unique per source version.  Every FMU is then checked with
``fmpy.validation.validate_fmu``; any problem fails the build with the FMU's name.
"""

from __future__ import annotations

import argparse
import hashlib
import importlib.util
import io
import re
import sys
import tempfile
import uuid
import zipfile
from pathlib import Path
from xml.etree import ElementTree as ET

ROOT = Path(__file__).resolve().parent
SRC = ROOT / "fmus_src"
PHYSICS = "sada_physics"

# Unit source file -> model class (modelIdentifier, FMU file name).
UNITS = {
    "sade.py": "Sade",
    "stepper_motor.py": "StepperMotor",
    "harmonic_drive.py": "HarmonicDrive",
    "slip_ring.py": "SlipRing",
    "solar_array.py": "SolarArray",
    "interface_loads.py": "InterfaceLoads",
}

# SI exponents (kg, m, s, A, K, rad) of every unit string the units may declare.
SI_UNITS: dict[str, dict[str, int]] = {
    "1": {},
    "rad": {"rad": 1},
    "rad/s": {"rad": 1, "s": -1},
    "rad/s2": {"rad": 1, "s": -2},
    "s": {"s": 1},
    "1/s": {"s": -1},
    "Hz": {"s": -1},
    "m": {"m": 1},
    "kg": {"kg": 1},
    "kg.m2": {"kg": 1, "m": 2},
    "N": {"kg": 1, "m": 1, "s": -2},
    "N.m": {"kg": 1, "m": 2, "s": -2},
    "N.m/rad": {"kg": 1, "m": 2, "s": -2, "rad": -1},
    "N.m.s/rad": {"kg": 1, "m": 2, "s": -1, "rad": -1},
    "N.m.s": {"kg": 1, "m": 2, "s": -1},
    "N/m": {"kg": 1, "s": -2},
    "N.s/m": {"kg": 1, "s": -1},
    "N.m/A": {"kg": 1, "m": 2, "s": -2, "A": -1},
    "A": {"A": 1},
    "V": {"kg": 1, "m": 2, "s": -3, "A": -1},
    "V/A": {"kg": 1, "m": 2, "s": -3, "A": -2},
    "V/(A.s)": {"kg": 1, "m": 2, "s": -4, "A": -2},
    "Ohm": {"kg": 1, "m": 2, "s": -3, "A": -2},
    "H": {"kg": 1, "m": 2, "s": -2, "A": -2},
    "W": {"kg": 1, "m": 2, "s": -3},
    "J": {"kg": 1, "m": 2, "s": -2},
    "K": {"K": 1},
    "1/K": {"K": -1},
    "degC": {"K": 1},  # offset 273.15 declared below
}
UNIT_OFFSETS = {"degC": 273.15}

FIXED_DATE = "2026-01-01T00:00:00Z"
ZIP_DATE = (1980, 1, 1, 0, 0, 0)


class BuildError(RuntimeError):
    """A unit could not be built or does not validate."""


def _versioned_sources(unit_file: str) -> tuple[str, str, str, str]:
    """Return (physics module name, physics code, unit module name, unit code).

    Module names carry a hash of the source so that two FMUs in one process never
    share a ``sys.modules`` entry unless their code is identical.
    """
    physics_code = (SRC / f"{PHYSICS}.py").read_text()
    unit_code = (SRC / unit_file).read_text()
    ph = hashlib.sha256(physics_code.encode()).hexdigest()[:10]
    physics_name = f"{PHYSICS}_{ph}"
    uh = hashlib.sha256((physics_code + unit_code).encode()).hexdigest()[:10]
    unit_name = f"sada_{Path(unit_file).stem}_{uh}"
    unit_code = re.sub(rf"^from {PHYSICS} import", f"from {physics_name} import", unit_code,
                       flags=re.M)
    unit_code = re.sub(rf"^import {PHYSICS}\b", f"import {physics_name} as {PHYSICS}", unit_code,
                       flags=re.M)
    return physics_name, physics_code, unit_name, unit_code


def _load_meta(script: Path, class_name: str) -> dict:
    """Import the versioned unit module and read its build metadata."""
    sys.path.insert(0, str(script.parent))
    try:
        spec = importlib.util.spec_from_file_location(script.stem, script)
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        instance = getattr(module, class_name)(instance_name="build")
        return instance.sada_meta
    finally:
        sys.path.remove(str(script.parent))


def _unit_definitions(used: set[str]) -> ET.Element:
    node = ET.Element("UnitDefinitions")
    for name in sorted(used):
        unit = ET.SubElement(node, "Unit", {"name": name})
        attrib = {k: str(v) for k, v in SI_UNITS[name].items()}
        if name in UNIT_OFFSETS:
            attrib["offset"] = repr(UNIT_OFFSETS[name])
        ET.SubElement(unit, "BaseUnit", attrib)
    return node


def _post_process(xml_bytes: bytes, meta: dict, class_name: str, content_hash: str) -> bytes:
    root = ET.fromstring(xml_bytes)
    units: dict[str, str] = meta["units"]
    deps: dict[str, tuple] = meta["dependencies"]
    limits: dict[str, tuple] = meta.get("limits", {})
    root.set("guid", "{" + str(uuid.uuid5(uuid.NAMESPACE_URL, f"sada:{class_name}:{content_hash}")) + "}")
    root.set("generationDateAndTime", FIXED_DATE)
    root.set("version", content_hash[:10])
    cs = root.find("CoSimulation")
    cs.set("canGetAndSetFMUstate", "true")
    cs.set("canSerializeFMUstate", "false")
    cs.set("canHandleVariableCommunicationStepSize", "true")

    variables = root.find("ModelVariables")
    index_of: dict[str, int] = {}
    used: set[str] = set()
    for i, sv in enumerate(variables.findall("ScalarVariable"), start=1):
        name = sv.get("name")
        index_of[name] = i
        if not sv.get("description"):
            raise BuildError(f"{class_name}: variable {name!r} has no description")
        real = sv.find("Real")
        if real is not None:
            unit = units.get(name)
            if unit is None:
                raise BuildError(f"{class_name}: Real variable {name!r} has no unit")
            if unit not in SI_UNITS:
                raise BuildError(f"{class_name}: variable {name!r} declares unknown unit {unit!r}; "
                                 f"add it to SI_UNITS in build_fmus.py")
            real.set("unit", unit)
            used.add(unit)
        bounds = limits.get(name)
        if bounds is not None:  # FMI min/max: the master refuses a parameter value outside before the run
            typed = real if real is not None else sv.find("Integer")
            if typed is None:
                raise BuildError(f"{class_name}: LIMITS of {name!r}, which is neither Real nor Integer")
            for attr, bound in zip(("min", "max"), bounds, strict=True):
                if bound is not None:
                    typed.set(attr, repr(float(bound)) if real is not None else str(int(bound)))
    if used:
        pos = list(root).index(cs) + 1
        root.insert(pos, _unit_definitions(used))

    structure = root.find("ModelStructure")
    outputs = structure.find("Outputs")
    if outputs is not None:
        by_index = {v: k for k, v in index_of.items()}
        for unknown in outputs.findall("Unknown"):
            name = by_index[int(unknown.get("index"))]
            d = deps.get(name, ())
            for dep in d:
                if dep not in index_of:
                    raise BuildError(f"{class_name}: output {name!r} depends on unknown input {dep!r}")
            unknown.set("dependencies", " ".join(str(index_of[x]) for x in d))
            if d:
                unknown.set("dependenciesKind", " ".join("dependent" for _ in d))
    ET.indent(root)
    return b'<?xml version="1.0" encoding="UTF-8"?>\n' + ET.tostring(root, encoding="utf-8") + b"\n"


def _deterministic_zip(entries: dict[str, bytes]) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as zf:
        for name in sorted(entries):
            info = zipfile.ZipInfo(name, date_time=ZIP_DATE)
            info.compress_type = zipfile.ZIP_DEFLATED
            info.external_attr = (0o755 if name.endswith((".so", ".dll", ".dylib")) else 0o644) << 16
            zf.writestr(info, entries[name])
    return buf.getvalue()


def build_unit(unit_file: str, out_dir: Path) -> Path:
    """Build one unit into ``out_dir/NAME.fmu`` and validate it; return the path."""
    import pythonfmu
    from fmpy.validation import validate_fmu
    from pythonfmu import FmuBuilder

    if not (Path(pythonfmu.__file__).parent / "resources" / "binaries").is_dir():
        # Once a pythonfmu FMU has run in this process, `import pythonfmu` returns the copy
        # bundled in that FMU, which has no binaries: the FMU built with it could not load.
        raise BuildError(f"pythonfmu in this process is an FMU's bundled copy ({pythonfmu.__file__}); "
                         "build in a fresh process (python build_fmus.py)")
    class_name = UNITS[unit_file]
    physics_name, physics_code, unit_name, unit_code = _versioned_sources(unit_file)
    content_hash = hashlib.sha256((physics_code + unit_code).encode()).hexdigest()
    out_dir.mkdir(parents=True, exist_ok=True)
    target = out_dir / f"{class_name}.fmu"
    with tempfile.TemporaryDirectory(prefix="sada_build_") as tmp:
        tmp = Path(tmp)
        src_dir = tmp / "src"
        src_dir.mkdir()
        script = src_dir / f"{unit_name}.py"
        script.write_text(unit_code)
        physics_file = src_dir / f"{physics_name}.py"
        physics_file.write_text(physics_code)
        try:
            meta = _load_meta(script, class_name)
            raw = FmuBuilder.build_FMU(script, dest=tmp / f"{class_name}.fmu",
                                       project_files=[physics_file])
        except Exception as exc:  # the unit's own code failed: name it
            raise BuildError(f"{class_name} ({unit_file}): {type(exc).__name__}: {exc}") from exc
        finally:
            sys.modules.pop(unit_name, None)
            sys.modules.pop(physics_name, None)
        with zipfile.ZipFile(raw) as zf:
            entries = {i.filename: zf.read(i) for i in zf.infolist() if not i.is_dir()}
    entries["modelDescription.xml"] = _post_process(entries["modelDescription.xml"], meta,
                                                    class_name, content_hash)
    target.write_bytes(_deterministic_zip(entries))
    problems = validate_fmu(str(target))
    if problems:
        raise BuildError(f"{target.name} fails fmpy validation:\n  " + "\n  ".join(problems))
    return target


def _count_variables(fmu: Path) -> int:
    with zipfile.ZipFile(fmu) as zf:
        root = ET.fromstring(zf.read("modelDescription.xml"))
    return len(root.find("ModelVariables"))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--only", metavar="NAME", help="build one unit (e.g. HarmonicDrive)")
    parser.add_argument("--out", type=Path, default=ROOT / "build" / "fmus", help="output folder")
    args = parser.parse_args(argv)
    files = list(UNITS)
    if args.only:
        files = [f for f, c in UNITS.items() if args.only in (c, Path(f).stem)]
        if not files:
            print(f"error: --only {args.only}: no such unit; choose from {', '.join(UNITS.values())}",
                  file=sys.stderr)
            return 2
    rows = []
    for f in files:
        try:
            fmu = build_unit(f, args.out)
        except BuildError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 1
        rows.append((UNITS[f], _count_variables(fmu), fmu.stat().st_size, "ok"))
    print(f"{'FMU':<16}{'variables':>10}{'size [kB]':>11}  fmpy validate")
    for name, nvar, size, status in rows:
        print(f"{name:<16}{nvar:>10}{size / 1024:>11.1f}  {status}")
    print(f"{len(rows)} FMU(s) in {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
