"""Helpers shared by tests/test_interop_*.py (third-party units, Ecos availability)."""

from __future__ import annotations

import importlib.util
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
THIRD_PARTY = ROOT / "third_party"


def _build_module():
    spec = importlib.util.spec_from_file_location("build_third_party", THIRD_PARTY / "build_third_party.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def build_brush_slip_ring(out: Path) -> Path:
    return _build_module().build_brush_slip_ring(out)


def build_dynamometer_load(out: Path) -> Path:
    return _build_module().build_dynamometer_load(out)


def third_party_scenario(name: str, fmu_dir: Path, tp_dir: Path, overrides: dict | None = None):
    """A scenario of third_party/scenarios/ with our FMUs from ``fmu_dir``, theirs from ``tp_dir``."""
    from cosim.model.scenario import load_scenario, use_fmu_dir

    sc = load_scenario(THIRD_PARTY / "scenarios" / name, overrides)
    use_fmu_dir(sc, fmu_dir)
    use_fmu_dir(sc, tp_dir)
    return sc


def ecos_unavailable() -> str | None:
    """Why the Ecos tests cannot run here (None: they can)."""
    if importlib.util.find_spec("ecospy") is None:
        return "ecospy is not installed (pip install ecospy; it is a test dependency)"
    from cosim.interop.ecos_launcher import EcosError, check_runs, ecos_binary

    try:
        check_runs(ecos_binary(), {})
    except EcosError as exc:
        return str(exc)
    return None


def run_ecos_cli(args: list[str], cwd: Path, preload: bool = False, timeout: float = 300,
                 extra_env: dict[str, str] | None = None):
    """Run the bare ecos binary (no LD_PRELOAD, clean environment) or through the launcher."""
    import os

    from cosim.interop.ecos_launcher import ecos_binary

    if preload:
        return subprocess.run([sys.executable, "-m", "cosim.interop.ecos_launcher", *args], cwd=cwd,
                              capture_output=True, text=True, timeout=timeout)
    env = {k: v for k, v in os.environ.items() if k not in ("LD_PRELOAD", "PYTHONHOME", "PYTHONPATH")}
    env.update(extra_env or {})
    return subprocess.run([str(ecos_binary()), *args], cwd=cwd, capture_output=True, text=True, env=env,
                          timeout=timeout)


def read_ecos_csv(path: Path) -> dict[str, list]:
    """Columns of an Ecos CSV (``instance::variable[TYPE]`` headers; REAL/INT as floats)."""
    import csv

    with open(path, newline="") as f:
        rows = list(csv.reader(f, skipinitialspace=True))
    header = rows[0]
    cols: dict[str, list] = {h.split("[")[0]: [] for h in header}
    for r in rows[1:]:
        for h, v in zip(header, r, strict=True):
            cols[h.split("[")[0]].append(v if h.endswith(("[STR]", "[BOOL]")) else float(v))
    return cols


def gcc_available() -> bool:
    return shutil.which("gcc") is not None or shutil.which("cc") is not None


needs_gcc = pytest.mark.skipif(not gcc_available(), reason="gcc is needed to compile the C units")
