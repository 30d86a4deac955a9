"""FMU hygiene for every unit of ``build_fmus.UNITS`` (docs/architecture.md sections 1 and 8).

Per unit: fmpy validation, modelDescription contents (units, descriptions, initial=exact
outputs, DefaultExperiment, canGetAndSetFMUstate), bundled modules (versioned, unique, only
standard-library / pythonfmu / bundled imports), reproducible build, get/set FMU state round
trip, independence of instances and of different FMUs in one process.  Plus the build
script's error paths.  A unit whose source file is not in ``fmus_src/`` yet is skipped.
"""

from __future__ import annotations

import ast
import hashlib
import math
import re
import subprocess
import sys
import textwrap
import zipfile
from pathlib import Path

import pytest
from fmpy import read_model_description
from fmpy.validation import validate_fmu
from unit_driver import UnitDriver

import build_fmus

ROOT = Path(__file__).resolve().parents[1]

# Per-unit excitation for the state and independence tests.
#   params:  parameters of the run (switch on effects with internal state: noise, mount)
#   motion:  (mean speed rad/s, amplitude rad, frequency Hz) of the *_phi / *_w inputs, which are
#            kept consistent: phi = W t + A sin(2 pi f t), w = W + 2 pi f A cos(2 pi f t)
#   amp:     amplitude of every other input, by unit: a sine at 3 + k Hz for the k-th input
# variant: a second parameter set (independence tests), chosen to change the outputs.
RECIPES = {
    "Sade": dict(params={}, amp={"A": 0.17}),
    "StepperMotor": dict(params={}, amp={"V": 18.0, "N.m": 3e-3}),
    "HarmonicDrive": dict(params={"kinematic_error_1x": 2e-5}, motion=(2.0, 0.05, 5.0),
                          amp={"N.m": 0.5}),
    "SlipRing": dict(params={"noise_rms": 5e-3}, motion=(0.0125, 1e-3, 2.0), amp={"N.m": 0.02}),
    "SolarArray": dict(params={}, motion=(0.0125, 1e-3, 1.5)),
    "InterfaceLoads": dict(params={"mount_frequency": 200.0}, amp={"N": 1.0, "N.m": 0.1}),
}
VARIANTS = {
    "Sade": {"peak_current": 0.25},
    "StepperMotor": {"rotor_inertia": 2e-5, "resistance": 33.0},
    "HarmonicDrive": {"output_inertia": 0.003, "structural_damping": 7.0},
    "SlipRing": {"viscous": 0.08, "noise_seed": 7},
    "SolarArray": {"inertia": 120.0, "first_frequency": 1.8},
    "InterfaceLoads": {"mount_frequency": 150.0},
}
N_BEFORE = 200  # steps before the snapshot
M_AFTER = 100  # steps recorded after it


def _present(unit_file: str) -> bool:
    return (build_fmus.SRC / unit_file).exists()



@pytest.fixture
def unit_fmu(request, build_fmu):
    """(class name, FMU path) of the parametrised unit; skip while its source is missing."""
    unit_file, class_name = request.param
    if not _present(unit_file):
        pytest.skip(f"fmus_src/{unit_file} not written yet")
    return class_name, build_fmu(class_name)


def unit_fixture_params():
    return pytest.mark.parametrize("unit_fmu", [(f, c) for f, c in build_fmus.UNITS.items()],
                                   ids=list(build_fmus.UNITS.values()), indirect=True)


def test_recipe_tables_cover_every_unit():
    assert set(RECIPES) == set(build_fmus.UNITS.values()) == set(VARIANTS)


# --- modelDescription -----------------------------------------------------------------
@unit_fixture_params()
def test_fmpy_validation_reports_no_problem(unit_fmu):
    name, fmu = unit_fmu
    assert validate_fmu(str(fmu)) == [], name


@unit_fixture_params()
def test_model_description(unit_fmu):
    name, fmu = unit_fmu
    md = read_model_description(str(fmu))
    defined = {u.name for u in md.unitDefinitions}
    for v in md.modelVariables:
        assert v.description, f"{name}.{v.name}: no description"
        if v.type == "Real":
            assert v.unit, f"{name}.{v.name}: Real without unit"
            assert v.unit in defined, f"{name}.{v.name}: unit {v.unit!r} not in UnitDefinitions"
            assert v.unit in build_fmus.SI_UNITS
        if v.causality == "output":
            assert v.initial == "exact", f"{name}.{v.name}: output initial={v.initial!r}"
        if v.causality == "parameter":
            assert v.start is not None, f"{name}.{v.name}: parameter without start"
    assert any(v.causality == "output" for v in md.modelVariables)
    de = md.defaultExperiment
    assert de is not None, f"{name}: no DefaultExperiment"
    assert de.stepSize is not None and float(de.stepSize) > 0.0
    assert float(de.stopTime) > float(de.startTime)
    assert md.coSimulation is not None and md.coSimulation.canGetAndSetFMUstate
    assert md.coSimulation.modelIdentifier == name


# --- bundled modules ------------------------------------------------------------------
def _resources(fmu: Path) -> dict[str, bytes]:
    with zipfile.ZipFile(fmu) as zf:
        return {i.filename[len("resources/"):]: zf.read(i) for i in zf.infolist()
                if i.filename.startswith("resources/") and not i.is_dir()}


_VERSIONED = re.compile(r"^(sada_[a-z0-9_]+)_([0-9a-f]{10})\.py$")


@unit_fixture_params()
def test_bundled_modules_are_versioned(unit_fmu):
    """resources/ holds pythonfmu/, slavemodule.txt, sada_<stem>_<hash>.py and
    sada_physics_<hash>.py; the hashes are those of the bundled sources."""
    name, fmu = unit_fmu
    res = _resources(fmu)
    stem = Path(next(f for f, c in build_fmus.UNITS.items() if c == name)).stem
    top = {k for k in res if "/" not in k}
    assert all(k.startswith("pythonfmu/") for k in res if "/" in k), sorted(res)
    assert not [k for k in res if k.endswith((".so", ".pyd", ".pyc", ".dll", ".dylib"))]
    py = sorted(k for k in top if k.endswith(".py"))
    assert top - set(py) == {"slavemodule.txt"}, sorted(top)
    assert len(py) == 2, py
    physics = [k for k in py if _VERSIONED.match(k) and _VERSIONED.match(k)[1] == "sada_physics"]
    unit = [k for k in py if _VERSIONED.match(k) and _VERSIONED.match(k)[1] == f"sada_{stem}"]
    assert len(physics) == 1 and len(unit) == 1, py
    physics_name, unit_name = physics[0][:-3], unit[0][:-3]
    assert res["slavemodule.txt"].decode().strip() == unit_name
    physics_code = res[physics[0]].decode()
    assert physics_name.endswith(hashlib.sha256(physics_code.encode()).hexdigest()[:10])
    # Undo the build's import renaming to recover the unit's source and check its hash.
    unit_code = res[unit[0]].decode()
    original = re.sub(rf"^from {physics_name} import", f"from {build_fmus.PHYSICS} import",
                      unit_code, flags=re.M)
    original = re.sub(rf"^import {physics_name} as {build_fmus.PHYSICS}\b",
                      f"import {build_fmus.PHYSICS}", original, flags=re.M)
    assert unit_name.endswith(hashlib.sha256((physics_code + original).encode()).hexdigest()[:10])


def _top_imports(code: str, filename: str) -> set[str]:
    """Top-level module names imported anywhere in ``code`` (relative imports excluded)."""
    names = set()
    for node in ast.walk(ast.parse(code, filename)):
        if isinstance(node, ast.Import):
            names.update(a.name.split(".")[0] for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0:
            names.add(node.module.split(".")[0])
    return names


@unit_fixture_params()
def test_bundled_code_imports_only_stdlib_pythonfmu_and_bundled(unit_fmu):
    """Every import in every Python file of resources/ (ast, including imports inside
    functions) is standard library, pythonfmu, or a sada_* module bundled in the same FMU."""
    name, fmu = unit_fmu
    res = _resources(fmu)
    bundled = {k[:-3] for k in res if "/" not in k and k.endswith(".py")}
    allowed = set(sys.stdlib_module_names) | {"pythonfmu"} | bundled
    bad = {}
    for path, data in res.items():
        if path.endswith(".py"):
            extra = _top_imports(data.decode(), path) - allowed
            if extra:
                bad[path] = sorted(extra)
    assert not bad, f"{name}: imports outside stdlib/pythonfmu/bundled: {bad}"


def _available() -> list[tuple[str, str]]:
    return [(f, c) for f, c in build_fmus.UNITS.items() if _present(f)]


def test_module_names_unique_across_fmus(build_fmu):
    """All FMUs share one sys.modules: a module path bundled by two FMUs must be the same code
    (the shared sada_physics version, pythonfmu), and each unit's module name is its own."""
    units = _available()
    if len(units) < 2:
        pytest.skip("fewer than two units written yet")
    seen: dict[str, tuple[str, bytes]] = {}
    unit_modules = {}
    for _, name in units:
        res = _resources(build_fmu(name))
        unit_modules[name] = res["slavemodule.txt"].decode().strip()
        for path, data in res.items():
            if path == "slavemodule.txt":
                continue
            if path in seen:
                assert seen[path][1] == data, f"{path} differs between {seen[path][0]} and {name}"
            else:
                seen[path] = (name, data)
    assert len(set(unit_modules.values())) == len(unit_modules), unit_modules


# --- reproducible build ---------------------------------------------------------------
@unit_fixture_params()
def test_build_twice_is_byte_identical(unit_fmu, tmp_path):
    name, _ = unit_fmu
    unit_file = next(f for f, c in build_fmus.UNITS.items() if c == name)
    a = build_fmus.build_unit(unit_file, tmp_path / "a").read_bytes()
    b = build_fmus.build_unit(unit_file, tmp_path / "b").read_bytes()
    assert a == b


# --- state and independence -----------------------------------------------------------
def _inputs(name: str, md, t: float, scale: float = 1.0) -> dict:
    recipe = RECIPES[name]
    ins = [v for v in md.modelVariables if v.causality == "input" and v.type == "Real"]
    out = {}
    for k, v in enumerate(ins):
        if v.name.endswith("_phi") or v.name.endswith("_w"):
            w_mean, a, f = recipe["motion"]
            om = 2.0 * math.pi * f
            if v.name.endswith("_phi"):
                out[v.name] = scale * (w_mean * t + a * math.sin(om * t))
            else:
                out[v.name] = scale * (w_mean + a * om * math.cos(om * t))
        else:
            amp = recipe.get("amp", {}).get(v.unit, 0.01)
            out[v.name] = scale * amp * math.sin(2.0 * math.pi * (3.0 + k) * t + 0.3 * k)
    return out


def _open(name: str, fmu: Path, variant: bool = False, instance_name: str = "unit") -> UnitDriver:
    params = dict(RECIPES[name]["params"])
    if variant:
        params.update(VARIANTS[name])
    md_names = {v.name for v in read_model_description(str(fmu)).modelVariables}
    missing = set(params) - md_names
    assert not missing, f"{name}: RECIPES/VARIANTS name unknown parameters {missing}"
    return UnitDriver(fmu, params, instance_name=instance_name)


def _step_record(d: UnitDriver, name: str, n: int, scale: float = 1.0) -> list[tuple]:
    h = float(d.md.defaultExperiment.stepSize)
    rows = []
    for _ in range(n):
        d.step(h, _inputs(name, d.md, d.time, scale))
        row = tuple(d.outputs().values())
        assert all(math.isfinite(x) for x in row), f"{name}: non-finite output {row}"
        rows.append(row)
    return rows


@unit_fixture_params()
def test_get_set_state_round_trip(unit_fmu):
    """N steps, snapshot, M steps recorded, restore, M steps again: bit-for-bit identical, and
    identical to an instance that never took a snapshot."""
    name, fmu = unit_fmu
    with _open(name, fmu) as d, _open(name, fmu, instance_name="straight") as ref:
        _step_record(d, name, N_BEFORE)
        state = d.get_state()
        first = _step_record(d, name, M_AFTER)
        d.set_state(state)
        again = _step_record(d, name, M_AFTER)
        straight = _step_record(ref, name, N_BEFORE + M_AFTER)[N_BEFORE:]
        d.fmu.freeFMUstate(state[0])
    assert first == again
    assert first == straight
    assert len(set(first)) > 1, f"{name}: outputs do not change under the recipe"


def _alone(name: str, fmu: Path, variant: bool) -> list[tuple]:
    with _open(name, fmu, variant, instance_name=f"alone_{int(variant)}") as d:
        return _step_record(d, name, N_BEFORE, 0.8 if variant else 1.0)


@unit_fixture_params()
def test_two_instances_stay_independent(unit_fmu):
    """Two instances of one FMU with different parameters (and inputs), stepped alternately,
    each give exactly the results of that instance run alone."""
    name, fmu = unit_fmu
    ref_a = _alone(name, fmu, False)
    ref_b = _alone(name, fmu, True)
    assert ref_a != ref_b
    with _open(name, fmu, False, "a") as a, _open(name, fmu, True, "b") as b:
        rows_a, rows_b = [], []
        for _ in range(N_BEFORE):
            rows_a += _step_record(a, name, 1, 1.0)
            rows_b += _step_record(b, name, 1, 0.8)
    assert rows_a == ref_a
    assert rows_b == ref_b


def test_all_fmus_in_one_process_stay_independent(build_fmu):
    """Every available FMU, two instances each, all loaded at once and stepped round-robin:
    each instance reproduces its stand-alone run bit for bit."""
    units = _available()
    if len(units) < 2:
        pytest.skip("fewer than two units written yet")
    fmus = {name: build_fmu(name) for _, name in units}
    refs = {(name, v): _alone(name, fmu, v) for name, fmu in fmus.items() for v in (False, True)}
    drivers = {(name, v): _open(name, fmu, v, f"{name}_{int(v)}")
               for name, fmu in fmus.items() for v in (False, True)}
    rows = {key: [] for key in drivers}
    try:
        for _ in range(N_BEFORE):
            for (name, v), d in drivers.items():
                rows[(name, v)] += _step_record(d, name, 1, 0.8 if v else 1.0)
    finally:
        for d in drivers.values():
            d.close()
    for key in drivers:
        assert rows[key] == refs[key], key


# --- build script error paths ---------------------------------------------------------
def test_only_unknown_unit_exits_2(tmp_path):
    proc = subprocess.run([sys.executable, str(ROOT / "build_fmus.py"), "--only", "NoSuchUnit",
                           "--out", str(tmp_path)], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error:"), proc.stderr
    assert "NoSuchUnit" in lines[0] and "StepperMotor" in lines[0]  # names it, lists choices
    assert "Traceback" not in proc.stderr
    assert not list(tmp_path.iterdir())


_BAD_UNITS = {
    # A Real parameter declared with an empty unit string.
    "empty_unit": """
        from sada_physics import SadaSlave


        class BadUnit(SadaSlave):
            description = "unit with a unit-less Real"
            PARAMETERS = (("gain", 1.0, "", "A gain without unit"),)
            OUTPUTS = (("y", "1", "Output", ()),)

            def initialize(self):
                self.y = self.gain

            def advance(self, t, h):
                self.y = self.gain
        """,
    # A Real registered directly, bypassing the tables (so no unit is recorded at all).
    "no_unit": """
        from pythonfmu import Fmi2Causality, Fmi2Variability, Real
        from sada_physics import SadaSlave


        class BadUnit(SadaSlave):
            description = "unit with a Real outside the tables"
            OUTPUTS = (("y", "1", "Output", ()),)

            def __init__(self, **kwargs):
                super().__init__(**kwargs)
                self.gain = 1.0
                self.register_variable(Real("gain", causality=Fmi2Causality.parameter,
                                            variability=Fmi2Variability.fixed,
                                            description="A gain without unit"))

            def initialize(self):
                self.y = self.gain

            def advance(self, t, h):
                self.y = self.gain
        """,
}


@pytest.mark.parametrize("case", sorted(_BAD_UNITS))
def test_real_without_unit_fails_the_build(case, tmp_path, monkeypatch, capsys):
    src = tmp_path / "fmus_src"
    src.mkdir()
    (src / "sada_physics.py").write_text((build_fmus.SRC / "sada_physics.py").read_text())
    (src / "bad_unit.py").write_text(textwrap.dedent(_BAD_UNITS[case]))
    monkeypatch.setattr(build_fmus, "SRC", src)
    monkeypatch.setattr(build_fmus, "UNITS", {"bad_unit.py": "BadUnit"})
    out = tmp_path / "out"
    with pytest.raises(build_fmus.BuildError) as exc:
        build_fmus.build_unit("bad_unit.py", out)
    assert "BadUnit" in str(exc.value) and "'gain'" in str(exc.value), str(exc.value)
    assert not (out / "BadUnit.fmu").exists()
    # Through the command line entry point: exit status 1 and one "error:" message.
    assert build_fmus.main(["--only", "BadUnit", "--out", str(out)]) == 1
    err = capsys.readouterr().err
    assert err.startswith("error: BadUnit") and "'gain'" in err, err
